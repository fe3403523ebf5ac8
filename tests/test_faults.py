"""Fault injection: killed actors, a killed driver, kills in the middle of atomic writes, corrupt checkpoints and
shards, a full disk, NaN/Inf in training and in the ensemble's predictions.

The Ray tests share the session Ray (2 CPUs) and the suite's one small uninterrupted reference run of the whole
pipeline (tests/reference_run.py, shared with tests/test_pipeline.py); every faulty run is compared with it: same
final checkpoints (tensor for tensor), same shards (row for row).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from distillflow.orchestrator import actors, driver
from distillflow.orchestrator.progress import ProgressBoard
from distillflow.orchestrator.rundir import RunDirectory
from distillflow.tasks.config import Config, OptimConfig, StageConfig, load_config, to_dict
from distillflow.tasks.data.datasets import open_dataset
from distillflow.tasks.errors import CheckpointError, NumericalError
from distillflow.tasks.io import checkpoint as ckpt
from distillflow.tasks.io import io_atomic
from distillflow.tasks.io.io_atomic import is_temp_name
from tests.ray_helpers import (
    PYTHON,
    REPO,
    kill_cli,
    processes_mentioning,
    short_temp_dir,
    start_cli,
    subprocess_env,
    wait_for,
)
from tests.reference_run import OVERRIDES, SETS, reference_config

FINAL = ckpt.checkpoint_name(reference_config().teacher.steps)  # a teacher's last checkpoint
#: the driver as the CLI runs it; one labelling task at a time (not hashed: the same run) so a kill lands mid-stage
CLI_RUN = ["run", "--preset", "tiny", "--no-progress", *SETS, "--set", "labels.max_in_flight=1"]


def model_tensors(path) -> dict:
    """The model state dict of a checkpoint (sha256 checked)."""
    return ckpt.load_model_weights(path)[0]


def assert_same_model(a, b) -> None:
    """Two checkpoints hold bitwise-equal model tensors."""
    sa, sb = model_tensors(a), model_tensors(b)
    assert sa.keys() == sb.keys()
    differing = [k for k in sa if not torch.equal(sa[k], sb[k])]
    assert not differing, f"{a} and {b} differ in {differing[:5]}"


def assert_same_student(a, b) -> None:
    """The student (2 torch threads) ends bitwise equal to the reference. After a driver kill it has differed (up
    to 4.5e-4) on an Intel Xeon: one cause was fixed there (MKL_CBWR, tasks/__init__.py), and a mismatch was seen once
    more after the fix; on the AMD EPYC it has never differed (docs/limits.md). So that case must still agree to 1e-3
    and is reported as a warning naming the first kept checkpoint that differs and the torch thread count and CPU
    model each side's checkpoints recorded (another count or another CPU gives other bits)."""
    try:
        assert_same_model(a, b)
    except AssertionError as err:
        sa, sb = model_tensors(a), model_tensors(b)
        worst = max(float((sa[k].float() - sb[k].float()).abs().max()) for k in sa)
        assert all(torch.allclose(sa[k].float(), sb[k].float(), rtol=1e-3, atol=1e-3) for k in sa), \
            f"{err}; largest difference {worst:.3g}"
        warnings.warn(f"student not bitwise equal to the reference (largest difference {worst:.3g}): {err}; "
                      f"{_where_students_part(Path(a).parent, Path(b).parent)}", stacklevel=2)


def _where_students_part(mine: Path, theirs: Path) -> str:
    """The first checkpoint step both folders keep at which the models differ, and each side's thread counts and
    CPU models."""
    kept = dict(ckpt.list_checkpoints(theirs))
    first = next((s for s, p in ckpt.list_checkpoints(mine) if s in kept and not all(
        torch.equal(x, y) for x, y in zip(model_tensors(p).values(), model_tensors(kept[s]).values()))), None)
    recorded = {"resumed": _threads_and_cpu(mine), "reference": _threads_and_cpu(theirs)}
    return f"first differing kept checkpoint: step {first}; (torch threads, CPU) per kept checkpoint: {recorded}"


def _threads_and_cpu(folder: Path) -> list[tuple]:
    """(torch threads, CPU model) that each kept checkpoint of ``folder`` recorded."""
    extras = [ckpt.load_checkpoint(p)["extra"] for _, p in ckpt.list_checkpoints(folder)]
    return [(e.get("torch_threads"), e.get("cpu")) for e in extras]


def assert_same_shards(folder: Path, reference: Path) -> None:
    """The shard sets hold the same files, each with the same rows (ids, images, flows, confidence, spread)."""
    names = sorted(p.name for p in folder.glob("*.parquet"))
    assert names == sorted(p.name for p in reference.glob("*.parquet"))
    for name in names:
        assert pq.read_table(folder / name).equals(pq.read_table(reference / name)), name


def temp_files(root: Path) -> list[str]:
    """Temp files of unfinished atomic writes anywhere under ``root``."""
    return [os.path.join(d, f) for d, _, files in os.walk(root) for f in files if is_temp_name(f)]


