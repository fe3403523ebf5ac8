"""The Ray pipeline end to end on the tiny preset: artifacts, resume rules, shards read with plain pyarrow, the
cluster launcher file and a real `ray job submit`."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from distillflow.orchestrator.cli import main as cli
from distillflow.tasks.io import checkpoint as ckpt
from tests.reference_run import PAIRS, SETS, reference_config

REPO = Path(__file__).resolve().parents[1]
# the `ray` marker: tests/conftest.py adds it to every test that uses ray_session


#: the suite's reference run (tests/reference_run.py): the tiny preset made smaller still
CFG = reference_config()


def _run(run_dir: Path, *extra: str) -> int:
    """``distillflow run`` of the reference config (``extra`` after it)."""
    return cli(["run", "--preset", "tiny", "--run-dir", str(run_dir), "--no-progress", *SETS, *extra])


def _report(run_dir: Path) -> dict:
    return json.loads((run_dir / "report.json").read_text())


def _snapshot(run_dir: Path) -> dict[str, float]:
    """mtime of every checkpoint and shard (a rerun that recomputes nothing leaves them all alone)."""
    return {str(p.relative_to(run_dir)): p.stat().st_mtime_ns
            for p in run_dir.rglob("*") if p.suffix in (".pt", ".parquet")}


@pytest.fixture
def tiny_run(reference_run) -> Path:
    """The suite's reference run (tests/conftest.py): read here, or copied before anything writes."""
    return reference_run.root


def test_tiny_run_leaves_every_artifact(tiny_run):
    for t in ("t0", "t1"):
        steps = [s for s, _ in ckpt.list_checkpoints(tiny_run / "teachers" / t)]
        assert len(steps) == CFG.teacher.keep and steps[-1] == CFG.teacher.steps
    shards = sorted((tiny_run / "labels").glob("part-*.parquet"))
    assert len(shards) >= PAIRS // CFG.labels.shard_size
    manifest = json.loads((tiny_run / "labels" / "manifest.json").read_text())
    members = CFG.teacher.count * CFG.labels.members_per_teacher
    assert all(s["status"] == "done" for s in manifest["shards"]) and len(manifest["members"]) == members
    assert ckpt.list_checkpoints(tiny_run / "student")
    report = _report(tiny_run)
    models = {r["model"] for r in report["results"]}
    assert {"teacher0", "ensemble", "student", "teachers"} <= models
    teachers = next(r for r in report["results"] if r["model"] == "teachers")  # 2 teachers × their members
    assert teachers["members"] == members and teachers["std"]["epe_all"] >= 0
    assert f"teachers ({members} members)" in (tiny_run / "report.md").read_text()
    for r in report["results"]:
        assert r["mean"]["epe_all"] > 0 and r["mean"]["epe_occ"] is not None
    # every result row, and the "members" row: how much each teacher's last 5 checkpoints differ
    assert (tiny_run / "report.md").read_text().count("| synthetic") == len(report["results"]) + 1
    assert set(report["members"]["teachers"]) == {"t0", "t1"} and report["members"]["pairwise_epe"] > 0
    last = [CFG.teacher.steps - CFG.teacher.ckpt_every * k for k in reversed(range(CFG.labels.members_per_teacher))]
    assert all(t["steps"] == last for t in report["members"]["teachers"].values())
    assert list((tiny_run / "vis").glob("*.png"))
    assert not [p for p in tiny_run.rglob(".tmp-*")]
    # a run that learnt trips no degenerate-training guard (tests/test_guards.py has the runs that do); the label
    # statistics the guards read are in the manifest
    assert [w for w in report["warnings"] if w["degenerate"]] == []
    assert "Warnings: degenerate training" not in (tiny_run / "report.md").read_text()
    assert all(s["flow_px"] > 0 and 0 < s["confident_fw"] < 1 for s in manifest["shards"])  # guard: their mean
    # what the teachers' occlusion-aware phase saw is in the report; a notice, when there is one, is listed apart
    for name in ("t0", "t1"):
        teacher = report["stages"]["teachers"][name]
        assert 0 <= teacher["occ_maps_dropped"] <= 1 and 0 < teacher["occ_checked"] <= 1, teacher
    notices = [w for w in report["warnings"] if not w["degenerate"]]
    assert all(w["guard"] == "occlusion_dropped" for w in notices)
    assert ("## Notices" in (tiny_run / "report.md").read_text()) == bool(notices)


