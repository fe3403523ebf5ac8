"""The run directory: resolved config and its hash, stage folders, label manifests, the report.

```
RUN/config.yaml            resolved config        RUN/config.hash   its hash (guards resumption)
RUN/teachers/t<i>/         ckpt-<step>.pt (+ .sha256), state.json
RUN/labels/manifest.json   ensemble fingerprint, shard plan, per-shard status and sha256
RUN/labels/part-<k>.parquet
RUN/student/ RUN/finetune/ RUN/semi/
RUN/eval/cache.json        evaluation results per (model fingerprint, dataset)
RUN/report.json  RUN/report.md  RUN/vis/*.png
```
Every write is temp file + rename (tasks.io_atomic); readers skip temp files.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

from tasks import checkpoint as ckpt
from tasks.config import Config, config_hash, dump_yaml
from tasks.errors import CheckpointError, ConfigError
from tasks.io_atomic import atomic_write_text, is_temp_name


class RunDirectory:
    """A local run directory bound to one config (refused for another config unless ``force``)."""

    def __init__(self, root: Path, cfg: Config, *, force: bool = False):
        self.root, self.cfg, self.force = root, cfg, force

    @classmethod
    def open(cls, root: str | os.PathLike, cfg: Config, *, force: bool = False) -> "RunDirectory":
        """Create or reopen ``root``; a directory made with another config is refused unless ``force``."""
        path = cls.resolve_root(root)
        if path.exists() and not path.is_dir():
            raise ConfigError(f"run directory {path} exists and is not a directory; choose another --run-dir")
        path.mkdir(parents=True, exist_ok=True)
        run = cls(path, cfg, force=force)
        run._bind_config()
        return run

    @staticmethod
    def resolve_root(root: str | os.PathLike) -> Path:
        """The absolute local path of a run directory given as a path or a ``file://`` URI."""
        text = str(root)
        if "://" in text and not text.startswith("file://"):
            raise ConfigError(
                f"run directory {text}: this version trains into a local (or mounted) directory only; mount the "
                f"bucket (e.g. s3fs, gcsfuse) or give a shared filesystem path")
        return Path(text[len("file://"):] if text.startswith("file://") else text).expanduser().resolve()

    def _bind_config(self) -> None:
        new_hash = config_hash(self.cfg)
        hash_file = self.root / "config.hash"
        if hash_file.is_file():
            old_hash = hash_file.read_text(encoding="utf-8").strip()
            if old_hash != new_hash and not self.force:
                raise ConfigError(
                    f"run directory {self.root} was made with another config (hash {old_hash}, this one is "
                    f"{new_hash}; see {self.root / 'config.yaml'}). Use the same preset/config/overrides to "
                    f"continue it, choose a new --run-dir, or pass --force to reuse it (stages whose settings "
                    f"changed are retrained; their old folders are kept as *.stale-<time>)")
        atomic_write_text(self.root / "config.yaml", dump_yaml(self.cfg))
        atomic_write_text(hash_file, new_hash + "\n")

    # -- paths ----------------------------------------------------------------------------------------------
    def path(self, *parts: str) -> Path:
        """A path inside the run directory."""
        return self.root.joinpath(*parts)

    def teacher_dir(self, index: int) -> Path:
        return self.path("teachers", f"t{index}")

    def stage_dir(self, name: str) -> Path:
        return self.path(name)

    def final_checkpoint(self, folder: Path) -> str:
        """The newest valid checkpoint of a stage folder (a corrupt newer one is skipped with a warning)."""
        found = ckpt.latest_valid_checkpoint(folder)
        if found is None:
            raise CheckpointError(f"no valid checkpoint in {folder}; run the stage that writes it first")
        return str(found[1])

    # -- stale stages -----------------------------------------------------------------------------------------
    def retire_if_stale(self, folder: Path, expected_hash: str) -> None:
        """Move a stage folder trained with another config (or other inputs) aside, so it is retrained from
        scratch and nothing is lost."""
        from tasks.train import read_state

        state = read_state(folder)
        if state is None or state.get("config_hash") in (None, expected_hash):
            return
        stale = folder.with_name(f"{folder.name}.stale-{time.strftime('%Y%m%d-%H%M%S')}")
        os.replace(folder, stale)

    # -- label manifests ------------------------------------------------------------------------------------
    def read_manifest(self, folder: Path) -> dict:
        path = folder / "manifest.json"
        if not path.is_file():
            return {}
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            return {}  # a damaged manifest: every shard is revalidated / recomputed

    def write_manifest(self, folder: Path, manifest: dict) -> None:
        atomic_write_text(folder / "manifest.json", json.dumps(manifest, indent=1))

    def remove_stale_shards(self, folder: Path, *, keep: set[str]) -> None:
        """Delete shards outside the plan and temp files left by a killed writer."""
        if not folder.is_dir():
            return
        for entry in folder.iterdir():
            if is_temp_name(entry.name) or (entry.suffix == ".parquet" and entry.name not in keep):
                if entry.is_dir():
                    shutil.rmtree(entry, ignore_errors=True)
                else:
                    entry.unlink(missing_ok=True)

    # -- report ------------------------------------------------------------------------------------------------
    def write_report(self, report: dict) -> None:
        from orchestrator.report import render_markdown

        atomic_write_text(self.path("report.json"), json.dumps(report, indent=2))
        atomic_write_text(self.path("report.md"), render_markdown(report))

    @staticmethod
    def format_results(report: dict) -> str:
        from orchestrator.report import results_table

        return results_table(report)