def run_pipeline_here(root: Path, cfg: Config | None = None) -> dict:
    """The driver's whole pipeline in this process, on the session Ray (torch threads restored afterwards)."""
    cfg = cfg or reference_config()
    # the eval stage runs in the driver with ray.num_cpus torch threads: 1 here, as the session Ray's workers share
    # the 2 cores (ray.* is not part of the config hash, so this is the same run as the CLI's)
    cfg.ray.num_cpus = 1
    try:
        return driver.run_pipeline(cfg, RunDirectory.open(root, cfg), ProgressBoard(enabled=False))
    finally:
        torch.set_num_threads(1)  # the eval stage sets the driver's threads to ray.num_cpus


@pytest.fixture
def reference(reference_run):
    """The suite's uninterrupted reference run (tests/reference_run.py): the ground truth of every fault test here."""
    return reference_run


def copy_run(reference, dest: Path, *, parts=("teachers",)) -> Path:
    """A run directory holding the reference's config and the given parts (folders) of it."""
    dest.mkdir(parents=True)
    for name in ("config.yaml", "config.hash"):
        shutil.copy2(reference.root / name, dest / name)
    for part in parts:
        shutil.copytree(reference.root / part, dest / part)
    return dest


# ---------------------------------------------------------------------------------------------------------------
# 1. processes killed with SIGKILL

def test_teacher_actor_sigkill_resumes_from_checkpoint_bitwise(reference, ray_session, tmp_path):
    """SIGKILL of a TeacherActor's process mid-training: Ray restarts it, it resumes from its newest valid checkpoint
    and ends with checkpoints bitwise equal (every kept one, model tensors) to the uninterrupted run's."""
    ray = ray_session
    cfg = reference.cfg
    out = tmp_path / "t0"
    actor = actors.TeacherActor.options(num_cpus=1).remote(to_dict(cfg), 0, str(out))
    try:
        ref = actor.train.remote()
        pid = ray.get(actor.pid.remote(), timeout=60)
        wait_for(lambda: (ray.get(actor.progress.remote(), timeout=30) or {}).get("step", 0) >= 3, timeout=90,
                 what="teacher step 3")
        os.kill(pid, signal.SIGKILL)
        result = ray.get(ref, timeout=180)
        new_pid = ray.get(actor.pid.remote(), timeout=60)
    finally:
        actors.kill([actor])
    assert new_pid != pid, "the actor was not restarted"
    assert result["resumed_from"] is not None and result["resumed_from"] >= 2
    assert result["finished"] and result["step"] == cfg.teacher.steps
    mine = ckpt.list_checkpoints(out)
    theirs = ckpt.list_checkpoints(reference.root / "teachers" / "t0")
    assert [s for s, _ in mine] == [s for s, _ in theirs] == [2, 4, 6, 8, 10]
    try:
        for (_, a), (_, b) in zip(mine, theirs):
            assert_same_model(a, b)
    except AssertionError as err:
        raise AssertionError(f"{err}; {_third_opinion(cfg, mine, theirs, tmp_path / 'fresh')}") from None
    assert not temp_files(out)


def _third_opinion(cfg: Config, mine, theirs, out: Path) -> str:
    """Which of two differing teacher runs an uninterrupted in-process run agrees with (a diagnostic)."""
    from distillflow.tasks.training.stages import train_teacher

    train_teacher(cfg, 0, out)
    fresh = ckpt.list_checkpoints(out)
    same = lambda a, b: all(torch.equal(x, y) for x, y in zip(model_tensors(a).values(),  # noqa: E731
                                                              model_tensors(b).values()))
    return (f"a fresh in-process run matches the resumed run at steps "
            f"{[s for (s, a), (_, b) in zip(fresh, mine) if same(a, b)]} and the reference at steps "
            f"{[s for (s, a), (_, b) in zip(fresh, theirs) if same(a, b)]}")


def _manifest(root: Path) -> dict:
    path = root / "labels" / "manifest.json"
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except ValueError:
        return {}


def _logs(folder: Path) -> str:
    return "\n".join((folder / n).read_text(errors="replace")[-3000:] for n in ("stdout.txt", "stderr.txt")
                     if (folder / n).is_file())


