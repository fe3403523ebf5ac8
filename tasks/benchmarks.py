"""Performance benchmarks that need no Ray: training step vs the machine's peak, inference, cost volume, labelling
overhead, the student's input pipeline, and the single-process / bare-process halves of the Ray benchmark.

Every figure is a ratio of quantities measured in the same run, from interleaved repetitions (A B A B …, the order
flipped every round) and reduced by the median of the per-round ratios, so it holds on a shared, noisy machine.
On CUDA every timing synchronises the device before and after the timed call.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

#: targets of the headline figures: (benchmark, measure) -> (comparison, threshold)
TARGETS: dict[tuple[str, str], tuple[str, float]] = {
    ("train_step", "fraction_of_peak"): (">=", 0.25),
    ("cost_volume", "speedup"): (">=", 2.0),
    ("cost_volume", "max_abs_diff"): ("<=", 1e-4),
    ("labeling", "overhead_vs_inference"): ("<=", 0.10),
    ("ray", "parallel_speedup"): (">=", 1.2),
    ("ray", "overhead_vs_processes"): ("<=", 0.10),
    ("student_input", "wait_fraction"): ("<=", 0.05),
}

#: the benchmark sections, in the order they run and print
SECTIONS = ("train_step", "inference", "cost_volume", "labeling", "ray", "student_input")


def log(message: str) -> None:
    """A progress line on stderr (stdout carries only the result)."""
    print(f"[bench] {message}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------------------------
# Settings: the full run (≈ 5 min on 2 CPU cores) and --quick (a smoke run of every benchmark)

@dataclass(frozen=True)
class BenchSettings:
    """Sizes and repetitions of every benchmark."""

    quick: bool
    repeats: int
    # train_step: teacher step of IRR-PWC at these (H, W), batch of pairs, network width
    train_sizes: tuple[tuple[int, int], ...]
    train_batch: int
    train_width: float
    # peak: float32 n×n matmul and a 3×3 conv2d of (B, C, H, W) → C channels
    peak_matmul_n: int
    peak_conv: tuple[int, int, int, int]
    # inference: the model at these (H, W) and width
    inference_sizes: tuple[tuple[int, int], ...]
    inference_width: float
    # cost volume: B, C, H, W
    cost_volume_shape: tuple[int, int, int, int]
    cost_volume_repeats: int
    # labelling: teachers × members per teacher ensemble of this width, pairs of this size in one shard
    label_teachers: int
    label_members_per_teacher: int
    label_width: float
    label_size: tuple[int, int]
    label_pairs: int
    # ray: two teachers of this many steps (tiny preset otherwise)
    teacher_steps: int
    ray_repeats: int
    # student_input: steps, batch and crop of the short student run (width = label_width)
    student_steps: int
    student_batch: int
    student_crop: tuple[int, int]


def bench_settings(*, quick: bool, device: torch.device) -> BenchSettings:
    """The full or --quick settings for ``device`` (CUDA gets larger peak problems)."""
    cuda = device.type == "cuda"
    if quick:
        return BenchSettings(
            quick=True, repeats=2, train_sizes=((64, 96), (96, 128)), train_batch=2, train_width=0.25,
            peak_matmul_n=4096 if cuda else 1024, peak_conv=(16, 128, 64, 64) if cuda else (2, 64, 48, 48),
            inference_sizes=((96, 320), (112, 256)), inference_width=1.0,
            cost_volume_shape=(1, 64, 96, 320), cost_volume_repeats=3,
            label_teachers=2, label_members_per_teacher=2, label_width=0.25, label_size=(64, 96), label_pairs=4,
            teacher_steps=4, ray_repeats=1,
            student_steps=4, student_batch=2, student_crop=(64, 96))
    return BenchSettings(
        quick=False, repeats=3, train_sizes=((96, 128), (256, 448)), train_batch=2, train_width=1.0,
        peak_matmul_n=8192 if cuda else 2048, peak_conv=(32, 256, 64, 64) if cuda else (4, 128, 64, 64),
        inference_sizes=((384, 1280), (448, 1024)), inference_width=1.0,
        cost_volume_shape=(1, 64, 96, 320), cost_volume_repeats=7,
        label_teachers=2, label_members_per_teacher=5, label_width=0.5, label_size=(96, 128), label_pairs=8,
        teacher_steps=60, ray_repeats=3,  # long enough that process start-up (~2 s) is not most of a run
        student_steps=20, student_batch=4, student_crop=(80, 112))


# ---------------------------------------------------------------------------------------------------------------
# Device, timing and ratios

def cpu_name() -> str:
    """The CPU model name (from /proc/cpuinfo where present)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def device_info(device: torch.device) -> dict:
    """Device name (CPU model or CUDA name), torch version, torch threads and CPU count."""
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    return {"device": name, "device_type": device.type, "cpu": cpu_name(), "torch": str(torch.__version__),
            "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
            "cuda": torch.version.cuda if device.type == "cuda" else None,
            "python": platform.python_version(),
            # on CUDA, convolutions may run in TF32 (cuDNN's default): the conv peak is then measured the same way
            "tf32": ({"matmul": bool(torch.backends.cuda.matmul.allow_tf32),
                      "cudnn": bool(torch.backends.cudnn.allow_tf32)} if device.type == "cuda" else None)}


