"""Learning-rate schedules: PWC-Net+'s restarts against mmflow's rule, stretched to a stage, annealed at its end,
DDFlow's step decay, and a bitwise resume in the middle of a restart schedule; the warm-up held at lr before
PWC-Net+'s cycles (warmup_then_pwcnet_plus), ensemble members at the cycle ends (teacher.members = cycles) and the
members' spread in the report."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from distillflow.tasks.config import load_config
from distillflow.tasks.errors import ConfigError
from distillflow.tasks.io import checkpoint as ckpt
from distillflow.tasks.io.storage import RunFS
from distillflow.tasks.training.curves import read_metrics
from distillflow.tasks.training.schedule import (
    PWCNET_PLUS,
    cycle_ends,
    lr_factor,
    make_scheduler,
    member_steps,
    pwcnet_plus_factor,
    warmup_steps,
)
from distillflow.tasks.training.stages import train_teacher

#: mmflow configs/_base_/schedules/pwcnet_plus_750k_schedule.py, in its own absolute numbers
MMFLOW = {"gammas": [0.5] * 5, "milestone_lrs": [5e-5, 3e-5, 2e-5, 1e-5, 5e-6],
          "milestone_iters": [0, 150000, 300000, 450000, 600000],
          "steps": [[c + s for s in (45000, 65000, 85000, 95000, 97500, 100000, 110000, 120000, 130000, 140000)]
                    for c in (0, 150000, 300000, 450000, 600000)]}


def mmflow_lr(progress: int) -> float:
    """A transcription of mmflow.core.hooks.MultiStageLrUpdaterHook.get_lr (by_epoch=False)."""
    milestone = -1
    for i, milestone_iter in enumerate(MMFLOW["milestone_iters"][1:]):
        if progress < milestone_iter:
            milestone = i
            break
    exp = len(MMFLOW["steps"][milestone])
    for ii, s in enumerate(MMFLOW["steps"][milestone]):
        if progress < s:
            exp = ii
            break
    return MMFLOW["milestone_lrs"][milestone] * (MMFLOW["gammas"][milestone] ** exp)


def test_pwcnet_plus_at_the_sources_length_is_mmflows_schedule():
    edges = sorted({0, 749999} | {b + d for stage in MMFLOW["steps"] for b in stage for d in (-1, 0)}
                   | {m + d for m in MMFLOW["milestone_iters"][1:] for d in (-1, 0)})
    for step in edges:
        assert pwcnet_plus_factor(step, steps=PWCNET_PLUS["iters"]) * 5e-5 == pytest.approx(mmflow_lr(step),
                                                                                          rel=1e-12), step


@pytest.mark.parametrize("steps", [800000, 600000, 1000000, 150])
def test_pwcnet_plus_is_stretched_to_the_stage_and_annealed_at_its_end(steps):
    factors = [pwcnet_plus_factor(s, steps=steps) for s in range(0, steps, max(1, steps // 3000))]
    assert factors[0] == 1.0 and max(factors) == 1.0
    # restarts at the stretched cycle starts, each at a lower peak
    for k, peak in enumerate(PWCNET_PLUS["peaks"]):
        start = -(-k * steps // 5)  # the first step whose source iteration is >= k · 150k
        assert pwcnet_plus_factor(start, steps=steps) == peak
        if start > 0:
            assert pwcnet_plus_factor(start - 1, steps=steps) < peak
    # the last 1/15 of the stage (the source's last 10k of 750k) at the last peak / 1024
    assert pwcnet_plus_factor(steps - 1, steps=steps) == pytest.approx(0.1 / 1024)
    if steps == 800000:  # the paper teacher: its last 5 checkpoints (every 5000 steps) are the ensemble members
        for done in range(780000, 800001, 5000):
            assert pwcnet_plus_factor(done - 1, steps=steps) <= 0.1 / 512


def test_step_schedule_is_ddflows_staircase_and_constant_is_flat():
    cfg = load_config(preset="tiny", overrides=["teacher.optim.schedule=step", "teacher.optim.cycle_steps=80000"])
    optim = cfg.teacher.optim
    assert [lr_factor(optim, steps=400000, step=s) for s in (0, 79999, 80000, 160000, 399999)] == \
        [1.0, 1.0, 0.5, 0.25, 0.0625]
    flat = load_config(preset="tiny").teacher.optim
    assert {lr_factor(flat, steps=10, step=s) for s in range(10)} == {1.0}


def test_scheduler_gives_the_rate_each_step_trains_with():
    optim = load_config(preset="paper").teacher.optim
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=optim.lr)
    sched = make_scheduler(opt, optim, steps=75)
    rates = []
    for _ in range(75):
        rates.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert rates == pytest.approx([1e-4 * pwcnet_plus_factor(s, steps=75) for s in range(75)], rel=1e-12)


def test_resume_inside_a_restart_schedule_is_bitwise(tmp_path):
    cfg = load_config(preset="tiny", overrides=[
        "train_data=[\"synthetic?split=train&n=6&size=64x96\"]", "teacher.steps=9", "teacher.ckpt_every=2",
        "teacher.log_every=1", "teacher.batch_size=2", "device=cpu", "teacher.optim.schedule=pwcnet_plus"])
    full = train_teacher(cfg, 0, tmp_path / "full")
    train_teacher(cfg, 0, tmp_path / "split", stop_after=5)  # stops at step 5, last checkpoint at 4 (cycle 2)
    rest = train_teacher(cfg, 0, tmp_path / "split")
    assert rest.resumed_from == 4 and rest.finished
    a, b = ckpt.load_checkpoint(full.checkpoints[-1]), ckpt.load_checkpoint(rest.checkpoints[-1])
    assert a["scheduler"] == b["scheduler"]
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    lrs = [line["lr"] for line in read_metrics(RunFS.open(tmp_path / "split"))]
    assert lrs == [line["lr"] for line in read_metrics(RunFS.open(tmp_path / "full"))]
    assert lrs == pytest.approx([cfg.teacher.optim.lr * pwcnet_plus_factor(s, steps=9) for s in range(9)])
    assert len(set(lrs)) > 3  # the schedule moved during those steps


def _rate(stage, step: int) -> float:
    """The lr step ``step`` (0-based) of ``stage`` trains with."""
    return stage.optim.lr * lr_factor(stage.optim, steps=stage.steps, step=step, warmup=warmup_steps(stage))


def test_warmup_then_pwcnet_plus_holds_lr_through_the_warmup_and_restarts_pwcnet_plus_after_it():
    teacher = load_config(preset="paper").teacher
    assert teacher.optim.schedule == "warmup_then_pwcnet_plus" and warmup_steps(teacher) == 200000
    # the warm-up at the paper's 1e-4, and the occlusion-aware phase starts there too
    assert {_rate(teacher, s) for s in (0, 1, 100000, 199999, 200000)} == {1e-4}
    # then PWC-Net+ over the 600k steps after it: cycles of 120k at 1e-4, 6e-5, 4e-5, 2e-5, 1e-5
    for k, peak in enumerate(PWCNET_PLUS["peaks"]):
        start = 200000 + 120000 * k
        assert _rate(teacher, start) == pytest.approx(1e-4 * peak, rel=1e-12)
        assert _rate(teacher, start + 36000 - 1) == _rate(teacher, start)  # the source's first halving at 45k
        assert _rate(teacher, start + 36000) == pytest.approx(0.5e-4 * peak, rel=1e-12)
        assert _rate(teacher, start + 120000 - 1) == pytest.approx(1e-4 * peak / 1024, rel=1e-12)  # annealed
    # the old reading put the occlusion-aware phase's start inside cycle 1 (6e-5)
    old = load_config(preset="paper", overrides=["teacher.optim.schedule=pwcnet_plus"]).teacher
    assert _rate(old, 200000) == pytest.approx(6e-5)
    # a stage without a warm-up runs pwcnet_plus itself
    student = load_config(preset="paper").student
    assert warmup_steps(student) == 0
    assert [_rate(student, s) for s in range(0, 600000, 997)] == \
        [1e-4 * pwcnet_plus_factor(s, steps=600000) for s in range(0, 600000, 997)]


@pytest.mark.parametrize("steps, warmup", [(800000, 200000), (600000, 0), (30, 8), (12, 3)])
def test_cycle_ends_are_the_annealed_last_steps_before_each_restart(steps, warmup):
    optim = load_config(preset="paper").teacher.optim
    ends = cycle_ends(optim, steps=steps, warmup=warmup)
    assert len(ends) == 5 and ends[-1] == steps and ends == sorted(set(ends))
    factor = lambda step: lr_factor(optim, steps=steps, step=step, warmup=warmup)  # noqa: E731
    for k, end in enumerate(ends):
        if steps - warmup >= 150 * 1000:  # a long stage reaches every halving and restarts at the next peak
            assert factor(end - 1) == pytest.approx(PWCNET_PLUS["peaks"][k] / 1024, rel=1e-12)
            if k + 1 < len(ends):
                assert factor(end) == PWCNET_PLUS["peaks"][k + 1]
        if k + 1 < len(ends):  # at any length: the rate restarts right after a cycle end
            assert factor(end) > factor(end - 1)
    with pytest.raises(ValueError, match="no PWC-Net"):
        cycle_ends(load_config(preset="tiny").teacher.optim, steps=10)


def test_the_paper_teachers_members_sit_at_the_cycle_ends_and_differ():
    """The paper preset's five members of a teacher: one per cycle end (320k … 800k), 120k steps apart, each
    after a restart of the rate, where the last five checkpoints of the old reading all trained at <= 4e-8."""
    cfg = load_config(preset="paper")
    t = cfg.teacher
    steps = member_steps(t)[-cfg.labels.members_per_teacher:]
    assert steps == [320000, 440000, 560000, 680000, 800000]
    assert all(s % t.ckpt_every == 0 for s in steps)  # also the preset's regular checkpoints
    last_rates = [_rate(t, s - 1) for s in steps]
    assert len(set(last_rates)) == 5  # each annealed from its own peak
    for a, b in zip(steps, steps[1:]):  # between two members the rate restarts at a peak >= 1e-5
        assert max(_rate(t, s) for s in range(a, b, 1000)) >= 1e-5
    old = load_config(preset="paper", overrides=["teacher.members=last", "teacher.optim.schedule=pwcnet_plus"])
    last = [old.teacher.steps - k * old.teacher.ckpt_every for k in range(5)]
    assert max(_rate(old.teacher, s - 1) for s in last) <= 4e-8  # the old reading: five neighbours at <= 4e-8


def test_members_at_cycle_ends_need_a_pwcnet_schedule():
    with pytest.raises(ConfigError, match="teacher.members"):
        load_config(preset="tiny", overrides=["teacher.members=cycles"])  # the tiny teacher: constant lr
    with pytest.raises(ConfigError, match="teacher.members"):
        load_config(preset="tiny", overrides=["teacher.members=every"])
    ok = load_config(preset="tiny", overrides=["teacher.members=cycles",
                                               "teacher.optim.schedule=warmup_then_pwcnet_plus", "teacher.keep=1"])
    assert member_steps(ok.teacher) == cycle_ends(ok.teacher.optim, steps=30, warmup=8)
    assert member_steps(load_config(preset="tiny").teacher) == []


CYCLES = ["train_data=[\"synthetic?split=train&n=6&size=64x96\"]", "eval_data=[\"synthetic?split=test&n=3&size=64x96\"]",
          "teacher.steps=12", "teacher.warmup_fraction=0.25", "teacher.ckpt_every=5", "teacher.keep=2",
          "teacher.log_every=1", "teacher.batch_size=2", "teacher.count=2", "device=cpu",
          "teacher.optim.schedule=warmup_then_pwcnet_plus", "teacher.members=cycles"]


def test_a_teacher_writes_and_keeps_its_cycle_end_members_and_resumes_bitwise(tmp_path):
    cfg = load_config(preset="tiny", overrides=CYCLES)
    ends = member_steps(cfg.teacher)
    assert ends == [5, 7, 9, 11, 12]  # 3 warm-up steps, then 9 in 5 cycles
    full = train_teacher(cfg, 0, tmp_path / "full")
    # the cycle ends beside the keep = 2 newest (10 is a regular checkpoint, rotated away)
    assert [step for step, _ in ckpt.list_checkpoints(tmp_path / "full")] == ends
    train_teacher(cfg, 0, tmp_path / "split", stop_after=8)  # stops after 8, the last checkpoint at 7
    rest = train_teacher(cfg, 0, tmp_path / "split")
    assert rest.resumed_from == 7 and rest.finished
    a, b = ckpt.load_model_weights(full.checkpoints[-1])[0], ckpt.load_model_weights(rest.checkpoints[-1])[0]
    assert all(torch.equal(a[k], b[k]) for k in a)
    lrs = [line["lr"] for line in read_metrics(RunFS.open(tmp_path / "full"))]
    assert lrs[:4] == [cfg.teacher.optim.lr] * 4  # the warm-up (3 steps) and the first step after it at lr
    assert lrs == pytest.approx([_rate(cfg.teacher, s) for s in range(12)])


def test_every_report_carries_the_members_and_their_spread(tmp_path, monkeypatch):
    """A run's two teachers with members at the cycle ends: report["members"] names each teacher's member steps
    and rates and their mean pairwise EPE (> 0: they differ; a checkpoint against itself: 0), cached for a
    rerun, and the results table and report.md show it (the "members" row)."""
    from distillflow.orchestrator import members as mb
    from distillflow.orchestrator.report import render_markdown, results_table
    from distillflow.orchestrator.rundir import RunDirectory
    from distillflow.tasks.data.datasets import open_dataset

    cfg = load_config(preset="tiny", overrides=CYCLES)
    run = RunDirectory.open(tmp_path / "run", cfg)
    for i in range(2):
        train_teacher(cfg, i, run.teacher_dir(i))
    report = mb.members_report(cfg, run)
    assert report["selection"] == "cycles" and set(report["teachers"]) == {"t0", "t1"}
    for t in report["teachers"].values():
        assert t["steps"] == [5, 7, 9, 11, 12] and len(set(t["lr"])) == 5 and t["pairwise_epe"] > 0
    assert report["pairwise_epe"] == pytest.approx(np.mean([t["pairwise_epe"] for t in report["teachers"].values()]))
    one = mb.ensemble_members(cfg, run, allow_partial=False)[0]
    assert mb.member_spread([one, one], open_dataset(cfg.eval_data[0]), device="cpu") == 0.0
    monkeypatch.setattr(mb, "member_spread", lambda *a, **k: pytest.fail("recomputed a cached spread"))
    assert mb.members_report(cfg, run) == report
    full = {"preset": "tiny", "wall_s": 1.0, "stages": {}, "results": [], "members": report}
    table = results_table(full)
    row = next(line for line in table.splitlines() if "members (5 per teacher" in line)
    assert f"{report['pairwise_epe']:.3f} ± {report['pairwise_epe_std']:.3f}" in row
    markdown = render_markdown(full)
    assert "## Ensemble members" in markdown and "t1: steps (lr) 5 (" in markdown


def test_one_cycle_rises_linearly_then_falls_by_a_cosine_to_its_floor():
    from distillflow.tasks.training.schedule import ONE_CYCLE, one_cycle_factor

    steps = 1000
    f = [one_cycle_factor(s, steps=steps) for s in range(steps)]
    top = int(ONE_CYCLE["rise"] * steps)
    assert f[0] == pytest.approx(1 / ONE_CYCLE["div"]) and f[top] == pytest.approx(1.0)
    assert f[top // 2] == pytest.approx((1 / 25 + 1) / 2)  # linear: half-way up at half the rise
    assert all(a < b for a, b in zip(f[:top], f[1:top + 1])) and all(a >= b for a, b in zip(f[top:], f[top + 1:]))
    mid = top + (steps - 1 - top) // 2
    assert f[mid] == pytest.approx(0.5, abs=2e-3)  # cosine: half-way down at half the fall
    assert f[-1] == pytest.approx(1 / (ONE_CYCLE["div"] * ONE_CYCLE["final_div"]))
    cfg = load_config(preset="demo", overrides=["teacher.optim.schedule=one_cycle"])
    assert lr_factor(cfg.teacher.optim, steps=steps, step=top) == pytest.approx(1.0)