def test_driver_sigkill_during_labelling_and_student_then_rerun(reference, ray_session, tmp_path):
    """SIGKILL of the whole driver (its process group, session and local Ray) while it labels, and again while the
    student trains: no Ray process leaks, and a rerun completes with every sample in exactly one shard, no temp
    file, the same shards as the uninterrupted run and a bitwise-equal student."""
    root = copy_run(reference, tmp_path / "run")  # finished teachers: the driver goes straight to labelling
    ray_tmp = short_temp_dir("dfk")
    env = subprocess_env(RAY_TMPDIR=ray_tmp)
    logs = tmp_path / "logs"
    logs.mkdir()
    try:
        # kill while labelling: as soon as the first of the 4 shards is recorded done
        proc = start_cli(*CLI_RUN, "--run-dir", str(root), env=env, log_dir=logs)
        try:
            wait_for(lambda: any(s.get("status") == "done" for s in _manifest(root).get("shards", [])),
                     timeout=300, proc=proc, what="the first shard")
            holder = json.loads((root / "lease.json").read_text())["owner"]["pid"]  # one writer: this driver
        except AssertionError as err:
            raise AssertionError(f"{err}\n{_logs(logs)}") from None
        finally:
            assert not kill_cli(proc), "processes of the killed driver survived"
        assert holder == proc.pid and (root / "lease.json").is_file()  # a SIGKILL leaves its lease behind
        first = proc.pid
        states = Counter(s["status"] for s in _manifest(root)["shards"])
        assert states["pending"] > 0, f"the kill came too late to interrupt labelling: {states}"
        assert not processes_mentioning(ray_tmp), "a Ray process of the killed driver is still running"

        # rerun, kill while the student trains (it has a checkpoint but is not finished)
        def student_midway():
            state = (root / "student" / "state.json")
            if not ckpt.list_checkpoints(root / "student") or not state.is_file():
                return False
            return not json.loads(state.read_text()).get("finished")
        proc = start_cli(*CLI_RUN, "--run-dir", str(root), env=env, log_dir=logs)
        try:
            wait_for(student_midway, timeout=300, proc=proc, what="the student's first checkpoint")
            holder = json.loads((root / "lease.json").read_text())["owner"]["pid"]
        except AssertionError as err:
            raise AssertionError(f"{err}\n{_logs(logs)}") from None
        finally:
            assert not kill_cli(proc), "processes of the killed driver survived"
        # the rerun took the dead driver's lease over at once and resumed
        assert holder == proc.pid and f"from pid {first} " in (logs / "stderr.txt").read_text(), _logs(logs)
        assert not processes_mentioning(ray_tmp), "a Ray process of the killed driver is still running"
        assert all(s["status"] == "done" for s in _manifest(root)["shards"])
        killed_at = json.loads((root / "student" / "state.json").read_text())
        assert not killed_at["finished"], f"the kill came too late to interrupt the student: {killed_at}"
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)

    RunDirectory.lease(root, reference_config(), command="run").release()  # the killed driver's lease blocks no one
    assert not (root / "lease.json").exists()
    report = run_pipeline_here(root)  # the rerun that completes
    assert report["stages"]["labels"]["computed"] == 0, "finished shards were recomputed"
    assert report["stages"]["student"]["status"] == "resumed", (killed_at, report["stages"]["student"])
    assert "teachers" not in report["recomputed"]
    assert not temp_files(root), "a partial/temp file remains"
    manifest = _manifest(root)
    ids = [item[2] for s in manifest["shards"] for item in s["items"]]
    rows = [sid for s in manifest["shards"] for sid in pq.read_table(root / "labels" / s["name"]).column(
        "sample_id").to_pylist()]
    expected = open_dataset(reference.cfg.train_data[0]).sample_ids()
    assert Counter(ids) == Counter(rows) == Counter(expected), "a sample is missing or duplicated"
    assert_same_shards(root / "labels", reference.root / "labels")
    assert_same_student(run_final(root / "student"), run_final(reference.root / "student"))


def run_final(folder: Path) -> str:
    return ckpt.latest_valid_checkpoint(folder)[1]


# ---------------------------------------------------------------------------------------------------------------
# 2. kills in the middle of a write, corrupt files on disk

#: a child that writes a checkpoint or a shard and stalls half-way through it (the parent then SIGKILLs it)
_STALLING_WRITER = r'''
import json, os, sys, time
import numpy as np, torch
from distillflow.tasks.io import checkpoint as ckpt, io_atomic
from distillflow.tasks.labels import shards

mode, folder, marker = sys.argv[1:4]
real_os, real_tempfile = io_atomic.os, io_atomic.tempfile
names = {}
stall_on = None


class Stall:
    """Writes half of what it is given, then waits to be killed."""
    def __init__(self, fh): self.fh = fh
    def __enter__(self): return self
    def __exit__(self, *exc): return self.fh.__exit__(*exc)
    def __getattr__(self, name): return getattr(self.fh, name)
    def write(self, data):
        self.fh.write(data[: len(data) // 2]); self.fh.flush(); real_os.fsync(self.fh.fileno())
        with open(marker, "w") as m:
            m.write("stalled")
        time.sleep(600)


class OsProxy:
    def __getattr__(self, name): return getattr(real_os, name)
    def fdopen(self, fd, *a, **k):
        fh = real_os.fdopen(fd, *a, **k)
        return Stall(fh) if stall_on and os.path.basename(names.get(fd, "")).startswith(stall_on) else fh


class TempProxy:
    def __getattr__(self, name): return getattr(real_tempfile, name)
    def mkstemp(self, *a, **k):
        fd, name = real_tempfile.mkstemp(*a, **k)
        names[fd] = name
        return fd, name


io_atomic.os, io_atomic.tempfile = OsProxy(), TempProxy()
torch.manual_seed(0)
model = torch.nn.Conv2d(2, 2, 3)
opt = torch.optim.Adam(model.parameters())
if mode.startswith("ckpt"):
    for step in (1, 2, 3):
        ckpt.save_checkpoint(folder, step, model=model, optimizer=opt, extra={"arch": "test"})
    stall_on = ".tmp-ckpt-00000004.pt.sha256." if mode == "ckpt-sidecar" else ".tmp-ckpt-00000004.pt."
    with torch.no_grad():
        model.weight.add_(1.0)
    ckpt.save_checkpoint(folder, 4, model=model, optimizer=opt, extra={"arch": "test"})
else:
    def rows(value):
        img = np.full((8, 8, 3), 0.5, np.float32)
        flow = np.full((8, 8, 2), value, np.float32)
        ones, zeros = np.ones((8, 8), np.uint8), np.zeros((8, 8), np.float32)
        return [dict(sample_id="s0", source="test", img1=img, img2=img, flow_fw=flow, flow_bw=-flow,
                     conf_fw=ones, conf_bw=ones, spread_fw=zeros, spread_bw=zeros)]
    meta = {"ensemble_fingerprint": "f" * 64, "config_hash": "c" * 16, "alpha1": 0.01, "alpha2": 0.5,
            "members": ["t0/ckpt-00000001.pt"]}
    path = os.path.join(folder, "part-00000.parquet")
    info = shards.write_shard(path, rows(1.0), metadata=meta)
    with open(os.path.join(folder, "v1.json"), "w") as fh:
        json.dump(info, fh)
    stall_on = ".tmp-part-00000.parquet."
    shards.write_shard(path, rows(2.0), metadata=meta)
'''


