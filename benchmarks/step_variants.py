"""step_variants: the demo's teacher step under one change at a time, as a ratio to today's step (interleaved rounds,
median of per-round ratios; < 1 = faster), for docs/results.md's "Steps bought" table. Not part of
``distillflow bench``: the ``torch.compile`` variants spend minutes compiling before their first step.

    python -m distillflow.benchmarks.step_variants                              # every variant, 1 thread
    python -m distillflow.benchmarks.step_variants --variants width0.25 width0.375 --rounds 8

Variants: ``width<W>`` (``model.width``), ``compile-network`` (``torch.compile`` of the network),
``compile-loss`` (``torch.compile`` of the whole teacher loss: both directions, census, occlusion, smoothness).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Callable

import torch

from ..tasks.config import PRESETS
from ..tasks.training.stages import TeacherObjective
from . import train_step
from .harness import median, paired_ratio


def _demo_step() -> dict:
    """The demo preset's teacher step: its crop, batch, width and pyramid levels."""
    preset = PRESETS["demo"]()
    teacher, model = preset["teacher"], preset["model"]
    return {"size": tuple(teacher["crop"]), "batch": teacher["batch_size"], "width": model["width"],
            "levels": model["levels"]}


#: the demo's teacher step (64×96 crops, batch 4, width 0.5, 4 pyramid levels today)
DEMO = _demo_step()
VARIANTS = ("width0.25", "width0.375", "compile-network", "compile-loss")


def _step(variant: str, *, device: torch.device) -> Callable[[], float]:
    """The demo step with ``variant`` applied (``demo``: none; :func:`measure` checks the names), compiled where it
    asks and warmed up."""
    settings = dict(DEMO)
    if _is_width(variant):
        settings["width"] = float(variant[len("width"):])
    elif variant == "compile-network":
        build = train_step.build_stage_model
        train_step.build_stage_model = lambda cfg: torch.compile(build(cfg))
        try:
            return _warm(train_step.teacher_step_fn(device=device, **settings))
        finally:
            train_step.build_stage_model = build
    elif variant == "compile-loss":
        eager, compiled = TeacherObjective.loss, torch.compile(TeacherObjective.loss)
        step = train_step.teacher_step_fn(device=device, **settings)

        def with_compiled_loss() -> float:
            TeacherObjective.loss = compiled
            try:
                return step()
            finally:
                TeacherObjective.loss = eager

        return _warm(with_compiled_loss)
    return _warm(train_step.teacher_step_fn(device=device, **settings))


def _is_width(variant: str) -> bool:
    """``width<W>`` with W a positive number."""
    try:
        return variant.startswith("width") and float(variant[len("width"):]) > 0
    except ValueError:
        return False


def _warm(step: Callable[[], float], *, steps: int = 3) -> Callable[[], float]:
    """``step`` after ``steps`` untimed calls (compilation, allocator, caches), with its warm-up seconds on it."""
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    step.warmup_s = time.perf_counter() - t0  # type: ignore[attr-defined]
    return step


def measure(variants: list[str], *, rounds: int, device: torch.device) -> dict:
    """Each variant's median step time and its ratio to the demo step's, rounds interleaved (order alternating)."""
    unknown = [v for v in variants if v not in VARIANTS and not _is_width(v)]
    if unknown:
        raise ValueError(f"unknown variant(s) {', '.join(unknown)}; choose from {', '.join(VARIANTS)} "
                         f"(or any width<W>, e.g. width0.125)")
    steps = {name: _step(name, device=device) for name in ["demo", *variants]}
    times: dict[str, list[float]] = {name: [] for name in steps}
    for r in range(rounds):
        for name in (list(steps) if r % 2 == 0 else list(steps)[::-1]):
            t0 = time.perf_counter()
            steps[name]()
            times[name].append(time.perf_counter() - t0)
    return {"step": dict(DEMO, size=list(DEMO["size"])), "threads": torch.get_num_threads(), "rounds": rounds,
            "variants": {name: {"step_ms": median(times[name]) * 1e3,
                                # this variant's step time / the demo step's, per round, median
                                "vs_demo": paired_ratio(times[name], times["demo"]),
                                "warmup_s": steps[name].warmup_s} for name in steps}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m distillflow.benchmarks.step_variants", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), help="which variants (default: all)")
    parser.add_argument("--rounds", type=int, default=8, help="interleaved timed rounds (default 8)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as a teacher actor)")
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        report = measure(args.variants, rounds=args.rounds, device=torch.device(args.device))
    except ValueError as err:
        parser.error(str(err))
    json.dump(report, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