def test_every_stage_leaves_its_curves_and_the_report_links_their_picture(tiny_run):
    """metrics.jsonl in each teacher's and the student's folder, one line per log_every step; RUN/vis/curves.png
    drawn from them (two rows: the teachers, the student) and linked from report.md."""
    import cv2

    for folder, stage in (("teachers/t0", CFG.teacher), ("teachers/t1", CFG.teacher), ("student", CFG.student)):
        lines = [json.loads(t) for t in (tiny_run / folder / "metrics.jsonl").read_text().splitlines()]
        every = stage.log_every
        assert [line["step"] for line in lines] == list(range(every, stage.steps + 1, every)), folder
        assert all(np.isfinite(line["loss_ema"]) and line["lr"] > 0 for line in lines)
    picture = cv2.imread(str(tiny_run / "vis" / "curves.png"))
    assert picture is not None and picture.shape[0] > 400
    assert _report(tiny_run)["curves"] == "vis/curves.png"
    assert "![training curves](vis/curves.png)" in (tiny_run / "report.md").read_text()


def test_rerun_recomputes_nothing(tiny_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)  # copy2: modification times kept
    before = _snapshot(run_dir)
    assert _run(run_dir) == 0
    report = _report(run_dir)
    assert report["recomputed"] == []
    assert report["stages"]["labels"]["computed"] == 0 and report["stages"]["eval"]["computed"] == 0
    assert _snapshot(run_dir) == before


def test_shard_reads_with_plain_pyarrow(tiny_run):
    manifest = json.loads((tiny_run / "labels" / "manifest.json").read_text())
    ids = []
    for entry in manifest["shards"]:
        table = pq.read_table(tiny_run / "labels" / entry["name"])          # no project code involved
        meta = table.schema.metadata
        assert meta[b"distillflow.ensemble_fingerprint"].decode() == manifest["fingerprint"]
        assert meta[b"distillflow.format"] == b"3" and meta[b"distillflow.flow_scale"] == b"64"
        h, w = table.column("height")[0].as_py(), table.column("width")[0].as_py()
        # format 3 (docs/shard-format.md): a blob per row; int16 flows in two byte planes, at 1/64 px
        flow = np.stack([np.frombuffer(b, np.uint8).reshape(2, -1).T.copy().view("<i2").reshape(h, w, 2)
                         for b in table.column("flow_fw").to_pylist()]) / 64
        conf = np.stack([np.frombuffer(b, np.uint8).reshape(h, w) for b in table.column("conf_fw").to_pylist()])
        assert flow.shape == (table.num_rows, h, w, 2) and flow.dtype == np.float64
        assert conf.shape == (table.num_rows, h, w) and set(np.unique(conf)) <= {0, 1}
        assert np.isfinite(flow).all()
        ids += table.column("sample_id").to_pylist()
    assert len(ids) == len(set(ids)) == PAIRS                               # every pair exactly once