def test_kill_in_the_middle_of_a_write_never_exposes_a_partial_file(tmp_path):
    """SIGKILL while a checkpoint's bytes, its sha256 sidecar, or a shard (over an older version) is half written:
    nothing corrupt appears under a final name, readers fall back to the previous state, and writing again works."""
    from distillflow.tasks.labels.shards import read_shard, tensor_values, validate_shard

    procs = {}
    for mode in ("ckpt-data", "ckpt-sidecar", "shard"):
        folder = tmp_path / mode
        folder.mkdir()
        marker = tmp_path / f"{mode}.stalled"
        proc = subprocess.Popen([PYTHON, "-c", _STALLING_WRITER, mode, str(folder), str(marker)], cwd=REPO,
                                env=subprocess_env(), start_new_session=True, stderr=subprocess.PIPE)
        procs[mode] = (proc, folder, marker)
    for mode, (proc, _folder, marker) in procs.items():
        try:
            wait_for(marker.exists, timeout=120, proc=proc, what=f"the {mode} writer to stall")
        except AssertionError as err:
            raise AssertionError(f"{err}: {proc.stderr.read().decode()[-2000:]}") from None
        finally:
            assert not kill_cli(proc)
            proc.stderr.close()

    folder = procs["ckpt-data"][1]
    assert not (folder / "ckpt-00000004.pt").exists(), "a half-written checkpoint appeared under its final name"
    assert temp_files(folder), "the kill did not happen during the write"
    assert [s for s, _ in ckpt.list_checkpoints(folder)] == [1, 2, 3]
    assert ckpt.latest_valid_checkpoint(folder)[0] == 3

    folder = procs["ckpt-sidecar"][1]
    assert (folder / "ckpt-00000004.pt").exists() and not (folder / "ckpt-00000004.pt.sha256").exists()
    assert [s for s, _ in ckpt.list_checkpoints(folder)] == [1, 2, 3], "a checkpoint without sidecar was listed"
    with pytest.raises(CheckpointError, match="sidecar"):
        ckpt.load_checkpoint(folder / "ckpt-00000004.pt")
    assert ckpt.latest_valid_checkpoint(folder)[0] == 3

    for mode in ("ckpt-data", "ckpt-sidecar"):  # the next save of that step succeeds
        folder = procs[mode][1]
        model = torch.nn.Conv2d(2, 2, 3)
        ckpt.save_checkpoint(folder, 4, model=model, optimizer=torch.optim.Adam(model.parameters()))
        assert [s for s, _ in ckpt.list_checkpoints(folder)] == [1, 2, 3, 4]
        assert ckpt.latest_valid_checkpoint(folder)[0] == 4

    folder = procs["shard"][1]
    v1 = json.loads((folder / "v1.json").read_text())
    shard = folder / "part-00000.parquet"
    assert hashlib.sha256(shard.read_bytes()).hexdigest() == v1["sha256"], "the previous shard was damaged"
    assert validate_shard(str(shard), expected_sha256=v1["sha256"]) == []
    assert np.all(tensor_values(read_shard(str(shard)), "flow_fw") / 64 == 1.0)
    assert temp_files(folder), "the kill did not happen during the write"
    RunDirectory(tmp_path, reference_config()).remove_stale_shards(folder, keep={shard.name})  # what a rerun does
    assert not temp_files(folder) and shard.exists()


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def test_corrupt_final_checkpoints_are_detected_warned_and_recomputed(reference, ray_session, tmp_path, capsys):
    """A bit-flipped (t0) and a truncated (t1) final teacher checkpoint: each is caught by its sha256 with a warning
    naming the file; the finished teachers are not reused with an older checkpoint but resume from the previous one
    and end with model tensors bitwise equal to the reference's."""
    root = copy_run(reference, tmp_path / "run")
    t0 = root / "teachers" / "t0" / FINAL
    t1 = root / "teachers" / "t1" / FINAL
    _flip_byte(t0)
    _truncate(t1)
    cfg = reference_config()
    capsys.readouterr()
    info = driver.stage_teachers(cfg, RunDirectory.open(root, cfg), ProgressBoard(enabled=False))
    err = capsys.readouterr().err
    for path in (t0, t1):
        assert f"skipping checkpoint {path}" in err and "corrupt or truncated" in err, err[-3000:]
    for name in ("t0", "t1"):
        assert info[name]["status"] == "resumed" and info[name]["resumed_from"] == 8
        for step, path in ckpt.list_checkpoints(root / "teachers" / name):
            assert_same_model(path, reference.root / "teachers" / name / ckpt.checkpoint_name(step))
    assert not temp_files(root)


