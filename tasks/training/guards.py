"""Degenerate-training guards: a stage that ran without learning is named, with its figure and what to try.

The failure they catch (seen on a user's own frames with settings sized for other data): teachers whose loss stays
flat predict (near) zero flow; a zero flow passes the fw-bw check everywhere, so every pseudo-label is confident;
the student copies them and its loss reaches 0 — a zero-flow model, reported only by the final table. Each check
reads what the stage already left (``metrics.jsonl``, the label manifest's per-shard statistics), so a rerun of a
finished run checks again at no cost:

- teachers: the loss did not fall during the warm-up, or rose from a trained start (:func:`check_loss_fell`),
  their flow on the training frames collapsed to (near) zero (:func:`check_flow_collapsed`), or the occlusion-aware
  phase did not run because the collapse guard dropped (nearly) every occlusion map (:func:`check_occlusion_ran`);
- labels: the ensemble's flow on the training frames is (near) zero (:func:`check_label_flow`), or the confident
  share of the labels is 0 % or 100 % (:func:`check_confident_share`);
- student: its flow collapsed (:func:`check_flow_collapsed`), or its smoothed loss ends at the floor of an exact
  copy of its labels (:func:`check_loss_not_zero`; ψ(0) > 0 makes that floor 4·0.01^0.4 ≈ 0.63, not 0).

One finding is a notice, not degenerate training (it warns and never stops): a teacher whose occlusion-aware phase
did not run (:func:`check_occlusion_ran`) still learnt, on every pixel. Thresholds and the action (``warn`` or
``stop``) are the config's ``guards`` section. Each message ends with what to
try; the driver passes :func:`what_to_try` of the run's config, which names only what the run did not already do.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from ..config import PRESETS, Config, level_weights_key
from ..errors import DistillFlowError
from .resolve import pretrain_on, real_data, relative_crops, trained_start

#: the coarse levels that get the demo's short teachers off zero flow, the demo preset's (docs/results.md, "Learning
#: per CPU-minute")
COARSE_LEVELS = PRESETS["demo"]()["teacher"]["level_weights"]

#: what to try when the teachers do not learn on the user's data, for a caller without the run's config
TRY_TEACHERS = ("try crops sized for your frames (teacher.crop_rule=relative: 40 % of each side), starting the "
                "teachers from a trained model (teacher.pretrain=on, the run's synthetic pre-training, or "
                "teacher.init_checkpoint, e.g. the demo's RUN/teachers/t0), the photometric loss on coarser levels "
                f"too (teacher.level_weights={COARSE_LEVELS}), more steps (teacher.steps) or another learning rate "
                "(teacher.optim.lr)")


def what_to_try(cfg: Config, *, stage: str = "teachers") -> str:
    """The advice of a finding, naming only what the run did not already do: relative crops unless they are in
    effect, a trained start unless the teachers have one (a longer pre-training when they start from the run's own),
    coarse levels unless the loss has them, then more steps and another learning rate with their values now.
    ``stage="pretrain"``: the synthetic pre-training's own steps and data."""
    t = cfg.teacher
    if stage == "pretrain":
        return (f"try more pre-training steps (teacher.pretrain_steps, now {t.pretrain_steps}) or other pre-training "
                f"data (teacher.pretrain_data, now {t.pretrain_data!r}), or no pre-training (teacher.pretrain=off)")
    tries = []
    if not relative_crops(t.crop_rule, real=real_data(cfg.train_data)):
        tries.append("crops sized for your frames (teacher.crop_rule=relative: 40 % of each side)")
    if pretrain_on(cfg):
        tries.append(f"a longer synthetic pre-training (teacher.pretrain_steps, now {t.pretrain_steps})")
    elif not trained_start(cfg):
        tries.append("starting the teachers from a trained model (teacher.pretrain=on, the run's synthetic "
                     "pre-training, or teacher.init_checkpoint, e.g. the demo's RUN/teachers/t0)")
    if len(level_weights_key(t.level_weights)) == 1:
        tries.append(f"the photometric loss on coarser levels too (teacher.level_weights={COARSE_LEVELS})")
    tries.append(f"more steps (teacher.steps, now {t.steps})")
    tries.append(f"another learning rate (teacher.optim.lr, now {t.optim.lr:g})")
    return "try " + ", ".join(tries[:-1]) + " or " + tries[-1]


class DegenerateTrainingError(DistillFlowError):
    """A guard found a stage that did not learn, and ``guards.on_degenerate`` is ``stop``."""


@dataclass(frozen=True)
class Finding:
    """One finding: the stage, the guard's name, the figure and the message. ``degenerate``: the stage did not learn
    (warned as "degenerate training", and ``guards.on_degenerate = stop`` ends the command); otherwise a notice, that
    part of the method did not run as the paper has it while the stage still learnt (warned, never stopping)."""

    stage: str
    guard: str
    value: float
    message: str
    degenerate: bool = True

    def as_dict(self) -> dict:
        """JSON-able form for report.json."""
        return {"stage": self.stage, "guard": self.guard, "value": self.value, "message": self.message,
                "degenerate": self.degenerate}


def is_degenerate(finding: dict) -> bool:
    """Whether a finding as report.json keeps it (:meth:`Finding.as_dict`) is degenerate training, not a notice; one
    written before notices existed is."""
    return bool(finding.get("degenerate", True))


def warning_heading(finding: dict) -> str:
    """How the warning of a finding as report.json keeps it starts."""
    return "degenerate training" if is_degenerate(finding) else "notice"


def _losses(lines: Sequence[dict], key: str = "loss_ema") -> list[tuple[int, float]]:
    """``(step, value of key)`` of a stage's metrics lines that have a finite one (skipped steps have none)."""
    out = []
    for line in lines:
        value = line.get(key)
        if isinstance(value, (int, float)) and value == value:
            out.append((int(line["step"]), float(value)))
    return out


def check_loss_fell(lines: Sequence[dict], *, stage: str, warmup_steps: int, min_drop: float,
                    min_points: int = 10, trained_start: bool = False,
                    advice: str = TRY_TEACHERS) -> Finding | None:
    """A teacher whose loss fell by no more than ``min_drop`` (a share) from the first fifth of its warm-up's logged
    steps to the last fifth (means of the raw step losses: the photometric loss on all pixels, Lpho without the
    occlusion mask, the same objective throughout the warm-up) has not learnt. Needs ``min_points`` logged steps in
    the warm-up; fewer are not judged.

    ``trained_start`` (the teachers start from ``teacher.init_checkpoint`` or the run's pre-training): the loss of a
    trained start may stay flat while the flow adapts, so only a loss that *rises* is named: the slope of a
    least-squares line through the warm-up's losses more than :data:`RISE_T` standard errors above zero."""
    points = [(s, v) for s, v in _losses(lines, "loss") if s <= warmup_steps]
    if len(points) < min_points:
        return None
    if trained_start:
        return _loss_rose(points, stage=stage, advice=advice)
    k = len(points) // 5
    first = sum(v for _, v in points[:k]) / k
    last = sum(v for _, v in points[-k:]) / k
    drop = (first - last) / abs(first) if first else 0.0
    if drop > min_drop:
        return None
    return Finding(stage, "loss_fell", drop,
                   f"{stage}: the loss did not fall during the warm-up ({first:.4f} over its first logged steps → "
                   f"{last:.4f} by step {points[-1][0]}, {100 * drop:+.1f} %, not more than guards.min_loss_drop = "
                   f"{100 * min_drop:g} %): the teacher is not learning on this data; {advice}")


#: how many standard errors above zero the warm-up's loss slope must be for a trained start's loss to count as rising
RISE_T = 3.0
#: a fitted rise below this share of the fitted start is not named, however clean (rounding in a flat loss)
MIN_RISE = 1e-3


def _loss_rose(points: Sequence[tuple[int, float]], *, stage: str, advice: str) -> Finding | None:
    """The least-squares slope b of loss against step, t = b / se(b) with se(b)² = Σr² / ((n − 2)·Σ(x − x̄)²);
    a Finding when t > RISE_T and the fitted rise is at least MIN_RISE, valued as the fitted rise over the warm-up,
    a share of the fitted start."""
    n = len(points)
    xs, ys = [float(s) for s, _ in points], [v for _, v in points]
    x_mean, y_mean = sum(xs) / n, sum(ys) / n
    sxx = sum((x - x_mean) ** 2 for x in xs)
    if sxx == 0:
        return None
    slope = sum((x - x_mean) * (y - y_mean) for x, y in zip(xs, ys)) / sxx
    residual = sum((y - y_mean - slope * (x - x_mean)) ** 2 for x, y in zip(xs, ys)) / (n - 2)
    t = slope / (residual / sxx) ** 0.5 if residual > 0 else (float("inf") if slope > 0 else 0.0)
    start = y_mean + slope * (xs[0] - x_mean)
    end = y_mean + slope * (xs[-1] - x_mean)
    rise = (end - start) / abs(start) if start else 0.0
    if t <= RISE_T or rise < MIN_RISE:
        return None
    return Finding(stage, "loss_fell", -rise,
                   f"{stage}: the loss rose during the warm-up from the teachers' trained start (fitted {start:.4f} → "
                   f"{end:.4f} by step {points[-1][0]}, {100 * rise:+.1f} %, a slope {t:.1f} standard errors above "
                   f"zero): training is moving the teacher away from its start on this data; {advice}")


def check_label_flow(shards: Sequence[dict], *, stage: str, min_flow_px: float,
                     advice: str = TRY_TEACHERS) -> Finding | None:
    """The ensemble's mean flow magnitude over the training frames (the manifest's per-shard ``flow_px``, weighted
    by rows) below ``min_flow_px``: the teachers predict no motion, and a student of these labels learns none."""
    rows = [(s["rows"], s["flow_px"]) for s in shards if "flow_px" in s and s.get("rows")]
    if not rows:
        return None
    mean = sum(n * v for n, v in rows) / sum(n for n, _ in rows)
    if mean >= min_flow_px:
        return None
    return Finding(stage, "label_flow", mean,
                   f"{stage}: the teachers' flow on the training frames is near zero (mean |flow| {mean:.3f} px over "
                   f"{sum(n for n, _ in rows)} pairs, below guards.min_flow_px = {min_flow_px}): the pseudo-labels "
                   f"say nothing moves, and a student trained on them learns a zero-flow model. Unless your frames "
                   f"really are still, {advice}")


def check_confident_share(shards: Sequence[dict], *, stage: str, margin: float,
                          advice: str = TRY_TEACHERS) -> Finding | None:
    """The confident share of the pseudo-labels (mean of the fw-bw confidence M = 1 − O) at most ``margin`` or at
    least 1 − ``margin``: every pixel occluded, or none (a zero flow passes the fw-bw check everywhere)."""
    rows = [(s["rows"], s["confident_fw"]) for s in shards if "confident_fw" in s and s.get("rows")]
    if not rows:
        return None
    share = sum(n * v for n, v in rows) / sum(n for n, _ in rows)
    if margin < share < 1 - margin:
        return None
    why = ("every pixel passes the fw-bw check, which a (near) zero flow does everywhere" if share >= 1 - margin
           else "every pixel fails the fw-bw check: the forward and backward flows disagree everywhere")
    return Finding(stage, "confident_share", share,
                   f"{stage}: {100 * share:.2f} % of the pseudo-label pixels are confident: {why}, so the labels "
                   f"carry no occlusion information (expected a share strictly between {100 * margin:g} % and "
                   f"{100 * (1 - margin):g} %, guards.confident_margin); {advice}")


def check_flow_collapsed(lines: Sequence[dict], *, stage: str, min_flow_px: float,
                         advice: str = TRY_TEACHERS) -> Finding | None:
    """A model whose mean |flow| on its training batches (the ``flow_px`` term of its metrics, the mean of the last
    fifth of the logged steps) is below ``min_flow_px`` predicts no motion on the training frames."""
    points = [(int(ln["step"]), float(ln["terms"]["flow_px"])) for ln in lines
              if isinstance(ln.get("terms"), dict) and isinstance(ln["terms"].get("flow_px"), (int, float))]
    if not points:
        return None
    tail = points[-max(1, len(points) // 5):]
    mean = sum(v for _, v in tail) / len(tail)
    if mean >= min_flow_px:
        return None
    return Finding(stage, "flow_collapsed", mean,
                   f"{stage}: the flow collapsed to (near) zero on the training frames (mean |flow| {mean:.3f} px over "
                   f"the last logged steps, up to step {tail[-1][0]}, below guards.min_flow_px = {min_flow_px}). "
                   f"Unless your frames really are still, {advice}")


def occlusion_advice(cfg: Config) -> str:
    """What to try when the teachers' occlusion-aware phase did not run, with the run's values: more steps, a longer
    warm-up, a decaying learning rate unless it already decays, or the paper's unguarded masks."""
    t = cfg.teacher
    tries = [f"more steps (teacher.steps, now {t.steps})",
             f"a longer warm-up on all pixels so the flows agree before the masks switch on (teacher.warmup_fraction, "
             f"now {t.warmup_fraction:g})"]
    if t.optim.schedule == "constant":
        tries.append("a learning rate that decays by the end (teacher.optim.schedule, now constant)")
    tries.append("teacher.max_occluded=1 to apply every mask as the paper does (on short schedules it risks the "
                 "all-occluded collapse the guard is there for)")
    return "try " + ", ".join(tries[:-1]) + " or " + tries[-1]


def occlusion_phase(lines: Sequence[dict], *, warmup_steps: int) -> dict | None:
    """A teacher's occlusion-aware phase as its metrics saw it, over the logged steps after the warm-up: ``steps``
    (how many, first and last), ``occluded`` (mean share the fw-bw check called occluded, the ``occ_fraction`` term)
    and ``dropped`` (mean share of the occlusion maps the collapse guard dropped, ``occ_dropped``); None without
    such lines (metrics written before these terms were logged, or no step after the warm-up logged)."""
    points = [(int(ln["step"]), float(ln["terms"]["occ_dropped"]), float(ln["terms"].get("occ_fraction", "nan")))
              for ln in lines if int(ln.get("step", 0)) > warmup_steps and isinstance(ln.get("terms"), dict)
              and isinstance(ln["terms"].get("occ_dropped"), (int, float))]
    if not points:
        return None
    return {"steps": len(points), "first": points[0][0], "last": points[-1][0],
            "occluded": sum(o for _, _, o in points) / len(points),
            "dropped": sum(d for _, d, _ in points) / len(points)}


def check_occlusion_ran(lines: Sequence[dict], *, stage: str, warmup_steps: int, max_dropped: float,
                        max_occluded: float, min_points: int = 5, advice: str = "") -> Finding | None:
    """A teacher whose collapse guard dropped at least ``max_dropped`` of its occlusion maps after the warm-up
    (:func:`occlusion_phase`) trained on every pixel throughout: the occlusion-aware phase of the method did not run.
    Fewer than ``min_points`` such logged steps, or ``max_dropped`` ≥ 1, are not judged."""
    phase = occlusion_phase(lines, warmup_steps=warmup_steps)
    if max_dropped >= 1 or phase is None or phase["steps"] < min_points or phase["dropped"] < max_dropped:
        return None
    message = (f"{stage}: the occlusion-aware phase did not run: after the warm-up (logged steps {phase['first']}–"
               f"{phase['last']}) the fw-bw check called {100 * phase['occluded']:.0f} % of the pixels occluded on "
               f"average, and the collapse guard (teacher.max_occluded = {max_occluded:g}) dropped "
               f"{100 * phase['dropped']:.0f} % of the occlusion maps (guards.max_dropped_masks = {max_dropped:g}), "
               f"so every pixel counted as in the warm-up (the teacher learnt, without the paper's occlusion "
               f"handling): its forward and backward flows still disagree on most pixels; {advice}")
    return Finding(stage, "occlusion_dropped", phase["dropped"], message, degenerate=False)


def check_loss_not_zero(lines: Sequence[dict], *, stage: str, min_loss: float, floor: float = 0.0,
                        advice: str = TRY_TEACHERS) -> Finding | None:
    """A student whose smoothed loss ends within ``min_loss`` of its ``floor`` (the loss of an exact copy of its
    targets: ψ(0) = 0.01^0.4 per term, :func:`tasks.training.stages.student_loss_floor`) reproduces them exactly: with
    pseudo-labels that happens when they are (near) zero flow, and the model then predicts none."""
    points = _losses(lines)
    if not points:
        return None
    step, last = points[-1]
    if last - floor >= min_loss:
        return None
    return Finding(stage, "loss_zero", last - floor,
                   f"{stage}: the loss ended at {last:.5f} by step {step}, {last - floor:.2e} above the floor of an "
                   f"exact copy of its targets ({floor:.4f}; guards.min_student_loss = {min_loss:g}): the model "
                   f"reproduces its pseudo-labels exactly, which labels of (near) zero flow allow — see the labels' "
                   f"warnings; {advice}")


def act(findings: Sequence[Finding], *, on_degenerate: str, warn) -> list[dict]:
    """Warn of each finding (``warn(message)``) and return them as dicts; with ``on_degenerate = stop`` and a
    degenerate one, raise :class:`DegenerateTrainingError` after the warnings (notices never stop). The stage's
    outputs stay, so once the settings are changed the same command continues."""
    found = [f.as_dict() for f in findings]
    for finding in found:
        warn(f"{warning_heading(finding)}: {finding['message']}")
    degenerate = [f for f in findings if f.degenerate]
    if degenerate and on_degenerate == "stop":
        raise DegenerateTrainingError(
            f"stopped by guards.on_degenerate = stop: {degenerate[0].message}. Everything written so far is kept: "
            f"change the settings and run the same command again (or set guards.on_degenerate=warn to go on)")
    return found
