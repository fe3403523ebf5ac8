"""Data-parallel teachers and student on Ray Train (gloo on 2 CPUs): a tiny pipeline end to end with 2 teachers of 2
workers each (at once) and a 2-worker student; 2 workers at batch 1 against 1 worker at batch 2; resuming a
2-worker run with 1 worker; SIGKILL of one worker mid-run.

Every job shares the session Ray (2 CPUs): the teachers' workers take 0.5 CPU each (both teachers run at once), the
student's 1 CPU each. The uninterrupted pipeline the other tests compare with is the data-parallel reference
(tests/reference_run.py), run once per pytest run on the simulated cluster of tests/test_cluster_sim.py.

Tolerances: 2 workers at batch 1 and 1 worker at batch 2 compute the same mean gradient (the warm-up loss is a mean
over samples of equal size) in another float32 summation order (a batch-2 convolution's weight gradient against two
batch-1 gradients averaged by DDP), so they are not bitwise equal; Adam's first steps move every weight by about ±lr
whatever the gradient's size, so a rounding-level difference shows as a tiny fraction of lr, while a different
sample order moves weights by about lr. The tests allow 5 % of lr and check that a shifted sample order exceeds lr.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from distillflow.orchestrator import actors, ddp, driver
from distillflow.orchestrator.progress import ProgressBoard
from distillflow.orchestrator.rundir import RunDirectory
from distillflow.tasks.config import load_config
from distillflow.tasks.io import checkpoint as ckpt
from distillflow.tasks.io.storage import RunFS
from distillflow.tasks.training import curves
from distillflow.tasks.training.stages import (
    ShardStream,
    StudentObjective,
    TeacherObjective,
    open_training_data,
    train_teacher,
)
from distillflow.tasks.training.train import Replicas, read_state
from tests.ray_helpers import wait_for
from tests.reference_run import DATA_PARALLEL_OVERRIDES

# the `ray` marker: tests/conftest.py adds it to every test that uses ray_session

OVERRIDES = DATA_PARALLEL_OVERRIDES
LR = 3e-4  # the tiny preset's teacher lr


def tiny_config():
    return load_config(preset="tiny", overrides=OVERRIDES)


def weights(path) -> dict:
    return ckpt.load_model_weights(path)[0]


def max_difference(a, b) -> float:
    """Largest absolute difference between the model tensors of two checkpoints."""
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    return max(float((wa[k].float() - wb[k].float()).abs().max()) for k in wa)


def run_here(root: Path) -> dict:
    """The driver's pipeline in this process on the session Ray (the eval stage with 1 torch thread)."""
    cfg = tiny_config()
    cfg.ray.num_cpus = 1
    try:
        return driver.run_pipeline(cfg, RunDirectory.open(root, cfg), ProgressBoard(enabled=False))
    finally:
        torch.set_num_threads(1)


@pytest.fixture(scope="module")
def pipeline(simulated_cluster):
    """The uninterrupted pipeline with data-parallel teachers and student: the data-parallel reference, run once per
    pytest run on the simulated cluster (tests/test_cluster_sim.py). Tests read it; a rerun works on a copy."""
    root = simulated_cluster["root"] / "run"
    return SimpleNamespace(root=root, report=json.loads((root / "report.json").read_text()), cfg=tiny_config())


def copy_checkpoint_to(src_dir: Path, step: int, dest: Path) -> None:
    """A stage folder holding only the checkpoint of ``step`` (and its sidecar) of ``src_dir``."""
    dest.mkdir(parents=True)
    name = ckpt.checkpoint_name(step)
    for suffix in ("", ".sha256"):
        shutil.copy2(src_dir / (name + suffix), dest / (name + suffix))


def test_two_worker_teachers_and_student_run_end_to_end_and_a_rerun_reuses_them(pipeline, ray_session, tmp_path):
    report = pipeline.report
    teachers = report["stages"]["teachers"]
    assert {k: (v["status"], v["workers"], v["steps"]) for k, v in teachers.items()} == \
        {"t0": ("trained", 2, 8), "t1": ("trained", 2, 8)}
    student = report["stages"]["student"]
    assert (student["status"], student["workers"], student["steps"]) == ("trained", 2, 4)
    assert {r["model"] for r in report["results"]} >= {"teacher0", "ensemble", "student"}
    for folder, steps in ((pipeline.root / "teachers" / "t0", [2, 4, 6, 8]),
                          (pipeline.root / "teachers" / "t1", [2, 4, 6, 8]),
                          (pipeline.root / "student", [2, 4])):
        found = ckpt.list_checkpoints(folder)
        assert [s for s, _ in found] == steps  # rank 0 alone wrote them: one per ckpt_every, sidecars valid
        assert all(ckpt.verify_checkpoint(p) for _, p in found)
        assert read_state(folder)["finished"]
        lines = curves.read_metrics(RunFS.open(folder))  # rank 0 alone wrote the curves: each step once
        assert [line["step"] for line in lines] == list(range(1, steps[-1] + 1))
    # the two teachers are two runs (their own seeds), not one run written twice
    assert max_difference(pipeline.root / "teachers" / "t0" / ckpt.checkpoint_name(8),
                          pipeline.root / "teachers" / "t1" / ckpt.checkpoint_name(8)) > 0
    # rerun on the session Ray, without the simulated GPUs (unhashed): nothing is recomputed
    copy = tmp_path / "run"
    shutil.copytree(pipeline.root, copy)
    again = run_here(copy)
    assert again["recomputed"] == []