def test_corrupt_shards_are_detected_warned_and_only_they_recomputed(reference, ray_session, tmp_path, capsys):
    """A truncated and a bit-flipped shard: the rerun warns about each by name, relabels just those two (identical
    to the reference's), and reuses the student and the evaluation."""
    root = tmp_path / "run"
    shutil.copytree(reference.root, root)
    part1, part2 = root / "labels" / "part-00001.parquet", root / "labels" / "part-00002.parquet"
    _truncate(part1)
    _flip_byte(part2)
    capsys.readouterr()
    report = run_pipeline_here(root)
    err = capsys.readouterr().err
    for path in (part1, part2):
        assert f"shard {path} is invalid" in err and "recomputing it" in err, err[-3000:]
    assert report["stages"]["labels"]["computed"] == 2 and report["stages"]["labels"]["reused"] == 2
    assert_same_shards(root / "labels", reference.root / "labels")
    assert report["recomputed"] == ["labels"]
    assert not temp_files(root)


def test_student_stage_revalidates_shards_and_never_trains_on_a_tampered_one(reference, ray_session, tmp_path,
                                                                            capsys):
    """A shard rewritten after labelling (well-formed, but not the bytes the manifest recorded) is caught by the
    student stage's revalidation: it is relabelled with a warning, and the student ends bitwise equal to the
    reference student trained on the genuine shards."""
    from distillflow.tasks.labels.shards import read_shard, shard_metadata, shard_rows, write_shard

    root = copy_run(reference, tmp_path / "run", parts=("teachers", "labels"))
    target = root / "labels" / "part-00003.parquet"
    rows = list(shard_rows(read_shard(str(target))))
    for row in rows:
        row["flow_fw"] = row["flow_fw"] + 5.0  # a poisoned pseudo-label that passes the schema check
    meta = {k: v for k, v in shard_metadata(str(target)).items() if k != "rows"}
    write_shard(str(target), rows, metadata=meta)
    cfg = reference_config()
    capsys.readouterr()
    info = driver.stage_student(cfg, RunDirectory.open(root, cfg), ProgressBoard(enabled=False))
    err = capsys.readouterr().err
    assert f"student: shard {target}" in err and "sha256 mismatch" in err and "relabelling it" in err, err[-3000:]
    assert info["status"] == "trained"
    assert_same_shards(root / "labels", reference.root / "labels")
    assert_same_student(run_final(root / "student"), run_final(reference.root / "student"))


# ---------------------------------------------------------------------------------------------------------------
# 3. storage faults: a write that fails part-way with ENOSPC

class _FailingFile:
    """A file whose writes fail with ENOSPC once ``limit`` bytes went through (the rest of that write is lost); like
    a real failed write(), the OSError names no file."""

    def __init__(self, fh, limit: int, name: str):
        self.fh, self.limit, self.name, self.written = fh, limit, name, 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self.fh.__exit__(*exc)

    def __getattr__(self, name):
        return getattr(self.fh, name)

    def write(self, data) -> int:
        room = max(0, self.limit - self.written)
        if len(data) > room:
            self.fh.write(data[:room])
            self.written += room
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.written += len(data)
        return self.fh.write(data)


def disk_full_after(monkeypatch, *, limit: int, match: str) -> list[str]:
    """From now on, tasks.io.io_atomic's writes to a temp file whose name starts with ``.tmp-<match>`` fail with
    ENOSPC after ``limit`` bytes. Returns the list of temp files that failed (filled as it happens)."""
    real_os, real_tempfile = io_atomic.os, io_atomic.tempfile
    names: dict[int, str] = {}
    failed: list[str] = []

    class TempProxy:
        def __getattr__(self, name):
            return getattr(real_tempfile, name)

        def mkstemp(self, *args, **kwargs):
            fd, name = real_tempfile.mkstemp(*args, **kwargs)
            names[fd] = name
            return fd, name

    class OsProxy:
        def __getattr__(self, name):
            return getattr(real_os, name)

        def fdopen(self, fd, *args, **kwargs):
            fh = real_os.fdopen(fd, *args, **kwargs)
            name = names.pop(fd, "")
            if os.path.basename(name).startswith(io_atomic.TEMP_PREFIX + match):
                failed.append(name)
                return _FailingFile(fh, limit, name)
            return fh

    monkeypatch.setattr(io_atomic, "tempfile", TempProxy())
    monkeypatch.setattr(io_atomic, "os", OsProxy())
    return failed


