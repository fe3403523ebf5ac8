"""A run directory on an object store: the tiny pipeline into s3:// (a local moto server) end to end, and the run
directory / training loop on pyarrow's in-memory filesystem (resume, stale stages, config guard)."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.fs as pafs
import pyarrow.parquet as pq
import pytest
import torch

from distillflow.orchestrator.cli import main as cli
from distillflow.orchestrator.rundir import RunDirectory
from distillflow.tasks.config import load_config
from distillflow.tasks.errors import ConfigError
from distillflow.tasks.io import checkpoint as ckpt
from distillflow.tasks.training.stages import train_teacher
from distillflow.tasks.training.train import read_state
from tests.reference_run import SETS, reference_config


def _s3_objects(fs: pafs.FileSystem, prefix: str) -> list[str]:
    infos = fs.get_file_info(pafs.FileSelector(prefix, recursive=True))
    return sorted(i.path[len(prefix) + 1:] for i in infos if i.type == pafs.FileType.File)


@pytest.mark.ray
@pytest.mark.slow
def test_tiny_run_into_s3_and_rerun_recomputes_nothing(ray_session, s3_server):
    """`distillflow run --run-dir s3://bucket/run`: every artifact lands in the bucket (checkpoints, shards and
    manifest, report, pictures), a shard reads back with plain pyarrow from S3, and a rerun recomputes nothing."""
    cfg = reference_config()  # the suite's reference run, here into a bucket
    bucket = s3_server("distillflow-run")
    uri = f"s3://{bucket}/tiny"
    assert cli(["run", "--preset", "tiny", "--run-dir", uri, "--no-progress", *SETS]) == 0
    s3 = pafs.FileSystem.from_uri(uri)[0]  # the endpoint from AWS_ENDPOINT_URL, as the run itself
    objects = _s3_objects(s3, f"{bucket}/tiny")
    for t in ("t0", "t1"):
        steps = [s for s, _ in ckpt.list_checkpoints(f"{uri}/teachers/{t}")]
        assert len(steps) == cfg.teacher.keep and steps[-1] == cfg.teacher.steps, objects
    shards = [o for o in objects if o.startswith("labels/part-") and o.endswith(".parquet")]
    assert len(shards) >= 4 and "labels/manifest.json" in objects
    assert {"config.yaml", "config.hash", "report.json", "report.md", "eval/cache.json"} <= set(objects)
    assert any(o.startswith("vis/") and o.endswith(".png") for o in objects)
    assert not [o for o in objects if "/.tmp-" in o or o.startswith(".tmp-")], "temp objects left in the bucket"

    table = pq.read_table(f"{bucket}/tiny/{shards[0]}", filesystem=s3)  # plain pyarrow, straight from S3
    h, w = table.column("height")[0].as_py(), table.column("width")[0].as_py()
    flow = np.stack([np.frombuffer(b, np.uint8).reshape(2, -1).T.copy().view("<i2").reshape(h, w, 2)
                     for b in table.column("flow_fw").to_pylist()])  # format 3's documented decode
    assert flow.ndim == 4 and flow.shape[-1] == 2 and np.isfinite(flow).all()

    with s3.open_input_stream(f"{bucket}/tiny/report.json") as fh:
        report = json.loads(fh.readall())
    assert {"teacher0", "ensemble", "student"} <= {r["model"] for r in report["results"]}
    assert ckpt.list_checkpoints(f"{uri}/student")

    assert cli(["run", "--preset", "tiny", "--run-dir", uri, "--no-progress", *SETS]) == 0
    with s3.open_input_stream(f"{bucket}/tiny/report.json") as fh:
        again = json.loads(fh.readall())
    assert again["recomputed"] == [], again["recomputed"]
    assert _s3_objects(s3, f"{bucket}/tiny") == objects


def test_training_into_an_object_store_resumes_bitwise():
    """A teacher trained into mock:// in two calls (stopped after 3 steps) ends bitwise equal to one uninterrupted
    run; state.json and checkpoints live in the store."""
    torch.set_num_threads(1)
    cfg = load_config(preset="tiny", overrides=["teacher.steps=6", "teacher.ckpt_every=3", "device=cpu"])
    split = RunDirectory.open("mock://store/split", cfg)
    first = train_teacher(cfg, 0, split.teacher_dir(0), stop_after=3)
    assert first.step == 3 and read_state(split.teacher_dir(0))["step"] == 3
    second = train_teacher(cfg, 0, split.teacher_dir(0))
    assert second.resumed_from == 3 and read_state(split.teacher_dir(0))["finished"]
    whole = RunDirectory.open("mock://store/whole", cfg)
    train_teacher(cfg, 0, whole.teacher_dir(0))
    a = ckpt.load_model_weights(split.final_checkpoint(split.teacher_dir(0)))[0]
    b = ckpt.load_model_weights(whole.final_checkpoint(whole.teacher_dir(0)))[0]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_object_store_run_directory_guards_and_retires():
    """On a store: another config is refused (naming the run directory), a stage trained with another config is
    moved aside with all its objects, and manifests round-trip."""
    cfg = load_config(preset="tiny", overrides=["teacher.steps=2", "teacher.ckpt_every=1"])
    run = RunDirectory.open("mock://store/guard", cfg)
    train_teacher(cfg, 0, run.teacher_dir(0))
    before = run.fs.listdir(run.teacher_dir(0))
    with pytest.raises(ConfigError, match="mock://store/guard.*another config"):
        RunDirectory.open("mock://store/guard", load_config(preset="tiny", overrides=["seed=3"]))
    run.retire_if_stale(run.teacher_dir(0), "a-different-hash")
    stale = [n for n in run.fs.listdir("teachers") if n.startswith("t0.stale-")]
    assert len(stale) == 1 and run.fs.listdir(run.path("teachers", stale[0])) == before
    assert read_state(run.teacher_dir(0)) is None and not ckpt.list_checkpoints(run.teacher_dir(0))
    run.write_manifest(run.path("labels"), {"fingerprint": "abc", "shards": []})
    assert run.read_manifest(run.path("labels")) == {"fingerprint": "abc", "shards": []}
    run.fs.write_text_atomic("labels/manifest.json", "{not json")
    assert run.read_manifest(run.path("labels")) == {}
