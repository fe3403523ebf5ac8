"""Degenerate-training guards (tasks/training/guards.py): each one triggers on what a stage that learnt nothing leaves, and
stays quiet on a stage that learnt; a tiny run built to learn nothing is named in its log and report."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from distillflow.tasks.config import load_config
from distillflow.tasks.training import guards
from distillflow.tasks.training.stages import student_loss_floor
from tests.ray_helpers import PYTHON, REPO, short_temp_dir, subprocess_env


def _lines(losses, *, flow_px=None, key="loss") -> list[dict]:
    """metrics.jsonl lines for steps 1..n with these losses (and flow_px terms)."""
    out = []
    for i, value in enumerate(losses, start=1):
        line = {"step": i, key: float(value), "loss_ema": float(value), "terms": {}}
        if flow_px is not None:
            line["terms"]["flow_px"] = float(flow_px[i - 1] if np.ndim(flow_px) else flow_px)
        out.append(line)
    return out


def test_loss_fell_flags_a_flat_or_rising_warmup_and_not_a_falling_one():
    rng = np.random.default_rng(0)
    flat = 6.5 + 0.5 * (-1.0) ** np.arange(40)  # step-to-step noise, the same level throughout
    rising = np.linspace(6.0, 6.3, 40) + 0.3 * rng.standard_normal(40)
    falling = np.linspace(7.0, 6.0, 40) + 0.1 * rng.standard_normal(40)
    for losses in (flat, rising):
        found = guards.check_loss_fell(_lines(losses), stage="teachers: t0", warmup_steps=40, min_drop=0.0)
        assert found is not None and found.guard == "loss_fell" and "teachers: t0" in found.message
        assert "teacher.crop" in found.message and "guards.min_loss_drop" in found.message
    assert guards.check_loss_fell(_lines(falling), stage="t0", warmup_steps=40, min_drop=0.0) is None
    # only the warm-up counts, and a warm-up with fewer than 10 logged steps is not judged
    assert guards.check_loss_fell(_lines(np.r_[falling[:20], flat]), stage="t0", warmup_steps=20,
                                  min_drop=0.0) is None
    assert guards.check_loss_fell(_lines(flat[:9]), stage="t0", warmup_steps=40, min_drop=0.0) is None
    # steps the NaN guard skipped have no loss and are left out
    lines = _lines(falling)
    lines[3]["loss"] = None
    assert guards.check_loss_fell(lines, stage="t0", warmup_steps=40, min_drop=0.0) is None


#: the warm-up losses (steps 10..120, every 10th logged) of a teacher started from the demo's t0 on the Middlebury dev
#: frames (docs/results.md, the recipe at e0ec7df, seed 1): noise of about ±1 around a flat line, and that teacher
#: ended the best of its run (EPE-all 0.912; its ensemble 0.956)
TRAINED_START_WARMUP = [10.55, 9.6, 11.82, 10.06, 10.47, 11.0, 9.02, 10.99, 10.34, 9.9, 11.84, 9.22]


def _every_10th(losses) -> list[dict]:
    lines = _lines(losses)
    for line in lines:
        line["step"] *= 10
    return lines


def test_a_trained_start_is_named_only_when_its_loss_rises_beyond_its_noise():
    flat = _every_10th(TRAINED_START_WARMUP)
    # from a random init this warm-up did not learn: last fifth 10.53 against first fifth 10.07
    assert guards.check_loss_fell(flat, stage="t0", warmup_steps=120, min_drop=0.0) is not None
    assert guards.check_loss_fell(flat, stage="t0", warmup_steps=120, min_drop=0.0, trained_start=True) is None
    rng = np.random.default_rng(1)
    for noise in (0.3, 1.0):  # flat with noise, or falling: never named
        level = 10.0 + noise * rng.standard_normal(40)
        assert guards.check_loss_fell(_lines(level), stage="t0", warmup_steps=40, min_drop=0.0,
                                      trained_start=True) is None
        assert guards.check_loss_fell(_lines(level - np.linspace(0, 2, 40)), stage="t0", warmup_steps=40,
                                      min_drop=0.0, trained_start=True) is None
    rising = 10.0 + np.linspace(0.0, 2.0, 40) + 0.3 * rng.standard_normal(40)
    found = guards.check_loss_fell(_lines(rising), stage="teachers: t1", warmup_steps=40, min_drop=0.0,
                                   trained_start=True, advice="try X")
    assert found is not None and found.guard == "loss_fell" and found.value < -0.15
    assert found.message.startswith("teachers: t1: the loss rose during the warm-up from the teachers' trained start")
    assert found.message.endswith("try X")
    # the slope's standard error: the same rise under noise ten times larger is not named
    noisy = 10.0 + np.linspace(0.0, 2.0, 40) + 3.0 * rng.standard_normal(40)
    assert guards.check_loss_fell(_lines(noisy), stage="t0", warmup_steps=40, min_drop=0.0, trained_start=True) is None
    # a noiseless rise is named, a noiseless flat line is not
    assert guards.check_loss_fell(_lines(np.linspace(6.0, 7.0, 20)), stage="t0", warmup_steps=20, min_drop=0.0,
                                  trained_start=True) is not None
    for level in (6.5, 6.1, 10.37):  # flat, with the last bits of rounding in the fit
        assert guards.check_loss_fell(_lines([level] * 20), stage="t0", warmup_steps=20, min_drop=0.0,
                                      trained_start=True) is None


def test_flow_collapsed_reads_the_last_fifth_of_the_logged_flow():
    collapsed = _lines([6.0] * 20, flow_px=[3.0] * 10 + [0.01] * 10)
    found = guards.check_flow_collapsed(collapsed, stage="student", min_flow_px=0.1)
    assert found is not None and found.guard == "flow_collapsed" and math.isclose(found.value, 0.01)
    moving = _lines([6.0] * 20, flow_px=[0.01] * 10 + [2.5] * 10)
    assert guards.check_flow_collapsed(moving, stage="student", min_flow_px=0.1) is None
    assert guards.check_flow_collapsed(_lines([6.0] * 5), stage="student", min_flow_px=0.1) is None  # no figure


def test_label_guards_read_the_manifest_statistics_weighted_by_rows():
    zero = [{"rows": 4, "flow_px": 0.01, "confident_fw": 0.97}, {"rows": 4, "flow_px": 0.03, "confident_fw": 0.98}]
    found = guards.check_label_flow(zero, stage="pseudo-labels", min_flow_px=0.1)
    assert found is not None and math.isclose(found.value, 0.02) and "8 pairs" in found.message
    moving = [{"rows": 4, "flow_px": 2.0, "confident_fw": 0.8}, {"rows": 1, "flow_px": 0.0, "confident_fw": 0.8}]
    assert guards.check_label_flow(moving, stage="pseudo-labels", min_flow_px=0.1) is None
    assert guards.check_label_flow([{"rows": 4, "name": "old"}], stage="l", min_flow_px=0.1) is None  # no stats
    for share, word in ((1.0, "passes"), (0.0, "fails")):
        found = guards.check_confident_share([{"rows": 3, "confident_fw": share}], stage="pseudo-labels",
                                             margin=0.001)
        assert found is not None and found.guard == "confident_share" and word in found.message
    assert guards.check_confident_share(moving, stage="pseudo-labels", margin=0.001) is None


def test_student_loss_at_the_floor_of_an_exact_copy():
    cfg = load_config(preset="tiny")
    floor = student_loss_floor(cfg)
    assert math.isclose(floor, 4 * 0.01 ** 0.4, rel_tol=1e-6)  # ψ(0) per component and direction
    assert student_loss_floor(load_config(preset="tiny", overrides=["student.variant=1"])) is None
    copied = _lines(np.linspace(1.0, floor + 0.001, 20), key="loss_ema")
    found = guards.check_loss_not_zero(copied, stage="student", min_loss=0.01, floor=floor)
    assert found is not None and found.guard == "loss_zero" and "exact copy" in found.message
    learning = _lines(np.linspace(1.5, floor + 0.4, 20), key="loss_ema")
    assert guards.check_loss_not_zero(learning, stage="student", min_loss=0.01, floor=floor) is None


def test_the_advice_names_only_what_the_run_did_not_already_do():
    """what_to_try: the demo on its synthetic scenes (fixed crops, no pre-training, the loss on 4 levels) is told
    of relative crops and a trained start, not of coarse levels; own frames with the defaults (relative crops and
    the run's pre-training in effect) are told of neither, but of a longer pre-training; a given init checkpoint and
    a full-resolution loss change what is named; every advice gives the steps and the rate as they are now."""
    demo = guards.what_to_try(load_config(preset="demo"))
    assert "teacher.crop_rule=relative" in demo and "teacher.pretrain=on" in demo
    assert "teacher.level_weights=" not in demo and "pretrain_steps" not in demo
    assert "(teacher.steps, now 800)" in demo and "(teacher.optim.lr, now 0.0005)" in demo

    own = load_config(preset="demo", overrides=["train_data=['frames:/data/my-frames']"])
    advice = guards.what_to_try(own)
    assert "crop_rule" not in advice and "teacher.pretrain=on" not in advice and "init_checkpoint" not in advice
    assert "a longer synthetic pre-training (teacher.pretrain_steps, now 800)" in advice

    given = load_config(preset="demo", overrides=["train_data=['frames:/data/my-frames']", "teacher.level_weights=[1.0]",
                                                  "teacher.init_checkpoint=runs/demo/teachers/t0/model.pt"])
    advice = guards.what_to_try(given)
    assert "pretrain" not in advice and "init_checkpoint" not in advice and "crop_rule" not in advice
    assert f"teacher.level_weights={guards.COARSE_LEVELS}" in advice and advice.startswith("try the photometric")

    pre = guards.what_to_try(own, stage="pretrain")
    assert "teacher.pretrain_steps, now 800" in pre and "teacher.crop_rule" not in pre
    assert guards.check_loss_fell(_lines([6.5] * 40), stage="t0", warmup_steps=40, min_drop=0.0,
                                  advice=advice).message.endswith(advice)


def _occlusion_lines(dropped, *, occluded=0.7, first=1) -> list[dict]:
    """metrics.jsonl lines from step ``first`` on, one per value of the occ_dropped term."""
    return [{"step": first + i, "loss": 1.0, "terms": {"occ_dropped": float(d), "occ_fraction": occluded}}
            for i, d in enumerate(dropped)]


def test_occlusion_phase_is_named_when_the_collapse_guard_dropped_nearly_every_mask():
    warm = _occlusion_lines([1.0] * 30)  # the warm-up's masks do not count: they are not applied there
    dropped = warm + _occlusion_lines([1.0] * 8 + [0.5, 1.0], first=31)  # 95 % of the maps after it
    found = guards.check_occlusion_ran(dropped, stage="teachers: t1", warmup_steps=30, max_dropped=0.9,
                                       max_occluded=0.5, advice="try X")
    assert found is not None and found.guard == "occlusion_dropped" and found.value == pytest.approx(0.95)
    assert not found.degenerate  # the teacher learnt, on every pixel: a notice, never a stop
    assert "the occlusion-aware phase did not run" in found.message and "70 %" in found.message
    assert "teacher.max_occluded = 0.5" in found.message and found.message.endswith("try X")
    half = warm + _occlusion_lines([1.0, 0.0] * 5, first=31)
    assert guards.check_occlusion_ran(half, stage="t1", warmup_steps=30, max_dropped=0.9, max_occluded=0.5) is None
    assert guards.check_occlusion_ran(dropped, stage="t1", warmup_steps=30, max_dropped=1.0, max_occluded=0.5) is None
    # too few steps after the warm-up, or metrics without the term (runs before it was logged): not judged
    assert guards.check_occlusion_ran(warm + dropped[30:33], stage="t1", warmup_steps=30, max_dropped=0.9,
                                      max_occluded=0.5) is None
    assert guards.occlusion_phase(_lines([1.0] * 40), warmup_steps=30) is None
    phase = guards.occlusion_phase(dropped, warmup_steps=30)
    assert (phase["steps"], phase["first"], phase["last"]) == (10, 31, 40)
    assert phase["occluded"] == pytest.approx(0.7) and phase["dropped"] == pytest.approx(0.95)


def test_the_occlusion_advice_names_the_runs_values():
    cfg = load_config(preset="demo", overrides=["teacher.steps=640"])
    advice = guards.occlusion_advice(cfg)
    assert "teacher.steps, now 640" in advice and "teacher.warmup_fraction, now 0.75" in advice
    assert "teacher.optim.schedule, now constant" in advice and "teacher.max_occluded=1" in advice
    decaying = guards.occlusion_advice(load_config(preset="demo", overrides=["teacher.optim.schedule=one_cycle"]))
    assert "teacher.optim.schedule" not in decaying and decaying.startswith("try more steps")


def test_act_warns_and_lists_or_stops():
    finding = guards.Finding("teachers: t0", "flow_collapsed", 0.01, "teachers: t0: the flow collapsed")
    said = []
    assert guards.act([finding], on_degenerate="warn", warn=said.append) == [finding.as_dict()]
    assert said == ["degenerate training: teachers: t0: the flow collapsed"]
    with pytest.raises(guards.DegenerateTrainingError, match="guards.on_degenerate = stop.*run the same command"):
        guards.act([finding], on_degenerate="stop", warn=said.append)
    assert guards.act([], on_degenerate="stop", warn=said.append) == []
    # a notice (part of the method did not run, the stage learnt) is warned as one and never stops
    notice = guards.Finding("teachers: t1", "occlusion_dropped", 0.97, "teachers: t1: the occlusion-aware phase did "
                            "not run", degenerate=False)
    said.clear()
    assert guards.act([notice], on_degenerate="stop", warn=said.append) == [notice.as_dict()]
    assert said == ["notice: teachers: t1: the occlusion-aware phase did not run"]
    with pytest.raises(guards.DegenerateTrainingError, match="teachers: t0: the flow collapsed"):
        guards.act([notice, finding], on_degenerate="stop", warn=said.append)


def test_the_report_lists_degenerate_training_and_notices_apart():
    from distillflow.orchestrator.report import render_markdown

    finding = guards.Finding("student", "flow_collapsed", 0.01, "student: the flow collapsed")
    notice = guards.Finding("teachers: t0", "occlusion_dropped", 0.95, "teachers: t0: no masks", degenerate=False)
    base = {"preset": "demo", "wall_s": 1.0, "results": [], "stages": {}}
    both = render_markdown(dict(base, warnings=[finding.as_dict(), notice.as_dict()]))
    assert "## Warnings: degenerate training" in both and "## Notices" in both
    assert both.index("student: the flow collapsed") < both.index("## Notices") < both.index("teachers: t0: no masks")
    only = render_markdown(dict(base, warnings=[notice.as_dict()]))
    assert "## Notices" in only and "degenerate training" not in only


def _cli(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "distillflow", *args], cwd=REPO, env=subprocess_env(), capture_output=True,
                          text=True, timeout=timeout)


#: a tiny run that cannot learn: one teacher whose learning rate is (practically) zero, every step logged (27 of
#: its 30 steps in the warm-up: enough for the loss guard to judge), at batch 1 on 8 pairs
FROZEN = ("--set", "teacher.count=1", "--set", "teacher.optim.lr=1e-12", "--set", "teacher.log_every=1",
          "--set", "teacher.warmup_fraction=0.9", "--set", "student.log_every=1", "--set", "student.steps=6",
          "--set", "student.ckpt_every=3", "--set", "eval_data=['synthetic?split=test&n=2&size=64x96']",
          "--set", "train_data=['synthetic?split=train&n=8&size=64x96']", "--set", "teacher.batch_size=1")


@pytest.mark.slow
def test_a_tiny_run_that_learns_nothing_is_named_in_the_log_and_the_report():
    run_dir = Path(short_temp_dir("guards")) / "run"
    proc = _cli("run", "--preset", "tiny", "--run-dir", str(run_dir), "--no-progress", *FROZEN)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((run_dir / "report.json").read_text())
    found = {(w["stage"], w["guard"]) for w in report["warnings"]}
    assert {("teachers: t0", "loss_fell"), ("teachers: t0", "flow_collapsed"), ("pseudo-labels", "label_flow"),
            ("student", "flow_collapsed")} <= found, found
    assert "degenerate training: pseudo-labels: the teachers' flow on the training frames is near zero" in \
        proc.stdout + proc.stderr
    assert "(teacher.optim.lr, now 1e-12)" in proc.stdout + proc.stderr  # the advice is the run's own
    assert "## Warnings: degenerate training" in (run_dir / "report.md").read_text()
    # a frozen teacher's (near) zero flows agree with themselves: its occlusion masks were checked and applied
    t0 = report["stages"]["teachers"]["t0"]
    assert t0["occ_maps_dropped"] == 0.0 and t0["occ_checked"] < 0.05, t0


@pytest.mark.slow
def test_stop_ends_the_run_after_the_stage_and_keeps_what_it_wrote():
    run_dir = Path(short_temp_dir("guards")) / "run"
    proc = _cli("teachers", "--preset", "tiny", "--run-dir", str(run_dir), "--no-progress", *FROZEN,
                "--set", "guards.on_degenerate=stop")
    assert proc.returncode == 2
    assert "stopped by guards.on_degenerate = stop: teachers: t0:" in proc.stderr
    assert (run_dir / "teachers" / "t0" / "model.pt").is_file()  # the finished teacher stays
    # the guards change no weight: with warn the same command reuses the teacher and goes on
    again = _cli("teachers", "--run-dir", str(run_dir), "--no-progress", *FROZEN, "--set", "guards.on_degenerate=warn")
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads(again.stdout)["t0"]["status"] == "reused"