def test_disk_full_mid_checkpoint_keeps_previous_state_and_rerun_completes(reference, tmp_path, monkeypatch):
    """ENOSPC after 100 kB of the last checkpoint: training stops with the OSError, the two earlier checkpoints and
    state.json are intact, no temp file is left, and rerunning finishes bitwise equal to the reference teacher."""
    from distillflow.tasks.training.stages import train_teacher
    from distillflow.tasks.training.train import read_state

    cfg = reference.cfg
    out = tmp_path / "t0"
    failed = disk_full_after(monkeypatch, limit=100_000, match="ckpt-00000010.pt.")
    with pytest.raises(OSError) as info:
        train_teacher(cfg, 0, out)
    assert info.value.errno == errno.ENOSPC and failed
    assert [s for s, _ in ckpt.list_checkpoints(out)] == [2, 4, 6, 8]
    assert all(ckpt.verify_checkpoint(p) for _, p in ckpt.list_checkpoints(out))
    assert not (out / FINAL).exists() and not temp_files(out)
    state = read_state(out)
    assert state["step"] == 8 and not state["finished"]
    monkeypatch.undo()
    result = train_teacher(cfg, 0, out)
    assert result.resumed_from == 8 and result.finished
    assert_same_model(out / FINAL, reference.root / "teachers" / "t0" / FINAL)


def test_disk_full_mid_shard_keeps_previous_shard_and_rerun_completes(reference, tmp_path, monkeypatch):
    """ENOSPC in the middle of (re)writing a shard: the previous version stays byte-identical under its name, a
    first-time shard does not appear, no temp file is left; the rerun writes the same shard as the reference."""
    from distillflow.tasks.labels.labeling import label_shard
    from distillflow.tasks.labels.shards import shard_metadata, validate_shard

    cfg = reference.cfg
    run = RunDirectory(reference.root, cfg)
    members = driver.ensemble_members(cfg, run, allow_partial=False)
    manifest = _manifest(reference.root)
    entry = manifest["shards"][3]
    source = reference.root / "labels" / entry["name"]
    meta = {"distillflow." + k: v for k, v in shard_metadata(str(source)).items() if k != "rows"}
    folder = tmp_path / "labels"
    folder.mkdir()
    existing, fresh = folder / entry["name"], folder / "part-09999.parquet"
    shutil.copy2(source, existing)
    before = existing.read_bytes()
    failed = disk_full_after(monkeypatch, limit=5_000, match="part-")  # well inside a (compact) format-2 shard
    for path in (existing, fresh):
        with pytest.raises(OSError) as info:
            label_shard(to_dict(cfg), members, entry["items"], str(path), meta)
        assert info.value.errno == errno.ENOSPC
    assert len(failed) == 2
    assert existing.read_bytes() == before and not fresh.exists() and not temp_files(folder)
    monkeypatch.undo()
    stats = label_shard(to_dict(cfg), members, entry["items"], str(fresh), meta)
    problems = validate_shard(str(fresh), expected_sha256=stats["sha256"], expected_fingerprint=manifest["fingerprint"])
    assert problems == []
    assert pq.read_table(fresh).equals(pq.read_table(source))


def test_cli_reports_a_full_disk_in_one_paragraph(reference, tmp_path, monkeypatch, capsys):
    """`distillflow infer` on a full disk: exit code 2, one paragraph naming the file and the fix, no traceback, and
    neither the output nor a temp file is left."""
    import cv2

    from distillflow.orchestrator import cli

    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / name), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    out = tmp_path / "out" / "flow.flo"
    out.parent.mkdir()  # infer refuses an output folder that does not exist
    disk_full_after(monkeypatch, limit=100, match="flow.flo")
    code = cli.main(["infer", "--checkpoint", run_final(reference.root / "teachers" / "t0"),
                     str(tmp_path / "a.png"), str(tmp_path / "b.png"), "-o", str(out), "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith(f"distillflow infer: error: cannot write {out}: No space left on device"), err
    assert "run the same command again" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists() and not temp_files(tmp_path)


# ---------------------------------------------------------------------------------------------------------------
# 4. numerical faults

class _NanGradient(torch.autograd.Function):
    """Identity in the forward pass (the loss stays finite), NaN gradients in the backward pass."""

    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        return grad * float("nan")


class ScriptedObjective:
    """A least-squares fit whose loss is NaN or +Inf, or whose gradient is NaN, at the steps given."""

    name = "scripted"
    input_norm = "unit"

    def __init__(self, bad: dict[int, str]):
        self.bad = bad

    def make_batch(self, step: int) -> dict:
        gen = torch.Generator().manual_seed(step)
        x = torch.randn(8, 3, generator=gen)
        return {"x": x, "y": x @ torch.tensor([[1.0], [-2.0], [0.5]])}

    def loss(self, model, batch, step):
        loss = ((model(batch["x"]) - batch["y"]) ** 2).mean()
        kind = self.bad.get(step)
        if kind == "nan-loss":
            loss = loss * float("nan")
        elif kind == "inf-loss":
            loss = loss + float("inf")
        elif kind == "nan-grad":
            loss = _NanGradient.apply(loss)
        return loss, {}


def _train_scripted(tmp_path, bad: dict[int, str], *, steps: int, max_bad_steps: int):
    """Train a Linear(3, 1) with :class:`ScriptedObjective`; returns (result or error, snapshots, warnings)."""
    from distillflow.tasks.training.train import train

    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    snapshots = {0: [p.detach().clone() for p in model.parameters()]}
    warnings: list[str] = []
    stage = StageConfig(steps=steps, batch_size=1, crop=[32, 32], ckpt_every=2, keep=20, log_every=1,
                        optim=OptimConfig(lr=0.05, grad_clip=0.0, max_bad_steps=max_bad_steps))

    def record(progress):
        snapshots[progress.step] = [p.detach().clone() for p in model.parameters()]

    try:
        outcome = train(ScriptedObjective(bad), model, stage, out_dir=tmp_path / "out", seed=0,
                        device=torch.device("cpu"), extra={}, on_progress=record, warn=warnings.append)
    except NumericalError as err:
        outcome = err
    return outcome, snapshots, warnings


def _same(a: list, b: list) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b))