def test_ray_data_reads_the_runs_labels_as_pyarrow_does(tiny_run):
    """docs/data.md: ``ray.data.read_parquet(RUN/labels)`` yields the flows, confidences and frames as NumPy arrays."""
    import ray.data

    labels = tiny_run / "labels"
    rows = ray.data.read_parquet(str(labels), file_extensions=["parquet"]).take_all()
    assert len(rows) == PAIRS
    by_id = {r["sample_id"]: r for r in rows}
    table = pq.read_table(sorted(map(str, labels.glob("part-*.parquet"))))   # plain pyarrow, every shard
    ids = table.column("sample_id").to_pylist()
    for name in ("flow_fw", "flow_bw", "conf_fw", "conf_bw", "spread_fw", "spread_bw"):
        want = table.column(name).to_pylist()  # format 3: one blob of bytes per row
        got = [bytes(by_id[i][name]) for i in ids]
        assert got == want, name
    assert [by_id[i]["img1_png"] for i in ids] == table.column("img1_png").to_pylist()


def _to_format_1(run_dir: Path) -> None:
    """Rewrite a run's shards as the code before format 2 wrote them (float32 tensors), manifest updated."""
    from distillflow.tasks.labels.shards import shard_metadata, shard_rows, write_shard

    manifest_path = run_dir / "labels" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    for entry in manifest["shards"]:
        path = run_dir / "labels" / entry["name"]
        meta = {k: v for k, v in shard_metadata(path).items() if k not in ("rows", "frames")}
        info = write_shard(path, list(shard_rows(path)), metadata=meta, version="1")
        entry.update(sha256=info["sha256"], bytes=info["bytes"])
    manifest_path.write_text(json.dumps(manifest))


def test_format_1_run_keeps_working_and_label_force_rewrites_it_in_the_current_format(tiny_run, tmp_path):
    from distillflow.tasks.labels.shards import FORMAT_VERSION, shard_metadata, shard_rows

    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    _to_format_1(run_dir)
    shards = sorted((run_dir / "labels").glob("part-*.parquet"))
    old_rows = [r for p in shards for r in shard_rows(p)]
    before = _snapshot(run_dir)
    assert _run(run_dir) == 0                      # read, revalidated and reused: nothing recomputed
    report = _report(run_dir)
    assert report["recomputed"] == [] and report["stages"]["labels"]["computed"] == 0
    assert _snapshot(run_dir) == before and all(shard_metadata(p)["format"] == "1" for p in shards)
    assert cli(["label", "--preset", "tiny", "--run-dir", str(run_dir), "--no-progress", *SETS, "--force"]) == 0
    assert all(shard_metadata(p)["format"] == FORMAT_VERSION == "3" for p in shards)
    new_rows = [r for p in shards for r in shard_rows(p)]        # relabelled by the same ensemble: same labels
    assert [r["sample_id"] for r in new_rows] == [r["sample_id"] for r in old_rows]
    for a, b in zip(old_rows, new_rows):
        assert np.abs(a["flow_fw"] - b["flow_fw"]).max() <= 1 / 128 and np.array_equal(a["img1"], b["img1"])
    manifest = json.loads((run_dir / "labels" / "manifest.json").read_text())
    assert all(s["status"] == "done" for s in manifest["shards"])