def synchronize(device: torch.device) -> None:
    """Wait for queued CUDA work (no-op on CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], object], *, device: torch.device) -> float:
    """Seconds one call of ``fn`` takes, device synchronised before and after."""
    synchronize(device)
    t0 = time.perf_counter()
    fn()
    synchronize(device)
    return time.perf_counter() - t0


def interleave(cases: Mapping[str, Callable[[], object]], *, repeats: int, device: torch.device,
               warmup: int = 1) -> dict[str, list[float]]:
    """Time every case ``repeats`` times in interleaved rounds (order flipped each round) after ``warmup`` rounds."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be >= 1 and warmup >= 0, got repeats={repeats}, warmup={warmup}")
    names = list(cases)
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(warmup + repeats):
        order = names if r % 2 == 0 else names[::-1]
        for name in order:
            dt = timed(cases[name], device=device)
            if r >= warmup:
                times[name].append(dt)
    return times


def median(values: Sequence[float]) -> float:
    """Median of a non-empty sequence."""
    if len(values) == 0:
        raise ValueError("median of an empty sequence")
    return float(statistics.median(values))


def paired_ratio(numerators: Sequence[float], denominators: Sequence[float]) -> float:
    """Median over rounds of numerator_i / denominator_i (robust to slow drifts of the machine's speed)."""
    if len(numerators) != len(denominators) or not numerators:
        raise ValueError(f"need two equally long non-empty series, got {len(numerators)} and {len(denominators)}")
    return median([n / d for n, d in zip(numerators, denominators)])


def check_target(value: float, comparison: str, threshold: float) -> dict:
    """{"value", "target", "meets_target"} for ``value`` against ``comparison`` ('>=' or '<=') ``threshold``."""
    if comparison not in (">=", "<="):
        raise ValueError(f"comparison must be '>=' or '<=', got {comparison!r}")
    ok = math.isfinite(value) and (value >= threshold if comparison == ">=" else value <= threshold)
    return {"value": float(value), "target": f"{comparison} {threshold:g}", "meets_target": bool(ok)}


def attach_targets(section: str, results: dict) -> dict:
    """Replace each headline value of ``section`` by its {"value", "target", "meets_target"} record."""
    out = dict(results)
    for (name, measure), (comparison, threshold) in TARGETS.items():
        if name == section and measure in out:
            out[measure] = check_target(float(out[measure]), comparison, threshold)
    return out