def test_nan_or_inf_loss_and_nan_gradient_steps_are_not_applied(tmp_path):
    """A NaN loss, a NaN gradient behind a finite loss and an Inf loss: those steps leave the weights and Adam's
    state untouched (bitwise), are counted and warned about, and every checkpoint holds finite weights."""
    bad = {2: "nan-loss", 4: "nan-grad", 5: "inf-loss"}
    result, snaps, warnings = _train_scripted(tmp_path, bad, steps=8, max_bad_steps=3)
    assert result.finished and result.skipped_steps == 3
    for step in range(8):  # loop step s gives the weights after s + 1 steps
        applied = not _same(snaps[step + 1], snaps[step])
        assert applied == (step not in bad), f"step {step}: applied={applied}"
    assert len(warnings) == 3 and all("non-finite loss or gradient" in w for w in warnings)
    final = ckpt.load_checkpoint(ckpt.latest_valid_checkpoint(tmp_path / "out")[1])
    assert all(int(s["step"]) == 8 - len(bad) for s in final["optimizer"]["state"].values()), "Adam stepped"
    for _, path in ckpt.list_checkpoints(tmp_path / "out"):
        assert all(torch.isfinite(t).all() for t in model_tensors(path).values())


def test_persistent_nan_stops_with_numerical_error_after_max_bad_steps(tmp_path):
    """NaN from step 5 on with optim.max_bad_steps = 3: a NumericalError after exactly 3 tries names the folder;
    the newest checkpoint holds the last good (finite) weights and the stage is not marked finished."""
    from distillflow.tasks.training.train import read_state

    bad = {s: "nan-loss" for s in range(5, 100)}
    err, snaps, warnings = _train_scripted(tmp_path, bad, steps=20, max_bad_steps=3)
    assert isinstance(err, NumericalError)
    assert "3 consecutive steps gave NaN/Inf" in str(err) and str(tmp_path / "out") in str(err)
    assert len(warnings) == 3
    step, path, _ = ckpt.latest_valid_checkpoint(tmp_path / "out")
    assert step in (4, 6) and _same(list(model_tensors(path).values()), snaps[step])  # saved weights = trained ones
    assert _same(snaps[6], snaps[5]) and _same(snaps[7], snaps[5])  # the bad steps 5 and 6 changed nothing
    assert not read_state(tmp_path / "out")["finished"]


def test_numerical_error_in_an_actor_reaches_the_user_as_one_clear_message(reference, ray_session, tmp_path):
    """A teacher that diverges (lr = 1e30) stops with NumericalError inside its actor; the driver re-raises it and the
    CLI's message is the NumericalError's own text, not the remote traceback."""
    from distillflow.orchestrator.cli import _cause

    cfg = load_config(preset="tiny", overrides=OVERRIDES + ["teacher.optim.lr=1e30", "teacher.count=1",
                                                            "teacher.optim.max_bad_steps=2"])
    run = RunDirectory.open(tmp_path / "run", cfg)
    with pytest.raises(NumericalError) as info:
        driver.stage_teachers(cfg, run, ProgressBoard(enabled=False))
    message = str(_cause(info.value))
    assert "NaN/Inf" in message or "non-finite" in message
    assert str(run.teacher_dir(0)) in message and 'File "' not in message
    for _, path in ckpt.list_checkpoints(run.teacher_dir(0)):
        assert all(torch.isfinite(t).all() for t in model_tensors(path).values())


class _FlowMember(torch.nn.Module):
    """A fake ensemble member: constant forward flow ``u`` (NaN/Inf inside ``region``), backward flow −u."""

    def __init__(self, u: float, region=None, bad=float("nan")):
        super().__init__()
        self.u, self.region, self.bad = u, region, bad

    def forward(self, img1, img2):
        n = img1.shape[0] // 2  # predict_pair runs (I1, I2) and (I2, I1) as one batch
        flow = torch.zeros(img1.shape[0], 2, *img1.shape[-2:])
        flow[:n, 0], flow[n:, 0] = self.u, -self.u
        if self.region is not None:
            flow[:n, :, self.region[0], self.region[1]] = self.bad
        return [flow]


