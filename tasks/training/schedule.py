"""The learning-rate schedules of a stage (``optim.schedule``): the multiple of ``optim.lr`` at each step."""

from __future__ import annotations

import math

import torch

from ..config import OptimConfig, StageConfig

#: PWC-Net+'s published restart schedule as mmflow configures it (configs/_base_/schedules/
#: pwcnet_plus_750k_schedule.py, read by mmflow.core.hooks.MultiStageLrUpdaterHook): 750k iterations in 5 cycles of
#: 150k; cycle k starts at its peak (5e-5, 3e-5, 2e-5, 1e-5, 5e-6: here relative to the first) and halves at each of
#: ten offsets inside the cycle, so its last 10k iterations run at peak / 1024
PWCNET_PLUS = {"iters": 750_000, "cycle": 150_000, "peaks": (1.0, 0.6, 0.4, 0.2, 0.1),
               "halvings": (45_000, 65_000, 85_000, 95_000, 97_500, 100_000, 110_000, 120_000, 130_000, 140_000)}


def pwcnet_plus_factor(step: int, *, steps: int) -> float:
    """The lr factor of ``step`` (0-based) under :data:`PWCNET_PLUS` stretched to a stage of ``steps`` steps.

    Step s stands for the source's iteration t = s · 750k / steps; mmflow's rule on t: cycle
    k = min(⌊t / 150k⌋, 4), factor = peaks[k] · ½^(number of halving offsets ≤ t − 150k·k). Compared in
    integers (t · steps against offset · steps), so the boundaries are exact for any ``steps``.
    """
    src = PWCNET_PLUS
    t = step * src["iters"]  # the source iteration, times ``steps``
    cycle = min(t // (src["cycle"] * steps), len(src["peaks"]) - 1)
    within = t - cycle * src["cycle"] * steps
    halvings = sum(within >= offset * steps for offset in src["halvings"])
    return src["peaks"][cycle] * 0.5 ** halvings


#: the one-cycle policy (Smith & Topin 2019) as torch.optim.lr_scheduler.OneCycleLR defaults it: the share of the
#: steps that rise, the start (lr / div) and the end (lr / div / final_div)
ONE_CYCLE = {"rise": 0.3, "div": 25.0, "final_div": 1e4}


def one_cycle_factor(step: int, *, steps: int) -> float:
    """The lr factor of ``step`` (0-based) under :data:`ONE_CYCLE`: a linear rise from 1/div to 1 over the first
    ``rise`` of the steps, then a cosine fall to 1/(div·final_div) at the last step."""
    src = ONE_CYCLE
    start, end = 1.0 / src["div"], 1.0 / (src["div"] * src["final_div"])
    top = max(1, round(src["rise"] * steps))  # the step at the peak
    if step < top:
        return start + (1.0 - start) * step / top
    fall = max(1, steps - 1 - top)
    t = min(1.0, (step - top) / fall)
    return end + (1.0 - end) * 0.5 * (1.0 + math.cos(math.pi * t))


def warmup_steps(stage: StageConfig) -> int:
    """The steps of a stage's warm-up: the teacher's all-pixel phase (TeacherConfig.warmup_steps); 0 for a stage
    without one (student, fine-tuning)."""
    return int(getattr(stage, "warmup_steps", 0))


def lr_factor(optim: OptimConfig, *, steps: int, step: int, warmup: int = 0) -> float:
    """The multiple of ``optim.lr`` that step ``step`` (0-based) of a stage of ``steps`` steps trains with;
    ``warmup``: the stage's warm-up steps (:func:`warmup_steps`), read by ``warmup_then_pwcnet_plus`` only."""
    if optim.schedule == "constant":
        return 1.0
    if optim.schedule == "pwcnet_plus":
        return pwcnet_plus_factor(step, steps=steps)
    if optim.schedule == "warmup_then_pwcnet_plus":
        # ours: the warm-up at lr, then PWC-Net+'s five cycles stretched over the steps after it, so the
        # occlusion-aware phase starts at lr (the paper's 1e-4) and ends annealed
        if step < warmup:
            return 1.0
        return pwcnet_plus_factor(step - warmup, steps=steps - warmup)
    if optim.schedule == "one_cycle":
        return one_cycle_factor(step, steps=steps)
    if optim.schedule == "step":  # DDFlow's code: tf.train.exponential_decay(..., staircase=True)
        return optim.cycle_decay ** (step // optim.cycle_steps)
    # 'disrupted': an exponential decay to cycle_decay inside each cycle, restarted at lr
    return optim.cycle_decay ** ((step % optim.cycle_steps) / optim.cycle_steps)


def cycle_ends(optim: OptimConfig, *, steps: int, warmup: int = 0) -> list[int]:
    """The step counts at which the cycles of a PWC-Net+ schedule end (the steps done when the last step of each
    cycle has trained, each at its peak / 1024), in order; the last is ``steps``. Cycle k of the (stretched)
    schedule holds the steps whose source iteration t = s · 750k / S lies in [150k·k, 150k·(k + 1)), so it ends
    after step ⌈(k + 1) · S / 5⌉ − 1 (S: the steps after the warm-up for ``warmup_then_pwcnet_plus``). ValueError
    for a schedule without PWC-Net+'s cycles."""
    if optim.schedule not in ("pwcnet_plus", "warmup_then_pwcnet_plus"):
        raise ValueError(f"schedule {optim.schedule!r} has no PWC-Net+ cycles")
    start = warmup if optim.schedule == "warmup_then_pwcnet_plus" else 0
    span, src = steps - start, PWCNET_PLUS
    cycles = len(src["peaks"])
    return [start - (-(k + 1) * src["cycle"] * span // src["iters"]) for k in range(cycles)]


def member_steps(stage: StageConfig) -> list[int]:
    """The steps whose checkpoints a stage writes and keeps for the ensemble (beside its ``keep`` newest): with
    ``teacher.members = cycles`` the end of every cycle of its schedule (:func:`cycle_ends`; its members are the last
    ``labels.members_per_teacher`` of them, one annealed minimum each); [] otherwise (the members are the last
    checkpoints)."""
    if getattr(stage, "members", "last") != "cycles":
        return []
    return cycle_ends(stage.optim, steps=stage.steps, warmup=warmup_steps(stage))


def make_scheduler(optimizer: torch.optim.Optimizer, optim: OptimConfig, *, steps: int,
                   warmup: int = 0) -> torch.optim.lr_scheduler.LambdaLR:
    """The stage's schedule (:func:`lr_factor`) as a LambdaLR; its state (the step) is in every checkpoint."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(optim, steps=steps, step=step, warmup=warmup))