def test_more_teachers_trains_only_the_new_one(tiny_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    old = _snapshot(run_dir)
    assert _run(run_dir, "--teachers", "3") == 0
    report = _report(run_dir)
    teachers = report["stages"]["teachers"]
    assert teachers["t0"]["status"] == teachers["t1"]["status"] == "reused"
    assert teachers["t2"]["status"] == "trained"
    labels = report["stages"]["labels"]
    assert labels["members"] == 3 * CFG.labels.members_per_teacher and labels["computed"] >= PAIRS // CFG.labels.shard_size
    new = _snapshot(run_dir)
    for name, mtime in old.items():
        if name.startswith("teachers/"):
            assert new[name] == mtime, f"{name} was rewritten"
    assert any(k.startswith("student.stale-") for k in os.listdir(run_dir)), "old student kept aside"


def test_another_config_is_refused_unless_forced(tiny_run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    before = _snapshot(run_dir)
    assert _run(run_dir, "--set", "student.steps=25") == 2
    err = capsys.readouterr().err
    assert "made with another config" in err and "--force" in err
    assert _snapshot(run_dir) == before
    assert _run(run_dir, "--set", "student.steps=25", "--force") == 0
    report = _report(run_dir)
    assert report["stages"]["teachers"]["t0"]["status"] == "reused"
    assert report["stages"]["labels"]["computed"] == 0
    assert report["stages"]["student"]["status"] == "trained" and report["stages"]["student"]["steps"] == 25


def test_init_checkpoint_is_pinned_and_outlives_its_source(tiny_run, tmp_path, capsys):
    """teacher.init_checkpoint is copied into RUN/teachers/init.pt: once the source is gone (another run's rotation
    deleted it), the same command reuses every stage; a run directory without the copy is refused, naming it."""
    source_dir = tmp_path / "source"
    shutil.copytree(tiny_run / "teachers" / "t0", source_dir)
    source = str(sorted(source_dir.glob("ckpt-*.pt"))[-1])
    adapt = ["--set", f"teacher.init_checkpoint={source}", "--set", "teacher.steps=10", "--set", "student.steps=5"]
    run_dir = tmp_path / "adapted"
    assert _run(run_dir, *adapt) == 0
    pinned = run_dir / "teachers" / "init.pt"
    assert pinned.read_bytes() == Path(source).read_bytes() and ckpt.verify_checkpoint(pinned)
    assert json.loads((run_dir / "teachers" / "init.json").read_text())["source"] == source
    before = _snapshot(run_dir)
    for suffix in ("", ".sha256"):
        os.remove(source + suffix)
    capsys.readouterr()
    assert _run(run_dir, *adapt) == 0
    report = _report(run_dir)
    assert report["recomputed"] == [] and _snapshot(run_dir) == before
    assert f"teacher.init_checkpoint {source} is gone" in capsys.readouterr().err
    assert _run(tmp_path / "fresh", *adapt) == 2
    err = capsys.readouterr().err
    assert f"teacher.init_checkpoint = {source}: no such checkpoint" in err and "no pinned copy" in err


def test_allow_partial_labels_with_the_finished_teachers(ray_session, tmp_path, capsys):
    from distillflow.tasks.training.stages import train_teacher

    run_dir = tmp_path / "run"
    command = ["--preset", "tiny", "--run-dir", str(run_dir), "--no-progress", *SETS]
    assert cli(["teachers", *command, "--teachers", "1"]) == 0
    train_teacher(CFG, 1, run_dir / "teachers" / "t1", stop_after=4)         # t1 stopped mid-way
    assert cli(["label", *command]) == 2
    err = capsys.readouterr().err
    assert f"t1 (step 4/{CFG.teacher.steps})" in err and "--allow-partial" in err
    assert cli(["label", *command, "--allow-partial"]) == 0
    manifest = json.loads((run_dir / "labels" / "manifest.json").read_text())
    assert len(manifest["members"]) == CFG.labels.members_per_teacher
    assert all(m.startswith("t0/") for m in manifest["members"])


def test_cluster_yaml_passes_rays_own_validation():
    from ray.autoscaler._private.util import prepare_config, validate_config

    config = yaml.safe_load((REPO / "cluster.yaml").read_text())
    validate_config(prepare_config(config))
    kinds = config["available_node_types"]
    assert any(k["resources"].get("GPU", 0) >= 1 for k in kinds.values())
    assert any("pip install" in c for c in config["setup_commands"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: the tiny preset with one teacher of 10 steps (its last 5 checkpoints the ensemble) and 5 student steps: what a
#: submitted job runs is the driver's pipeline, tested in full by the tests above
SMALLER = ["--set", "teacher.count=1", "--set", "teacher.steps=10", "--set", "teacher.ckpt_every=2",
           "--set", "student.steps=5"]


@pytest.mark.slow
def test_job_submission_runs_the_tiny_preset(tmp_path):
    """`ray start --head` on 127.0.0.1, then `ray job submit -- distillflow run --preset tiny` (fewer steps)."""
    bin_dir = Path(sys.executable).parent
    port, dash = _free_port(), _free_port()
    # Ray 2.60 heads use token authentication; the CLI clients need RAY_AUTH_MODE=token to send the token
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_MODE="token")
    env.pop("RAY_ADDRESS", None)
    temp = Path("/tmp") / f"rayjob{os.getpid()}"
    head = subprocess.Popen(
        [str(bin_dir / "ray"), "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
         "--num-cpus=2", "--include-dashboard=true", "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}",
         # the session's own Ray holds the default agent ports (52365, ...): give this head free ones
         f"--dashboard-agent-listen-port={_free_port()}", f"--dashboard-agent-grpc-port={_free_port()}",
         f"--runtime-env-agent-port={_free_port()}", f"--metrics-export-port={_free_port()}",
         f"--temp-dir={temp}", "--disable-usage-stats"],
        env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run_dir = tmp_path / "job-run"
    try:
        address = f"http://127.0.0.1:{dash}"
        deadline = time.time() + 60
        while time.time() < deadline:
            probe = subprocess.run([str(bin_dir / "ray"), "job", "list", "--address", address], env=env,
                                   capture_output=True, text=True)
            if probe.returncode == 0:
                break
            time.sleep(1)
        else:
            pytest.fail("the local Ray head did not start its job server within 60 s")
        submit = [str(bin_dir / "ray"), "job", "submit", "--address", address, "--working-dir", str(REPO), "--",
                  str(bin_dir / "distillflow"), "run", "--preset", "tiny", "--run-dir", str(run_dir),
                  "--no-progress", *SMALLER]
        deadline = time.time() + 90
        while True:  # the head's job agent comes up a little after its HTTP server
            done = subprocess.run(submit, env=env, capture_output=True, text=True, timeout=300)
            if "No available agent" not in done.stderr + done.stdout or time.time() > deadline:
                break
            time.sleep(2)
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
        assert "succeeded" in (done.stdout + done.stderr).lower()
        report = _report(run_dir)
        assert {"ensemble", "student"} <= {r["model"] for r in report["results"]}
    finally:
        os.killpg(head.pid, signal.SIGKILL)
        head.wait(timeout=30)
        shutil.rmtree(temp, ignore_errors=True)


def test_finetune_then_semi_supervised_distillation(tiny_run, tmp_path):
    """Supervised fine-tuning on labelled pairs (standardised inputs), then self-annotation of the raw training
    data with the fine-tuned model and training on the mix; both stages resume like the others."""
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    stage = ["--set", "finetune.enabled=true", "--set", 'finetune.data=["synthetic?split=train&n=4&size=64x96"]',
             "--set", "finetune.steps=6", "--set", "finetune.ckpt_every=3", "--set", "finetune.batch_size=2",
             "--set", "finetune.crop=[64, 96]", "--set", "finetune.semi_supervised=true",
             "--set", "finetune.semi_steps=4"]
    assert cli(["finetune", "--preset", "tiny", "--run-dir", str(run_dir), "--no-progress", "--force", *SETS,
                *stage]) == 0
    for folder, steps in (("finetune", 6), ("semi", 4)):
        found = ckpt.latest_valid_checkpoint(run_dir / folder)
        assert found is not None and found[0] == steps
        assert found[2]["extra"]["input_norm"] == "standardize"
    semi_manifest = json.loads((run_dir / "semi" / "labels" / "manifest.json").read_text())
    assert len(semi_manifest["members"]) == 1 and semi_manifest["members"][0].startswith("finetune/")
    assert sum(s["rows"] for s in semi_manifest["shards"]) == PAIRS
    # the whole run with the same settings now reuses everything but evaluates the fine-tuned models too
    assert _run(run_dir, *stage) == 0
    report = _report(run_dir)
    assert report["stages"]["finetune"]["status"] == "reused"
    assert {"finetuned", "semi"} <= {r["model"] for r in report["results"]}
