"""train_step: a teacher step (fw + bw in one batched run, census loss, backward, Adam) against the measured peak."""

from __future__ import annotations

import json
import math
from typing import Callable

import torch

from ..tasks.runtime import AutocastForward, autocast_dtype
from ..tasks.training.stages import TeacherObjective, open_training_data
from ..tasks.training.train import build_stage_model
from .flops import count_flops, op_time_shares, peak_cases
from .harness import BenchSettings, demo_config, interleave, log, median, paired_ratio, synthetic_spec


def teacher_step_fn(*, size: tuple[int, int], batch: int, width: float, device: torch.device,
                    precision: str = "fp32", levels: int = 6) -> Callable[[], float]:
    """One teacher training step on a fixed batch (occlusion-masked loss, after the warm-up), as a callable;
    ``precision`` bf16: the forward under autocast, as ``teacher.precision`` trains it (fp16 is not benchmarked);
    ``levels``: the network's pyramid levels (``model.levels``)."""
    cfg = demo_config([f"model.width={width}", f"teacher.crop=[{size[0]}, {size[1]}]",
                        f"teacher.batch_size={batch}", f"model.levels={levels}",
                        "train_data=" + json.dumps([synthetic_spec(n=max(2, batch), size=size)])])
    torch.manual_seed(0)
    model = build_stage_model(cfg).to(device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.teacher.optim.lr)
    objective = TeacherObjective(cfg, open_training_data(cfg.train_data), seed=0)
    data = {k: v.to(device) for k, v in objective.make_batch(0).items()}
    step_index = cfg.teacher.steps  # past the warm-up: the occlusion-masked loss
    clip = cfg.teacher.optim.grad_clip
    dtype = autocast_dtype(precision, device=device)
    forward = model if dtype is None else AutocastForward(model, dtype=dtype, device_type=device.type)

    def step() -> float:
        loss, _ = objective.loss(forward, data, step_index)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        optimizer.step()
        return float(loss.detach())

    return step


def bench_train_step(settings: BenchSettings, *, device: torch.device) -> dict:
    """Samples/s and FLOP/s of the teacher step at each size, over the peak measured in the same rounds."""
    steps = {}
    flops = {}
    for size in settings.train_sizes:
        key = f"{size[0]}x{size[1]}"
        steps[key] = teacher_step_fn(size=size, batch=settings.train_batch, width=settings.train_width,
                                     device=device)
        flops[key] = count_flops(steps[key])  # one step, forward + backward (also a warm-up)
    peaks, peak_flops = peak_cases(settings, device=device)
    cases = dict(peaks, **{f"step_{k}": fn for k, fn in steps.items()})
    log(f"train_step: {len(steps)} sizes × {settings.repeats} rounds")
    times = interleave(cases, repeats=settings.repeats, device=device)
    rounds = settings.repeats
    # peak_i = max(matmul FLOPs / t, conv FLOPs / t) of round i
    peak_i = [max(peak_flops["matmul"] / times["peak_matmul"][i], peak_flops["conv2d"] / times["peak_conv2d"][i])
              for i in range(rounds)]
    out: dict = {"model": "irr_pwc", "width": settings.train_width, "batch_pairs": settings.train_batch,
                 "peak_matmul_gflops": peak_flops["matmul"] / median(times["peak_matmul"]) / 1e9,
                 "peak_conv2d_gflops": peak_flops["conv2d"] / median(times["peak_conv2d"]) / 1e9}
    out["peak_gflops"] = max(out["peak_matmul_gflops"], out["peak_conv2d_gflops"])
    fraction = math.nan
    for key in steps:
        t = times[f"step_{key}"]
        out[f"step_ms_{key}"] = median(t) * 1e3
        out[f"samples_per_s_{key}"] = settings.train_batch / median(t)
        out[f"gflop_per_step_{key}"] = flops[key] / 1e9
        out[f"gflops_{key}"] = flops[key] / median(t) / 1e9
        # fraction of peak = (FLOPs per step / step time) / peak FLOP/s, per round, median
        fraction = median([flops[key] / t[i] / peak_i[i] for i in range(rounds)])
        out[f"fraction_of_peak_{key}"] = fraction
    out["fraction_of_peak"] = fraction  # at the largest (last) size
    # where the largest step's time goes: FLOP-free ops (warps, census, activations, concatenations) dilute the rate
    for kind, share in op_time_shares(steps[key], device=device).items():
        out[f"time_share_{kind}_{key}"] = share
    out.update(bench_bf16_vs_fp32(settings, device=device))
    out.update(bench_levels(settings, device=device))
    return out


#: the demo's teacher step (crop, batch, width) and the pyramid depths compared on it
DEMO_STEP = {"size": (64, 96), "batch": 4, "width": 0.5}
LEVELS_COMPARED = (6, 4)


def bench_levels(settings: BenchSettings, *, device: torch.device) -> dict:
    """The demo's teacher step (64×96 crops, batch 4, width 0.5) with a 4-level IRR-PWC over the paper's 6 levels,
    interleaved rounds (median of per-round ratios: < 1 = the shallower network is faster): on frames this small the
    6-level network pads 96 columns to 128 and its coarsest levels are 1×2 pixels (``model.levels``)."""
    steps = {f"levels{n}": teacher_step_fn(device=device, levels=n, **DEMO_STEP) for n in LEVELS_COMPARED}
    log(f"train_step: levels {LEVELS_COMPARED[1]} vs {LEVELS_COMPARED[0]} at the demo's step, {settings.repeats} rounds")
    times = interleave(steps, repeats=settings.repeats, device=device)
    few, paper = LEVELS_COMPARED[1], LEVELS_COMPARED[0]
    return {f"demo_step_ms_levels{paper}": median(times[f"levels{paper}"]) * 1e3,
            f"demo_step_ms_levels{few}": median(times[f"levels{few}"]) * 1e3,
            # levels 4 vs 6 = a 4-level step's time / a 6-level step's, per round, median
            f"levels{few}_vs_{paper}": paired_ratio(times[f"levels{few}"], times[f"levels{paper}"])}


def bench_bf16_vs_fp32(settings: BenchSettings, *, device: torch.device) -> dict:
    """The teacher step with the forward in bf16 (autocast) over the same step in fp32, at the first train size,
    interleaved rounds (median of per-round ratios: > 1 = bf16 slower), and its first loss against fp32's."""
    size = settings.train_sizes[0]
    key = f"{size[0]}x{size[1]}"
    steps = {p: teacher_step_fn(size=size, batch=settings.train_batch, width=settings.train_width, device=device,
                                precision=p) for p in ("fp32", "bf16")}
    first = {p: fn() for p, fn in steps.items()}  # the same weights and batch: the first losses are comparable
    log(f"train_step: bf16 vs fp32 at {key}, {settings.repeats} rounds")
    times = interleave(steps, repeats=settings.repeats, device=device)
    return {"bf16_vs_fp32_size": list(size), "step_ms_fp32": median(times["fp32"]) * 1e3,
            "step_ms_bf16": median(times["bf16"]) * 1e3,
            # bf16 vs fp32 = a bf16 step's time / an fp32 step's, per round, median
            "bf16_vs_fp32": paired_ratio(times["bf16"], times["fp32"]),
            "bf16_loss_rel_diff": abs(first["bf16"] - first["fp32"]) / max(1e-12, abs(first["fp32"]))}