def target_summary(benchmarks: Mapping[str, dict]) -> dict:
    """Which targets are met / missed (as 'section.measure') over all sections."""
    met, missed = [], []
    for section, results in benchmarks.items():
        for measure, value in results.items():
            if isinstance(value, dict) and "meets_target" in value:
                (met if value["meets_target"] else missed).append(f"{section}.{measure}")
    return {"all_met": not missed, "met": met, "missed": missed}


# ---------------------------------------------------------------------------------------------------------------
# FLOPs: counted with torch's FlopCounterMode, and the analytic counts used to check it

def conv2d_flops(*, batch: int, in_channels: int, out_channels: int, out_hw: tuple[int, int],
                 kernel: tuple[int, int], groups: int = 1) -> int:
    """Forward FLOPs of a conv2d: 2·B·C_out·H_out·W_out·(C_in/groups)·k_h·k_w (one multiply + one add each)."""
    if in_channels % groups or out_channels % groups:
        raise ValueError(f"channels ({in_channels} in, {out_channels} out) must be multiples of groups ({groups})")
    kh, kw = kernel
    ho, wo = out_hw
    return 2 * batch * out_channels * ho * wo * (in_channels // groups) * kh * kw


def matmul_flops(m: int, k: int, n: int) -> int:
    """FLOPs of an (m×k)·(k×n) matrix product: 2·m·k·n."""
    return 2 * m * k * n


def _inplace_baddbmm_flops(self_shape, a_shape, b_shape, *args, out_shape=None, **kwargs) -> int:
    """In-place batched matmul-accumulate (the cost volume's backward): 2·b·m·k·n."""
    b, m, k = a_shape
    return 2 * b * m * k * b_shape[-1]


def _conv_backward_flops(grad_out_shape, x_shape, w_shape, _bias, _stride, _padding, _dilation, transposed,
                         _output_padding, _groups, output_mask, out_shape=None, **kwargs) -> int:
    """Input and weight gradients of a convolution: each repeats every multiply-add of the forward once.

    (torch's own formula treats the weight of a grouped convolution as dense for the input gradient and counts it
    ``groups`` times over.)
    """
    from torch.utils.flop_counter import conv_flop_count

    forward = conv_flop_count(list(x_shape), list(w_shape), list(grad_out_shape), transposed=transposed)
    return forward * (int(bool(output_mask[0])) + int(bool(output_mask[1])))


def count_flops(fn: Callable[[], object]) -> int:
    """FLOPs of the matmuls and convolutions (forward and backward) executed by one call of ``fn``."""
    from torch.utils.flop_counter import FlopCounterMode

    aten = torch.ops.aten
    mapping = {aten.baddbmm_: _inplace_baddbmm_flops, aten.convolution_backward: _conv_backward_flops}
    with FlopCounterMode(display=False, custom_mapping=mapping) as counter:
        fn()
    return int(counter.get_total_flops())


def op_time_shares(fn: Callable[[], object], *, device: torch.device) -> dict[str, float]:
    """Share of one call's operator time in convolutions, matmuls and everything else (the FLOP-free ops), from
    torch.profiler self times (device time on CUDA)."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        fn()
        synchronize(device)
    totals = {"conv": 0.0, "matmul": 0.0, "other": 0.0}
    for event in prof.key_averages():
        t = float(getattr(event, "self_device_time_total", 0.0) if device.type == "cuda"
                  else event.self_cpu_time_total)
        name = event.key.lower()
        if "conv" in name:
            totals["conv"] += t
        elif name.split("::")[-1] in ("mm", "bmm", "baddbmm", "baddbmm_", "addmm", "matmul"):
            totals["matmul"] += t
        else:
            totals["other"] += t
    total = sum(totals.values()) or 1.0
    return {k: v / total for k, v in totals.items()}


# ---------------------------------------------------------------------------------------------------------------
# Peak dense FLOP/s of this device with the current threads

def peak_cases(settings: BenchSettings, *, device: torch.device) -> tuple[dict[str, Callable], dict[str, int]]:
    """Timed callables of a large float32 matmul and a large 3×3 conv2d, and the FLOPs of one call of each."""
    g = torch.Generator().manual_seed(0)
    n = settings.peak_matmul_n
    a = torch.randn(n, n, generator=g).to(device)
    b = torch.randn(n, n, generator=g).to(device)
    c = torch.empty(n, n, device=device)
    bc, ch, h, w = settings.peak_conv
    x = torch.randn(bc, ch, h, w, generator=g).to(device)
    k = torch.randn(ch, ch, 3, 3, generator=g).to(device) * 0.05

    def mm() -> None:
        torch.mm(a, b, out=c)

    @torch.no_grad()
    def conv() -> None:
        F.conv2d(x, k, padding=1)

    flops = {"matmul": matmul_flops(n, n, n),
             "conv2d": conv2d_flops(batch=bc, in_channels=ch, out_channels=ch, out_hw=(h, w), kernel=(3, 3))}
    return {"peak_matmul": mm, "peak_conv2d": conv}, flops


# ---------------------------------------------------------------------------------------------------------------
# train_step: a teacher step (fw + bw in one batched run, multi-scale census loss, backward, Adam)

def _synthetic_spec(*, n: int, size: tuple[int, int], split: str = "train") -> str:
    return f"synthetic?split={split}&n={n}&size={size[0]}x{size[1]}"


def _demo_config(overrides: Sequence[str]):
    """The demo preset with ``overrides`` (device auto)."""
    from tasks.config import load_config

    return load_config(preset="demo", overrides=list(overrides))


def teacher_step_fn(*, size: tuple[int, int], batch: int, width: float,
                    device: torch.device) -> Callable[[], float]:
    """One teacher training step on a fixed batch (occlusion-masked loss, after the warm-up), as a callable."""
    from models import build_model
    from tasks.stages import TeacherObjective, open_training_data

    cfg = _demo_config([f"model.width={width}", f"teacher.crop=[{size[0]}, {size[1]}]",
                        f"teacher.batch_size={batch}",
                        "train_data=" + json.dumps([_synthetic_spec(n=max(2, batch), size=size)])])
    torch.manual_seed(0)
    model = build_model(cfg.model.arch, width=cfg.model.width).to(device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.teacher.optim.lr)
    objective = TeacherObjective(cfg, open_training_data(cfg.train_data), seed=0)
    data = {k: v.to(device) for k, v in objective.make_batch(0).items()}
    step_index = cfg.teacher.steps  # past the warm-up: the occlusion-masked loss
    clip = cfg.teacher.optim.grad_clip

    def step() -> float:
        loss, _ = objective.loss(model, data, step_index)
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
    return out


# ---------------------------------------------------------------------------------------------------------------
# inference: ms per pair for the model and the OpenCV baselines

def synthetic_pair(size: tuple[int, int], *, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic image pair of ``size`` (rendered at a quarter and upscaled: the content matters little here)."""
    import cv2

    from tasks.synthetic import SyntheticScenes

    h, w = size
    small = (max(32, h // 4), max(32, w // 4))
    s = SyntheticScenes(n=1, size=small, seed=seed, split="test")[0]
    up = lambda img: np.clip(cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR), 0, 1)  # noqa: E731
    return up(s.img1).astype(np.float32), up(s.img2).astype(np.float32)


def bench_inference(settings: BenchSettings, *, device: torch.device) -> dict:
    """ms per pair (forward flow) of IRR-PWC in eval mode, OpenCV DIS-medium and Farneback at each size."""
    from models import build_model
    from tasks.baselines import classical_flow
    from tasks.infer import to_tensor

    torch.manual_seed(0)
    model = build_model("irr_pwc", width=settings.inference_width).to(device).eval()
    cases = {}
    for size in settings.inference_sizes:
        key = f"{size[0]}x{size[1]}"
        img1, img2 = synthetic_pair(size)
        a, b = to_tensor(img1, device), to_tensor(img2, device)

        def net(a=a, b=b) -> None:
            with torch.no_grad():
                model(a, b)

        cases[f"model_{key}"] = net
        cases[f"dis_{key}"] = lambda i1=img1, i2=img2: classical_flow("dis", i1, i2)
        cases[f"farneback_{key}"] = lambda i1=img1, i2=img2: classical_flow("farneback", i1, i2)
    log(f"inference: {len(settings.inference_sizes)} sizes × {settings.repeats} rounds")
    times = interleave(cases, repeats=settings.repeats, device=device)
    out: dict = {"model": "irr_pwc", "width": settings.inference_width}
    for size in settings.inference_sizes:
        key = f"{size[0]}x{size[1]}"
        for method in ("model", "dis", "farneback"):
            out[f"{method}_ms_{key}"] = median(times[f"{method}_{key}"]) * 1e3
        out[f"model_over_dis_{key}"] = paired_ratio(times[f"model_{key}"], times[f"dis_{key}"])
    return out


# ---------------------------------------------------------------------------------------------------------------
# cost_volume: the tiled-matmul cost volume against the 81-shift loop

def bench_cost_volume(settings: BenchSettings, *, device: torch.device) -> dict:
    """Speed-up of models.correlation.cost_volume over cost_volume_loop (forward, and forward + backward) and
    their largest differences."""
    from models.correlation import cost_volume, cost_volume_loop

    b, c, h, w = settings.cost_volume_shape
    g = torch.Generator().manual_seed(0)
    f1 = torch.randn(b, c, h, w, generator=g).to(device)
    f2 = torch.randn(b, c, h, w, generator=g).to(device)
    grad = torch.randn(b, 81, h, w, generator=g).to(device)

    def forward(fn):
        def run() -> torch.Tensor:
            with torch.no_grad():
                return fn(f1, f2, max_displacement=4)
        return run

    def forward_backward(fn):
        def run() -> tuple[torch.Tensor, torch.Tensor]:
            x1, x2 = f1.clone().requires_grad_(True), f2.clone().requires_grad_(True)
            fn(x1, x2, max_displacement=4).backward(grad)
            return x1.grad, x2.grad
        return run

    cases = {"fast": forward(cost_volume), "loop": forward(cost_volume_loop),
             "fast_bw": forward_backward(cost_volume), "loop_bw": forward_backward(cost_volume_loop)}
    log(f"cost_volume: {b}×{c}×{h}×{w}, {settings.cost_volume_repeats} rounds")
    times = interleave(cases, repeats=settings.cost_volume_repeats, device=device)
    fast, loop = cases["fast"](), cases["loop"]()
    g_fast, g_loop = cases["fast_bw"](), cases["loop_bw"]()
    return {"shape": [b, c, h, w], "max_displacement": 4,
            "fast_ms": median(times["fast"]) * 1e3, "loop_ms": median(times["loop"]) * 1e3,
            "speedup": paired_ratio(times["loop"], times["fast"]),
            "fast_fwd_bwd_ms": median(times["fast_bw"]) * 1e3, "loop_fwd_bwd_ms": median(times["loop_bw"]) * 1e3,
            "speedup_fwd_bwd": paired_ratio(times["loop_bw"], times["fast_bw"]),
            "max_abs_diff": float((fast - loop).abs().max()),
            "grad_max_abs_diff": float(max((g_fast[0] - g_loop[0]).abs().max(), (g_fast[1] - g_loop[1]).abs().max()))}


# ---------------------------------------------------------------------------------------------------------------
# labeling: the ensemble labelling of one shard against the bare forward passes of its members

def make_checkpoints(folder: str | Path, *, teachers: int, members_per_teacher: int, width: float,
                     arch: str = "irr_pwc", seed: int = 0) -> list[str]:
    """Save ``teachers × members_per_teacher`` freshly built networks as real checkpoints (t<i>/ckpt-<k>.pt)."""
    from models import build_model
    from tasks.checkpoint import save_checkpoint

    paths = []
    for t in range(teachers):
        for k in range(members_per_teacher):
            torch.manual_seed(seed + 1000 * t + k)
            model = build_model(arch, width=width)
            optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
            extra = {"arch": arch, "width": width, "input_norm": "unit", "stage": "teacher", "teacher": t,
                     "step": k + 1}
            paths.append(save_checkpoint(Path(folder) / f"t{t}", k + 1, model=model, optimizer=optimizer,
                                         extra=extra, keep=members_per_teacher))
    return [str(p) for p in paths]


def read_flow_column(path: str | Path, column: str) -> np.ndarray:
    """A shard's tensor column as an N×… ndarray, read with plain pyarrow (no project code)."""
    import pyarrow.parquet as pq

    return pq.read_table(str(path)).column(column).combine_chunks().to_numpy_ndarray()


def bench_labeling(settings: BenchSettings, *, device: torch.device, workdir: str | Path) -> tuple[dict, dict]:
    """Pairs/s of tasks.labeling.label_shard, its overhead over the members' bare forward passes, shard bytes per
    pair and the float32 round trip. Returns (results, {"shards", "sha256", "members", "config"}) for the student
    benchmark.

    Rounds interleave: ``label`` (label_shard in a process that labelled before: members reused), ``load`` (loading
    the members afresh) and ``pure`` (the same forward passes on prepared tensors). A worker's first shard costs
    label + load.
    """
    from tasks.checkpoint import checkpoint_fingerprint
    from tasks.config import to_dict
    from tasks.datasets import open_dataset
    from tasks.infer import to_tensor
    from tasks.labeling import label_shard, plan_shards, shard_metadata
    from tasks.pseudo_label import forget_reused_members, label_samples, load_members
    from tasks.shards import write_shard
    from tasks.train import predict_pair

    workdir = Path(workdir)
    spec = _synthetic_spec(n=settings.label_pairs, size=settings.label_size)
    cfg = _demo_config(["train_data=" + json.dumps([spec]), f"model.width={settings.label_width}",
                        f"labels.shard_size={settings.label_pairs}",
                        f"labels.members_per_teacher={settings.label_members_per_teacher}"])
    cfg_dict = to_dict(cfg)
    members = make_checkpoints(workdir / "teachers", teachers=settings.label_teachers,
                               members_per_teacher=settings.label_members_per_teacher, width=settings.label_width)
    items = plan_shards(cfg.train_data, shard_size=settings.label_pairs)[0]
    metadata = shard_metadata(cfg, members, checkpoint_fingerprint(members))

    # the reference: the same forward passes (every member on every pair, fw + bw batched), nothing else
    loaded = load_members(members, device=device)
    dataset = open_dataset(spec)
    samples = [dataset[int(i)] for _, i, _ in items]
    tensors = [(to_tensor(s.img1, device), to_tensor(s.img2, device)) for s in samples]

    def pure() -> None:
        with torch.no_grad():
            for a, b in tensors:
                for model, extra in loaded:
                    predict_pair(model, a, b, input_norm=extra.get("input_norm", "unit"), both=True)

    shards: list[str] = []
    stats: list[dict] = []

    def label() -> None:
        path = workdir / "labels" / f"part-{len(shards):05d}.parquet"
        stats.append(label_shard(cfg_dict, members, items, str(path), metadata))
        shards.append(str(path))

    def load() -> None:
        # the loading a worker's first shard pays, timed on a separate copy: the copy label_shard reuses stays warm
        # (timed on the reused one, every other 'label' round ran on freshly built modules and paid their first-call
        # set-up, which a worker pays once, not per shard)
        load_members(members, device=device, reuse=False)

    log(f"labeling: {len(members)} members × {len(items)} pairs {settings.label_size[0]}x{settings.label_size[1]}, "
        f"{settings.repeats} rounds")
    times = interleave({"label": label, "load": load, "pure": pure}, repeats=settings.repeats, device=device)
    rounds = range(settings.repeats)
    # overhead = (labelling time − pure model time) / pure model time, per round, median
    overhead = median([(times["label"][i] - times["pure"][i]) / times["pure"][i] for i in rounds])
    first = median([(times["label"][i] + times["load"][i] - times["pure"][i]) / times["pure"][i] for i in rounds])

    # float32 round trip through Parquet, read back with plain pyarrow (two pairs are enough)
    few = samples[:2]
    rows = label_samples(loaded, few, device=device, alpha1=cfg.alpha1, alpha2=cfg.alpha2)
    roundtrip_path = workdir / "labels-roundtrip" / "part-00000.parquet"
    write_shard(str(roundtrip_path), rows, metadata=metadata)
    err = 0.0
    for column in ("flow_fw", "flow_bw", "spread_fw", "spread_bw"):
        stored = read_flow_column(roundtrip_path, column)
        err = max(err, float(np.abs(stored.astype(np.float64) - np.stack([r[column] for r in rows])).max()))
    relabel = max(float(np.abs(read_flow_column(shards[-1], c)[:len(few)] - np.stack([r[c] for r in rows])).max())
                  for c in ("flow_fw", "flow_bw"))
    last = stats[-1]
    results = {
        "members": len(members), "width": settings.label_width, "pairs": len(items),
        "size": list(settings.label_size),
        "pairs_per_s": len(items) / median(times["label"]),
        "label_shard_s": median(times["label"]), "pure_model_s": median(times["pure"]),
        "load_members_s": median(times["load"]),
        "overhead_vs_inference": overhead,
        "overhead_first_shard": first,
        "bytes_per_pair": last["bytes"] / last["rows"],
        "roundtrip_max_abs_err": err,
        "shard_vs_direct_max_abs_diff": relabel,
    }
    forget_reused_members()
    return results, {"shards": shards, "sha256": [s["sha256"] for s in stats], "members": members, "config": cfg}


# ---------------------------------------------------------------------------------------------------------------
# student_input: how long the student waits for its shard data

def bench_student_input(settings: BenchSettings, *, shards: Sequence[str], sha256: Sequence[str] | None,
                        init_checkpoint: str, label_config, workdir: str | Path) -> dict:
    """Share of a short student run spent waiting for batches (Prefetcher wait / run time)."""
    from tasks.config import to_dict, from_dict
    from tasks.stages import train_student

    data = to_dict(label_config)
    data["student"].update(steps=settings.student_steps, batch_size=settings.student_batch,
                           crop=list(settings.student_crop), ckpt_every=settings.student_steps,
                           log_every=settings.student_steps)
    cfg = from_dict(data)
    log(f"student_input: {settings.student_steps} steps, batch {settings.student_batch}, "
        f"crop {settings.student_crop[0]}x{settings.student_crop[1]}")
    out_dir = Path(tempfile.mkdtemp(prefix="student-", dir=workdir))
    result = train_student(cfg, list(shards), init_checkpoint, out_dir, shard_sha256=sha256)
    return {"steps": result.step, "batch": settings.student_batch, "crop": list(settings.student_crop),
            "wall_s": result.wall_s, "data_wait_s": result.data_wait_s,
            "step_ms": result.wall_s / max(1, result.step) * 1e3,
            # wait fraction = Prefetcher.wait_s / run time
            "wait_fraction": result.data_wait_s / result.wall_s}


# ---------------------------------------------------------------------------------------------------------------
# ray (the parts without Ray): two teachers one after the other in this process, or as two bare processes

def ray_teacher_config(settings: BenchSettings):
    """The tiny preset with ``teacher_steps`` steps: a short teacher run."""
    from tasks.config import load_config

    steps = settings.teacher_steps
    return load_config(preset="tiny", overrides=[f"teacher.steps={steps}", f"teacher.log_every={steps}"])


_CHILD = ("import json, sys, torch; torch.set_num_threads(int(sys.argv[2])); "
          "from tasks.config import from_dict; from tasks.stages import train_teacher; "
          "cfg = from_dict(json.load(open(sys.argv[1]))); "
          "[train_teacher(cfg, int(i), out) for i, out in zip(sys.argv[3::2], sys.argv[4::2])]")


def run_teacher_processes(cfg, groups: Sequence[Sequence[tuple[int, str | Path]]], *, threads: int) -> float:
    """Seconds to train teachers in fresh subprocesses, one per group, in parallel; each process has ``threads``
    torch threads and trains its group's (index, out_dir) teachers one after the other."""
    from tasks.config import to_dict
    from tasks.io_atomic import atomic_write_text

    first = Path(groups[0][0][1])
    cfg_path = first.parent / f"config-{os.getpid()}-{time.monotonic_ns()}.json"
    atomic_write_text(cfg_path, json.dumps(to_dict(cfg)))
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    t0 = time.perf_counter()
    procs = []
    for group in groups:
        argv = [sys.executable, "-c", _CHILD, str(cfg_path), str(int(threads))]
        for index, out in group:
            argv += [str(int(index)), str(out)]
        procs.append(subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
    errors = [p.communicate()[1] for p in procs]
    elapsed = time.perf_counter() - t0
    for p, err in zip(procs, errors):
        if p.returncode != 0:
            tail = err.decode("utf-8", "replace")[-2000:]
            raise RuntimeError(f"a benchmark teacher process exited with {p.returncode}:\n{tail}")
    return elapsed


def run_teachers_sequential(cfg, out_dirs: Sequence[str | Path], *, threads: int = 2) -> float:
    """Seconds to train the teachers one after the other in one fresh process with ``threads`` torch threads."""
    return run_teacher_processes(cfg, [list(enumerate(out_dirs))], threads=threads)


def run_teachers_parallel(cfg, out_dirs: Sequence[str | Path], *, threads: int = 1) -> float:
    """Seconds to train the teachers as bare parallel processes (no Ray), ``threads`` torch threads each."""
    return run_teacher_processes(cfg, [[(i, out)] for i, out in enumerate(out_dirs)], threads=threads)


# ---------------------------------------------------------------------------------------------------------------
# The table

def _fmt(value) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if value == 0:
            return "0"
        if not math.isfinite(value):
            return str(value)
        return f"{value:.3g}" if abs(value) < 1e-3 or abs(value) >= 1e5 else f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return "×".join(str(v) for v in value)
    return str(value)


def format_table(report: Mapping) -> str:
    """Aligned table: benchmark, measure, value, target, ok (header lines: device, torch, threads)."""
    rows = [("benchmark", "measure", "value", "target", "ok")]
    for section, results in report["benchmarks"].items():
        for measure, value in results.items():
            if isinstance(value, dict) and "meets_target" in value:
                rows.append((section, measure, _fmt(value["value"]), value["target"],
                             "yes" if value["meets_target"] else "NO"))
            else:
                rows.append((section, measure, _fmt(value), "", ""))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = [f"device: {report['device']} ({report['device_type']}), torch {report['torch']}, "
             f"{report['threads']} threads, {report['cpu_count']} CPUs{', quick' if report.get('quick') else ''}"]
    for k, r in enumerate(rows):
        lines.append("  ".join(cell.ljust(widths[i]) for i, cell in enumerate(r)).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    summary = report.get("targets", {})
    if summary:
        lines.append(f"targets met: {len(summary['met'])}/{len(summary['met']) + len(summary['missed'])}"
                     + (f"; missed: {', '.join(summary['missed'])}" if summary["missed"] else ""))
    return "\n".join(lines)
