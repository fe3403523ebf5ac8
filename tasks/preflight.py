"""Pre-flight: everything a pipeline command can know from its config and the inputs' file headers, checked before
the run directory or Ray exist, so a user error never costs a training step nor leaves a run directory behind.

:func:`preflight` is the one entry (the driver calls it first); each check below raises ConfigError / DataError /
CheckpointError naming the value or file and the fix.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..models import ARCHS
from .config import Config
from .data.datasets import check_dataset, parse_spec
from .errors import CheckpointError, ConfigError, DataError
from .io import checkpoint as ckpt
from .training.train import build_stage_model


def preflight(cfg: Config, command: str, *, run_root: str | None = None) -> None:
    """All the checks a pipeline ``command`` (run | teachers | label | student | finetune) needs before it starts."""
    if command == "finetune" and not cfg.finetune.enabled:
        raise ConfigError("fine-tuning is off in this config; enable it with --set finetune.enabled=true "
                          "--set 'finetune.data=[\"sintel:ROOT\"]' (labelled data)")
    check_model(cfg)
    init_teacher_index(cfg)
    check_init_checkpoint(cfg)
    check_logging(cfg)
    datasets = check_inputs(cfg, command)
    if run_root is not None:
        check_run_root(run_root, datasets)


def check_model(cfg: Config) -> None:
    """``model.arch`` / ``model.width`` build a network (the teachers, labels and student would all fail later)."""
    if cfg.model.arch not in ARCHS:
        raise ConfigError(f"config value model.arch = {cfg.model.arch!r} is not a network of this package: choose "
                          f"one of {', '.join(ARCHS)} (e.g. --set model.arch=irr_pwc)")
    try:
        build_stage_model(cfg)
    except (ValueError, RuntimeError) as exc:
        raise ConfigError(f"config value model.width = {cfg.model.width!r} does not build {cfg.model.arch} "
                          f"({exc}); use a width multiplier such as 0.25, 0.5 or 1.0") from None


def init_teacher_index(cfg: Config) -> int:
    """The teacher whose final weights start the student (``student.init_from = teacher<i>``, i < teacher.count)."""
    name = cfg.student.init_from
    if not (name.startswith("teacher") and name[7:].isdigit() and int(name[7:]) < cfg.teacher.count):
        raise ConfigError(f"config value student.init_from = {name!r}: expected teacher<i> with i < teacher.count "
                          f"({cfg.teacher.count}), e.g. teacher0")
    return int(name[7:])


def check_init_checkpoint(cfg: Config) -> None:
    """``teacher.init_checkpoint``, when it exists and verifies, holds weights of ``model.arch`` / ``model.width``
    (a missing one is the driver's concern: the run directory may hold a pinned copy of it)."""
    for index in range(cfg.teacher.count if cfg.teacher.init_per_teacher else 1):
        _check_one_init(cfg, cfg.teacher.init_checkpoint_of(index))


def _check_one_init(cfg: Config, source: str | None) -> None:
    """:func:`check_init_checkpoint` of one teacher's start."""
    if source and "://" not in source and os.path.isdir(os.path.expanduser(source)):
        raise ConfigError(f"teacher.init_checkpoint = {source} is a folder, not a checkpoint file: give a ckpt-*.pt "
                          f"inside it (its .sha256 sidecar beside it)")
    if not source or not ckpt.verify_checkpoint(source):
        return
    state_dict, extra = ckpt.load_model_weights(source)
    model = build_stage_model(cfg)
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError:
        held = ", ".join(f"{k} {extra[k]}" for k in ("arch", "width", "levels") if k in extra) or "another network"
        raise CheckpointError(f"teacher.init_checkpoint = {source} holds {held}, which does not fit this config's "
                              f"model ({cfg.model.arch}, width {cfg.model.width}): set model.arch / model.width to "
                              f"the checkpoint's, or give a checkpoint of this model") from None


def check_logging(cfg: Config) -> None:
    """``logging.tensorboard`` needs a TensorBoard writer that imports (tensorboardX, or the tensorboard package)."""
    if cfg.logging.tensorboard:
        from .training.curves import summary_writer_class

        summary_writer_class()


def check_inputs(cfg: Config, command: str) -> dict:
    """Open every dataset the command will read and check its pairs from the file headers (frames exist, decode,
    have one size per pair within the limits of :mod:`tasks.io.limits`; GT flow files well-formed), and that the
    evaluation and fine-tuning datasets are labelled. Returns {spec: dataset}."""
    roles = {spec: "train_data" for spec in cfg.train_data}
    if command == "run":
        roles.update({spec: "eval_data" for spec in cfg.eval_data if spec not in roles})
    if cfg.finetune.enabled and command in ("run", "finetune"):
        roles.update({spec: "finetune.data" for spec in cfg.finetune.data if spec not in roles})
    if cfg.logging.eval_every > 0 and cfg.logging.val_data and command != "label":
        roles.setdefault(cfg.logging.val_data, "logging.val_data")
    labelled_roles = {"eval_data": "evaluation", "finetune.data": "supervised fine-tuning",
                      "logging.val_data": "validation during training"}
    datasets = {}
    for spec, role in roles.items():
        datasets[spec] = dataset = check_dataset(spec)
        if role in labelled_roles and not getattr(dataset, "labelled", False):
            raise DataError(f"{role} dataset {spec!r} has no ground truth, but {labelled_roles[role]} needs a "
                            f"labelled dataset (e.g. middlebury:ROOT, sintel:ROOT, kitti2015:ROOT; not "
                            f"frames/video/kitti-raw or sintel?frames=1); give it with --data to train on it instead")
    return datasets


def _local_root(spec: str) -> Path | None:
    """The local folder a dataset SPEC reads from (None for generated ones and URIs)."""
    path = parse_spec(spec).path
    return None if path is None or "://" in path else Path(path).expanduser().resolve()


def check_run_root(run_root: str, datasets: dict) -> None:
    """A local run directory is neither an input file nor inside a dataset's folder (its writes would mix with, or
    be read as, the inputs)."""
    if "://" in run_root and not run_root.startswith("file://"):
        return
    root = Path(run_root.removeprefix("file://")).expanduser().resolve()
    for spec in datasets:
        folder = _local_root(spec)
        if folder is None:
            continue
        if root == folder or folder in root.parents:
            raise ConfigError(f"run directory {root} is inside the folder of dataset {spec!r} ({folder}): the run's "
                              f"files would be written among its frames; choose a --run-dir outside it")
    if os.path.isfile(root):
        raise ConfigError(f"run directory {root} exists and is not a directory; choose another --run-dir")


#: what ``infer -o`` writes, by extension
FLOW_OUTPUTS = {".flo": "Middlebury .flo", ".png": "KITTI 16-bit PNG"}
#: extensions the picture outputs (--vis, --confidence) can be encoded as
PICTURE_OUTPUTS = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


def _same_file(a: Path, b: Path) -> bool:
    """True when two paths name one file (same resolved path, or the same inode through a link)."""
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(*, inputs: list, outputs: dict[str, tuple[str | None, tuple[str, ...]]]) -> None:
    """Outputs never destroy inputs or each other: each output (``{flag: (path, allowed extensions)}``; a None
    path is not written) has a known extension, is not an existing folder, lies in an existing folder, and is
    neither one of ``inputs`` (with a checkpoint's .sha256 sidecar) nor another output. ConfigError otherwise."""
    given = [Path(p).expanduser() for p in inputs if p]
    protected = given + [Path(f"{p}.sha256") for p in given]
    seen: dict[str, Path] = {}
    for flag, (path, allowed) in outputs.items():
        if not path:
            continue
        out = Path(path).expanduser()
        if out.is_dir():
            raise ConfigError(f"{flag} {out} is an existing folder; give a file name inside it, e.g. "
                              f"{out / ('flow' + allowed[0])}")
        if out.suffix.lower() not in allowed:
            raise ConfigError(f"{flag} {out}: unknown output extension {out.suffix or '(none)'!r}; name the file "
                              f"with one of {', '.join(allowed)}")
        if not out.resolve().parent.is_dir():
            raise ConfigError(f"{flag} {out}: the folder {out.resolve().parent} does not exist; create it first "
                              f"(mkdir -p) or write elsewhere")
        for other in protected:
            if _same_file(out, other):
                raise ConfigError(f"{flag} {out} is an input of this command ({other}); writing it would destroy "
                                  f"that input: choose another output name")
        for other_flag, other in seen.items():
            if _same_file(out, other):
                raise ConfigError(f"{flag} {out} is also the file of {other_flag}; one output would overwrite the "
                                  f"other: give each its own name")
        seen[flag] = out