def test_two_workers_at_batch_one_match_one_worker_at_batch_two(pipeline, tmp_path, monkeypatch):
    """Teacher t0 after 2 steps of the 2-worker run (batch 1 each) against 1 worker at batch 2 (in this process)."""
    cfg = pipeline.cfg
    ddp_ckpt = pipeline.root / "teachers" / "t0" / ckpt.checkpoint_name(2)
    train_teacher(cfg, 0, tmp_path / "one", stop_after=2)
    assert max_difference(ddp_ckpt, tmp_path / "one" / ckpt.checkpoint_name(2)) < 0.05 * LR
    # the same comparison can fail: one worker fed the next step's samples ends about lr away
    make_batch = TeacherObjective.make_batch
    monkeypatch.setattr(TeacherObjective, "make_batch",
                        lambda self, step, slots=None: make_batch(self, step + 1, slots=slots))
    train_teacher(cfg, 0, tmp_path / "shifted", stop_after=2)
    assert max_difference(ddp_ckpt, tmp_path / "shifted" / ckpt.checkpoint_name(2)) > LR


def test_replica_shares_make_the_global_batch_so_any_worker_count_sees_the_same_data(pipeline):
    cfg = pipeline.cfg
    teacher = TeacherObjective(cfg, open_training_data(cfg.train_data), seed=7)
    labels = sorted((pipeline.root / "labels").glob("*.parquet"))
    student = StudentObjective(cfg, ShardStream(labels, seed=7), seed=7)
    for objective, batch_size in ((teacher, cfg.teacher.batch_size), (student, cfg.student.batch_size)):
        for step in (0, 5):
            whole = objective.make_batch(step)
            shares = [objective.make_batch(step, slots=Replicas(rank=r, size=2).slots(batch_size))
                      for r in range(2)]
            for key, value in whole.items():
                assert torch.equal(torch.cat([s[key] for s in shares]), value), (objective.name, step, key)
    with pytest.raises(ValueError, match="equal shares"):
        Replicas(rank=0, size=3).slots(2)


def test_resuming_a_two_worker_run_with_one_worker_continues_its_sample_order(pipeline, tmp_path, monkeypatch):
    """The 2-worker teacher's checkpoint of step 2, resumed by 1 worker (batch 2) for 2 steps: the 2-worker run's
    step-4 weights, up to the summation order; resumed on the wrong samples it ends about lr away."""
    cfg = pipeline.cfg
    t0 = pipeline.root / "teachers" / "t0"
    copy_checkpoint_to(t0, 2, tmp_path / "resumed")
    result = train_teacher(cfg, 0, tmp_path / "resumed", stop_after=2)
    assert result.resumed_from == 2 and result.step == 4
    assert max_difference(t0 / ckpt.checkpoint_name(4), tmp_path / "resumed" / ckpt.checkpoint_name(4)) < 0.05 * LR
    make_batch = TeacherObjective.make_batch
    monkeypatch.setattr(TeacherObjective, "make_batch",
                        lambda self, step, slots=None: make_batch(self, step + 1, slots=slots))
    copy_checkpoint_to(t0, 2, tmp_path / "shifted")
    train_teacher(cfg, 0, tmp_path / "shifted", stop_after=2)
    assert max_difference(t0 / ckpt.checkpoint_name(4), tmp_path / "shifted" / ckpt.checkpoint_name(4)) > LR


def test_each_line_of_the_curves_is_reported_through_ray_train(pipeline, ray_session, tmp_path):
    """Teacher t0 resumed on 2 workers from the 2-worker run's step 6: every worker calls ray.train.report at each
    line (Ray Train's barrier), a UserCallback on its controller relays rank 0's metrics to the group actor, and
    they are the lines rank 0 alone wrote to metrics.jsonl."""
    ray = ray_session
    copy_checkpoint_to(pipeline.root / "teachers" / "t0", 6, tmp_path / "t0")
    group = ddp.teacher_actor(pipeline.cfg, 0, str(tmp_path / "t0"), None)
    try:
        result = ray.get(group.train.remote(), timeout=300)
        reports = wait_for(lambda: (lambda r: r if r["count"] >= 2 else None)(ray.get(group.train_reports.remote())),
                           timeout=60, what="Ray Train's two reports relayed")
    finally:
        actors.kill([group])
    lines = curves.read_metrics(RunFS.open(tmp_path / "t0"))
    assert result["resumed_from"] == 6 and [line["step"] for line in lines] == [7, 8]
    assert reports["count"] == 2 and reports["last"] == lines[-1]