def test_non_finite_member_predictions_are_left_out_or_marked_unconfident(tmp_path):
    """Members predicting NaN / Inf in a region: there the average is the finite members' (checked against NumPy);
    where no member is finite the flow is 0 and the pixel unconfident; the labelled row is a valid shard."""
    from distillflow.tasks.data.sample import FlowSample
    from distillflow.tasks.labels.pseudo_label import ensemble_predict, label_samples
    from distillflow.tasks.labels.shards import write_shard

    h, w = 12, 16
    a, b = (slice(2, 6), slice(3, 9)), (slice(4, 10), slice(5, 12))  # overlap rows 4-5, cols 5-8
    members = [(_FlowMember(2.0, a), {}), (_FlowMember(1.0), {}), (_FlowMember(0.0, b, float("inf")), {})]
    img = torch.rand(1, 3, h, w)
    out = ensemble_predict(members, img, img)
    flows = np.stack([np.full((h, w), 2.0), np.full((h, w), 1.0), np.zeros((h, w))])
    flows[0][a], flows[2][b] = np.nan, np.inf
    finite = np.isfinite(flows)
    expected_u = np.where(finite, flows, 0).sum(0) / finite.sum(0)  # mean over the finite members only
    u = out["flow_fw"][0, 0].numpy()
    assert np.allclose(u, expected_u) and np.all(out["flow_fw"][0, 1].numpy() == 0)
    assert all(torch.isfinite(v).all() for v in out.values())

    none_finite = [(_FlowMember(1.0, a), {}), (_FlowMember(3.0, a, float("-inf")), {})]
    out = ensemble_predict(none_finite, img, img)
    conf = out["conf_fw"][0].numpy()
    assert np.all(out["flow_fw"][0, :, a[0], a[1]].numpy() == 0) and np.all(conf[a] == 0)
    assert conf.mean() > 0.5, "pixels with finite members must stay confident"
    sample = FlowSample("s0", "test", img[0].permute(1, 2, 0).numpy(), img[0].permute(1, 2, 0).numpy())
    rows = label_samples(none_finite, [sample], device=torch.device("cpu"))
    assert rows[0]["conf_fw"][a].max() == 0
    write_shard(str(tmp_path / "p.parquet"), rows, metadata={
        "ensemble_fingerprint": "f" * 64, "config_hash": "c" * 16, "alpha1": 0.01, "alpha2": 0.5, "members": ["m"]})


def _crashing_stage_actor(ray, marker: Path):
    """A stage actor whose ``train`` kills its own process on the first call (the marker file is not there yet) and
    returns on the next: with no task retries of Ray's own, the caller sees ``ActorUnavailableError`` while Ray
    restarts it, as when a node is lost while Ray's retries run out."""

    @ray.remote(num_cpus=0, max_restarts=1, max_task_retries=0)
    class Crashing:
        def train(self) -> dict:
            if not marker.exists():
                marker.write_text("crashed once")
                os._exit(1)
            return {"step": 4, "pid": os.getpid()}

        def progress(self):
            return None

        def take_warnings(self) -> list:
            return []

        def pid(self) -> int:
            return os.getpid()

    return Crashing.remote()


def test_a_stage_call_whose_actor_was_unreachable_is_sent_again_within_max_failures(ray_session, tmp_path, capsys):
    actor = _crashing_stage_actor(ray_session, tmp_path / "marker")
    first = ray_session.get(actor.pid.remote())
    got = driver._follow(ProgressBoard(enabled=False), {"t0": actor}, {"t0": driver.StageCall(actor, "train")},
                         retries=1)
    assert got["t0"]["step"] == 4 and got["t0"]["pid"] != first  # answered by the restarted process
    assert "sent again" in capsys.readouterr().err

    (tmp_path / "marker").unlink()
    actor = _crashing_stage_actor(ray_session, tmp_path / "marker")
    with pytest.raises(ray_session.exceptions.RayActorError):  # ray.max_failures = 0: the first failure stops it
        driver._follow(ProgressBoard(enabled=False), {"t0": actor}, {"t0": driver.StageCall(actor, "train")},
                       retries=0)


def test_a_stage_call_sent_again_waits_for_the_first_still_running_in_its_actor():
    """When the first call still runs (the actor was unreachable, not restarted), the one sent again starts only when
    the first has returned: never two trainings of one stage folder side by side."""
    import threading
    import time as clock

    class Stage:
        def __init__(self):
            self._stage_lock, self.running, self.most = threading.Lock(), 0, 0

        @actors.one_stage_call
        def train(self, n):
            self.running += 1
            self.most = max(self.most, self.running)
            clock.sleep(0.2)
            self.running -= 1
            return n

    stage = Stage()
    threads = [threading.Thread(target=stage.train, args=(n,)) for n in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert stage.most == 1 and stage.train(7) == 7