@pytest.mark.slow
def test_sigkill_of_one_worker_restarts_the_group_and_ends_bitwise_as_the_uninterrupted_run(pipeline, ray_session,
                                                                                           tmp_path):
    ray = ray_session
    cfg = pipeline.cfg
    out = tmp_path / "t0"
    group = ddp.teacher_actor(cfg, 0, str(out), None)
    try:
        ref = group.train.remote()
        pids = wait_for(lambda: (lambda p: p if len(p) == 2 else None)(ray.get(group.worker_pids.remote())),
                        timeout=120, what="both workers started")
        wait_for(lambda: (ray.get(group.progress.remote(), timeout=30) or {}).get("step", 0) >= 2, timeout=120,
                 what="teacher step 2")
        os.kill(pids[1], signal.SIGKILL)
        result = ray.get(ref, timeout=300)
        new_pids = ray.get(group.worker_pids.remote())
    finally:
        actors.kill([group])
    assert set(new_pids.values()).isdisjoint(pids.values()), "the worker group was not restarted"
    assert result["finished"] and result["step"] == cfg.teacher.steps
    assert result["resumed_from"] is not None and result["resumed_from"] >= 2
    mine = ckpt.list_checkpoints(out)
    theirs = ckpt.list_checkpoints(pipeline.root / "teachers" / "t0")
    assert [s for s, _ in mine] == [s for s, _ in theirs] == [2, 4, 6, 8]
    for (_, a), (_, b) in zip(mine, theirs):
        wa, wb = weights(a), weights(b)
        assert all(torch.equal(wa[k], wb[k]) for k in wa), f"{a} differs from {b}"


def test_a_workers_own_error_reaches_the_user_unwrapped():
    """A DataError / NumericalError raised in a worker is what the CLI prints (its one paragraph), not Ray Train's
    wrapper; other failures stay Ray Train's error."""
    from ray.exceptions import RayTaskError
    from ray.train.v2.api.exceptions import WorkerGroupError

    from distillflow.tasks.errors import NumericalError

    own = NumericalError("teacher: 5 consecutive steps gave NaN/Inf")
    wrapped = RayTaskError("train_fn", "remote traceback", own)
    assert ddp._user_error(WorkerGroupError("rank 1 failed", {0: RuntimeError("gloo"), 1: wrapped})) is own
    other = WorkerGroupError("rank 0 died", {0: RuntimeError("connection reset")})
    assert ddp._user_error(other) is other


def test_workers_must_split_the_global_batch_and_do_not_change_the_stage_hash():
    from distillflow.tasks.config import config_hash
    from distillflow.tasks.errors import ConfigError

    with pytest.raises(ConfigError, match=r"teacher\.workers"):
        load_config(preset="tiny", overrides=["teacher.batch_size=2", "teacher.workers=3"])
    with pytest.raises(ConfigError, match=r"finetune\.workers"):
        load_config(preset="tiny", overrides=["finetune.batch_size=2", "finetune.workers=2"])
    one = load_config(preset="tiny", overrides=["student.workers=1"])
    two = load_config(preset="tiny", overrides=["student.workers=2"])
    for section in ("teacher", "student"):  # a run resumes with another worker count (same samples per step)
        assert config_hash(one, section=section) == config_hash(two, section=section)


def test_ray_trains_failure_policy_is_bounded_by_ray_max_failures(ray_session):
    """Every failure Ray Train retries is counted up to ray.max_failures (its default retries a worker group that
    cannot start for ever); a group that could not start ends the command with a ConfigError naming the stage."""
    from ray.train.v2._internal.exceptions import WorkerGroupStartupTimeoutError
    from ray.train.v2.api.exceptions import ControllerError

    from distillflow.orchestrator.ddp import _user_error, failure_config, restarts
    from distillflow.tasks.errors import ConfigError

    cfg = load_config(preset="tiny", overrides=["ray.max_failures=2", "student.workers=2"])
    policy = failure_config(cfg)
    assert (policy.max_failures, policy.controller_failure_limit, policy.max_preemption_failures) == (2, 2, 2)
    assert restarts(cfg) == {"max_restarts": 2, "max_task_retries": 2}
    assert failure_config(load_config(preset="tiny")).controller_failure_limit == 3  # never -1 (infinite)
    error = _user_error(ControllerError(WorkerGroupStartupTimeoutError(num_workers=2)), stage="student", cfg=cfg)
    assert isinstance(error, ConfigError)
    assert "stage student: Ray Train could not start its 2 workers (student.workers)" in str(error)
    assert "in 3 tries (ray.max_failures = 2)" in str(error)
