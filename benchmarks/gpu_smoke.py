"""gpu_smoke: what only a GPU shows, in one command without Ray (``python -m distillflow.benchmarks.gpu_smoke``).

Run on a bare GPU machine (torch with CUDA, numpy, opencv-python-headless, pyarrow, scikit-image, pyyaml, tqdm,
pillow; no Ray, no network) from a checkout: ``PYTHONPATH=. python -m distillflow.benchmarks.gpu_smoke --json``
(docs/gpu.md). It writes one JSON object on stdout (progress on stderr) and exits non-zero when a check fails or
``nvidia-smi -L`` lists GPUs that torch cannot see. ``--dry`` runs every section at tiny sizes on the CPU (gloo for
the process group): the test of this module's own code. ``distillflow bench --gpu-smoke`` (orchestrator.bench) runs
the same sections, then Ray's placement with fractional GPUs and the tiny pipeline; here those two are reported as
skipped, with the reason.

Sections, each with a time cap derived from its FLOP count (:func:`section_caps`), in one budget (8 minutes on an
H100 by default; a section that would overrun it is skipped, and the run then fails):

- parity: CPU vs CUDA for warp, cost volume (and its gradient), census and IRR-PWC (convolutions in full float32;
  cuDNN's default TF32 reported, not judged);
- steps: a teacher and a student step of IRR-PWC (width 1) at batch 4, 320×896, in fp32 and bf16: ms, peak memory;
- dispatch: the bf16 teacher step at batch 1 and 4: a step's fixed cost, (4·t₁ − t₄) / 3, the time the GPU waits
  for the host's kernel launches;
- inference: forward + backward flow of one 384×1280 pair: ms and peak memory;
- input_rate: the student's loader at the ``paper`` preset's loader workers with one shard per worker (workers own
  whole shards) of KITTI rows → 320×896 crops, against the bf16 student step: samples/s it gives and needs;
- labeling: pairs/s of one labelling actor's work with the paper's ensemble (2 teachers × 5 members) on KITTI-size
  pairs;
- ddp: a one-rank data-parallel teacher through torch.distributed (NCCL) and ``tasks.training.train``'s replica
  path, against the same teacher alone: step time and weights;
- checkpoint: a teacher trained in one go, again, and stopped and resumed on the device: the resume is bitwise
  when two uninterrupted runs are (CUDA's atomics-based backward kernels need not be), the optimiser state
  follows the parameters to CPU and back;
- trajectory: 200 teacher steps from the same init in fp32 and in bf16: the two loss curves and their gap.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from ..models import build_model
from ..models.correlation import cost_volume
from ..models.warp import warp
from ..tasks.config import load_config, to_dict
from ..tasks.data.batching import default_loader_workers, from_wire, to_wire
from ..tasks.infer import to_tensor
from ..tasks.io import checkpoint as ckpt
from ..tasks.io.checkpoint import checkpoint_fingerprint
from ..tasks.io.io_atomic import atomic_write_text
from ..tasks.labels.labeling import ShardLabeller, pairs_per_batch, plan_shards, shard_metadata
from ..tasks.method.losses import census_loss, census_transform
from ..tasks.runtime import AutocastForward, autocast_dtype, predict_pair
from ..tasks.training.curves import METRICS_FILE
from ..tasks.training.stages import StudentObjective, TeacherObjective, open_training_data, train_teacher
from ..tasks.training.train import Replicas, build_stage_model, make_optimizer
from .flops import model_flops
from .harness import demo_config, device_info, log, median, synchronize, synthetic_spec
from .inference import synthetic_pair
from .input_pipeline import write_input_shard
from .labeling import make_checkpoints
from .student_input import loader_rate
from .train_step import teacher_step_fn

#: the paper's training crop and KITTI's inference size
TRAIN_SIZE, INFER_SIZE, BATCH = (320, 896), (384, 1280), 4
#: largest CPU-vs-CUDA difference accepted, relative to the largest magnitude of the CPU result
PARITY_RTOL = {"warp": 1e-5, "cost_volume": 1e-5, "cost_volume_grad": 1e-5, "census": 1e-5, "irr_pwc": 1e-3}
#: the whole run's budget on the GPU machine (its commands may run 10 minutes; 2 are left for start-up and slack)
BUDGET_S = 480.0
#: the sustained rate the caps assume, FLOP/s: a pessimistic H100 figure for a network of small convolutions, a
#: cost volume and grid_sample (fp32; docs/gpu.md), so a cap is an upper bound on a healthy card
CAP_RATE = 10e12
#: the bf16 teacher may end at most this much above the fp32 one after the trajectory's steps (relative)
TRAJECTORY_RTOL = 0.25


@dataclasses.dataclass(frozen=True)
class SmokeSizes:
    """The sizes of the smoke run (the real one on a GPU; :data:`TINY` for ``--dry`` on CPU)."""

    train: tuple[int, int] = TRAIN_SIZE
    infer: tuple[int, int] = INFER_SIZE
    batch: int = BATCH
    width: float = 1.0
    parity: tuple[int, int] = (128, 192)
    #: timed repetitions of each step (after one warm-up)
    repeats: int = 5
    #: the shard rows of input_rate (KITTI's frames) and the rows of each shard
    rows: tuple[int, int] = (375, 1242)
    rows_per_shard: int = 8
    #: the labelling ensemble, teachers × checkpoints each (the paper's 2 × 5), and its pairs per shard
    members: tuple[int, int] = (2, 5)
    label_size: tuple[int, int] = (375, 1242)
    label_pairs: int = 8
    #: ddp / checkpoint: teacher runs at this size (steps of ddp; checkpoint 4 = 2 + 2)
    small: tuple[int, int] = (128, 320)
    small_width: float = 1.0
    ddp_steps: int = 10
    #: trajectory: steps, crop and batch of the fp32 and bf16 teacher runs, a loss line every ``trajectory_every``
    trajectory_steps: int = 200
    trajectory_size: tuple[int, int] = (192, 448)
    trajectory_batch: int = 4
    trajectory_every: int = 10


#: ``--dry``: every section at sizes that run on 2 CPU cores in well under a minute
TINY = SmokeSizes(train=(64, 96), infer=(64, 96), batch=2, width=0.25, parity=(64, 64), repeats=1,
                  rows=(72, 104), rows_per_shard=4, members=(1, 2), label_size=(64, 96), label_pairs=2,
                  small=(64, 96), small_width=0.25, ddp_steps=3, trajectory_steps=8, trajectory_size=(64, 96),
                  trajectory_batch=2, trajectory_every=2)


def section_caps(sizes: SmokeSizes, *, rate: float = CAP_RATE) -> dict[str, float]:
    """Each section's time cap in seconds: its FLOPs (counted on the meta device: forward + backward ≈ 3 × the
    forward) at ``rate``, times 3 for launches, cuDNN's kernel search and the host's work, plus 20 s of set-up."""
    def train_flops(size, batch, width=sizes.width) -> float:
        # a training step runs forward and backward flow: a batch of 2·batch through the network, ×3 with backward
        return 3 * model_flops(width=width, size=size, batch=2 * batch)

    step = train_flops(sizes.train, sizes.batch)
    small = train_flops(sizes.small, 2, sizes.small_width)
    work = {
        "parity": 4 * model_flops(width=sizes.width, size=sizes.parity, batch=2),
        "steps": 4 * (sizes.repeats + 2) * step,
        "dispatch": 2 * (sizes.repeats + 2) * step,
        "inference": (sizes.repeats + 1) * model_flops(width=sizes.width, size=sizes.infer, batch=2),
        "input_rate": 0.0,
        "labeling": 2 * sizes.label_pairs * sizes.members[0] * sizes.members[1]
                    * model_flops(width=sizes.width, size=sizes.label_size, batch=2),
        "ddp": 2 * sizes.ddp_steps * small,
        "checkpoint": 3 * 4 * small,
        "trajectory": 2 * sizes.trajectory_steps * train_flops(sizes.trajectory_size, sizes.trajectory_batch),
    }
    return {name: round(20.0 + 3 * flops / rate, 1) for name, flops in work.items()}


def skip_reason() -> str | None:
    """Why the GPU smoke run cannot run here (None: it can)."""
    if not torch.cuda.is_available():
        return (f"no CUDA device is visible to torch {torch.__version__} (torch.cuda.is_available() is False); run "
                f"the GPU smoke check on a GPU machine, or with --dry to test its code on CPU")
    return None


def nvidia_smi_gpus() -> int | None:
    """The GPUs ``nvidia-smi -L`` lists (None: no nvidia-smi here, or it failed)."""
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return None
    try:
        out = subprocess.run([exe, "-L"], capture_output=True, text=True, timeout=30, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    return sum(1 for line in out.stdout.splitlines() if line.startswith("GPU "))


def gpu_visibility(*, listed: int | None = None) -> dict:
    """The GPUs the driver lists against those torch sees; not ok when the driver lists some torch cannot see (a
    CPU wheel of torch, or a driver older than its CUDA): a run would then train on the CPU."""
    listed = nvidia_smi_gpus() if listed is None else listed
    seen = torch.cuda.device_count() if torch.cuda.is_available() else 0
    out = {"nvidia_smi_gpus": listed, "torch_gpus": seen, "torch": torch.__version__,
           "torch_cuda": torch.version.cuda, "ok": not (listed and seen == 0)}
    if not out["ok"]:
        build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        out["error"] = (f"nvidia-smi lists {listed} GPU(s) but torch {torch.__version__} ({build}) sees none: "
                        f"install torch's CUDA wheel matching the driver (nvidia-smi's 'CUDA Version'), and check "
                        f"CUDA_VISIBLE_DEVICES ({os.environ.get('CUDA_VISIBLE_DEVICES', 'unset')})")
    return out


@contextlib.contextmanager
def tf32(enabled: bool) -> Iterator[None]:
    """cuDNN convolutions in TF32 (cuDNN's default) or in full float32, inside the block."""
    old = torch.backends.cudnn.allow_tf32
    torch.backends.cudnn.allow_tf32 = enabled
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32 = old


def _rel_diff(a, b) -> float:
    """max |a − b| / max |a| over matching tensors (tuples and lists compared element by element)."""
    if isinstance(a, (tuple, list)):
        return max(_rel_diff(x, y) for x, y in zip(a, b))
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).abs().max() / a.abs().max().clamp_min(1e-12))


def _weights_rel_diff(path_a: str, path_b: str) -> float:
    """The largest relative difference between two checkpoints' floating-point weights."""
    a, b = ckpt.load_model_weights(path_a)[0], ckpt.load_model_weights(path_b)[0]
    return max(_rel_diff(a[k], b[k]) for k in a if a[k].is_floating_point())


def _parity(name: str, fn: Callable[[torch.device], object], *, device: torch.device) -> dict:
    diff = _rel_diff(fn(torch.device("cpu")), fn(device))
    return {"rel_diff": diff, "tolerance": PARITY_RTOL[name], "ok": diff <= PARITY_RTOL[name]}


def check_parity(sizes: SmokeSizes, *, device: torch.device) -> dict:
    """CPU vs ``device`` on the same inputs: warp, cost volume (+ gradient), census, IRR-PWC (fw flows)."""
    h, w = sizes.parity
    g = torch.Generator().manual_seed(0)
    img1, img2 = torch.rand(2, 3, h, w, generator=g), torch.rand(2, 3, h, w, generator=g)
    flow = torch.randn(2, 2, h, w, generator=g) * 4
    f1, f2 = torch.randn(1, 32, h // 4, w // 4, generator=g), torch.randn(1, 32, h // 4, w // 4, generator=g)
    grad_out = torch.randn(1, 81, h // 4, w // 4, generator=g)
    torch.manual_seed(0)
    net = build_model("irr_pwc", width=sizes.width).eval()

    def cv_grad(dev):
        x1, x2 = f1.to(dev).requires_grad_(True), f2.to(dev).requires_grad_(True)
        cost_volume(x1, x2, max_displacement=4).backward(grad_out.to(dev))
        return x1.grad, x2.grad

    def census(dev):
        mask = torch.ones(2, 1, h, w, device=dev)
        return census_transform(img1.to(dev)), census_loss(img1.to(dev), img2.to(dev), mask)[None]

    def irr(dev):
        with torch.no_grad():
            return net.to(dev)(img1.to(dev), img2.to(dev))

    out = {
        "warp": _parity("warp", lambda d: warp(img2.to(d), flow.to(d))[0], device=device),
        "cost_volume": _parity("cost_volume", lambda d: cost_volume(f1.to(d), f2.to(d), max_displacement=4),
                               device=device),
        "cost_volume_grad": _parity("cost_volume_grad", cv_grad, device=device),
        "census": _parity("census", census, device=device),
    }
    with tf32(False):
        out["irr_pwc"] = _parity("irr_pwc", irr, device=device)
    with tf32(True):
        out["irr_pwc_tf32_rel_diff"] = _rel_diff(irr(torch.device("cpu")), irr(device))  # reported, not judged
    net.cpu()
    return out


def _measure(step: Callable[[], object], *, repeats: int, device: torch.device, cap_s: float = float("inf")) -> dict:
    """ms per call (median of up to ``repeats`` after one warm-up, fewer once ``cap_s`` has passed) and the peak
    memory of a call, in GiB."""
    t_start = time.perf_counter()
    step()
    synchronize(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for _ in range(repeats):
        synchronize(device)
        t0 = time.perf_counter()
        step()
        synchronize(device)
        times.append(time.perf_counter() - t0)
        if time.perf_counter() - t_start > cap_s:
            break
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    return {"ms": median(times) * 1e3, "peak_gib": peak, "repeats": len(times)}


def _free(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()


def student_batch(*, size: tuple[int, int], batch: int, seed: int = 1) -> dict[str, torch.Tensor]:
    """A fixed student batch: frames, labelled flows both ways and their confidences (80 % confident)."""
    h, w = size
    g = torch.Generator().manual_seed(seed)
    return {"img1": torch.rand(batch, 3, h, w, generator=g), "img2": torch.rand(batch, 3, h, w, generator=g),
            "flow_fw": torch.randn(batch, 2, h, w, generator=g), "flow_bw": torch.randn(batch, 2, h, w, generator=g),
            "conf_fw": (torch.rand(batch, 1, h, w, generator=g) > 0.2).float(),
            "conf_bw": (torch.rand(batch, 1, h, w, generator=g) > 0.2).float()}


def student_step_fn(*, size: tuple[int, int], batch: int, width: float, device: torch.device,
                    precision: str = "fp32") -> Callable[[], float]:
    """One student step (variant 2: distillation of a labelled flow + confidence, smoothness; backward, Adam) on a
    fixed batch; ``precision`` bf16: the forward under autocast."""
    cfg = demo_config([f"model.width={width}", f"student.crop=[{size[0]}, {size[1]}]", f"student.batch_size={batch}"])
    torch.manual_seed(0)
    model = build_model(cfg.model.arch, width=width).to(device).train()
    optimizer = make_optimizer(model, cfg.student.optim)
    objective = StudentObjective(cfg, None, seed=0)  # the stream is only read by make_batch
    data = {k: v.to(device) for k, v in student_batch(size=size, batch=batch).items()}
    dtype = autocast_dtype(precision, device=device)
    forward = model if dtype is None else AutocastForward(model, dtype=dtype, device_type=device.type)

    def step() -> float:
        loss, _ = objective.loss(forward, data, 0)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.student.optim.grad_clip)
        optimizer.step()
        return float(loss.detach())

    return step


def saved_activation_bytes(forward: Callable[[], object], *, exclude: list[torch.Tensor] = ()) -> int:
    """Bytes of the tensors autograd saves for backward while ``forward`` runs (each storage once, ``exclude``d
    ones, e.g. the parameters, left out): the activation memory of a training step, the bulk of its peak."""
    skip = {t.untyped_storage().data_ptr() for t in exclude}
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        if storage.data_ptr() not in skip:
            seen[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = forward()
    del out
    return sum(seen.values())


def estimate_step_memory(kind: str, *, size: tuple[int, int], batch: int, width: float = 1.0,
                         scale: float = 1.0) -> dict:
    """An estimate of a training step's peak memory in GiB, counted on CPU: weights + gradients + Adam's two
    moments (16 bytes per parameter) + the activations autograd saves (counted at ``size``, times ``scale``: counted
    at a quarter of the pixels, scale = 4). Workspaces and the backward's transient buffers are not in it."""
    cfg = demo_config([f"model.width={width}", f"teacher.crop=[{size[0]}, {size[1]}]",
                       f"student.crop=[{size[0]}, {size[1]}]", f"teacher.batch_size={batch}",
                       "train_data=" + json.dumps([synthetic_spec(n=max(2, batch), size=size)])])
    torch.manual_seed(0)
    model = build_model("irr_pwc", width=width).train()
    params = list(model.parameters())
    n = sum(p.numel() for p in params)
    if kind == "teacher":
        objective = TeacherObjective(cfg, open_training_data(cfg.train_data), seed=0)
        data, step = objective.make_batch(0), cfg.teacher.steps
    else:
        objective, step = StudentObjective(cfg, None, seed=0), 0
        data = {k: (torch.ones_like(v) if k.startswith("conf") else v)
                for k, v in student_batch(size=size, batch=batch).items()}
    saved = saved_activation_bytes(lambda: objective.loss(model, data, step)[0], exclude=params) * scale
    return {"parameters": n, "state_gib": 16 * n / 2**30, "activations_gib": saved / 2**30,
            "estimated_peak_gib": (16 * n + saved) / 2**30}


@contextlib.contextmanager
def cudnn_benchmark(device: torch.device) -> Iterator[None]:
    """cuDNN times its kernels once per shape on CUDA, as tasks.training.train.train runs its fixed-size stages."""
    old = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = device.type == "cuda"
    try:
        yield
    finally:
        torch.backends.cudnn.benchmark = old


def check_steps(sizes: SmokeSizes, *, device: torch.device, cap_s: float = float("inf")) -> dict:
    """Teacher and student steps at batch ``sizes.batch`` and ``sizes.train`` in fp32 and bf16: ms per step, peak
    memory, loss, and bf16 over fp32 (reported, not judged; the losses must be finite)."""
    out: dict = {"size": list(sizes.train), "batch": sizes.batch, "width": sizes.width,
                 "cudnn_benchmark": device.type == "cuda"}
    t0 = time.perf_counter()
    with cudnn_benchmark(device):
        for name, make in (("teacher", teacher_step_fn), ("student", student_step_fn)):
            for precision in ("fp32", "bf16"):
                step = make(size=sizes.train, batch=sizes.batch, width=sizes.width, device=device,
                            precision=precision)
                left = max(0.0, cap_s - (time.perf_counter() - t0)) / 2
                out[f"{name}_{precision}"] = dict(_measure(step, repeats=sizes.repeats, device=device, cap_s=left),
                                                  loss=step())
                del step
                _free(device)
            fp32, bf16 = out[f"{name}_fp32"], out[f"{name}_bf16"]
            out[f"{name}_bf16_vs_fp32"] = bf16["ms"] / fp32["ms"]
            out[f"{name}_memory_bf16_vs_fp32"] = (bf16["peak_gib"] / fp32["peak_gib"]) if fp32["peak_gib"] else None
    out["ok"] = all(np.isfinite(out[f"{n}_{p}"]["loss"]) for n in ("teacher", "student") for p in ("fp32", "bf16"))
    return out


def check_dispatch(sizes: SmokeSizes, *, device: torch.device, cap_s: float = float("inf")) -> dict:
    """The bf16 teacher step at batch 1 and at ``sizes.batch``: with t(b) = a + b·c, a step's fixed cost
    a = (b·t₁ − t_b) / (b − 1) is the launch overhead the host adds (reported, not judged)."""
    b = sizes.batch
    if b < 2:
        raise ValueError(f"dispatch needs a batch of at least 2 to compare with 1, got {b}")
    out: dict = {"size": list(sizes.train), "batch": b}
    with cudnn_benchmark(device):
        for batch in (1, b):
            step = teacher_step_fn(size=sizes.train, batch=batch, width=sizes.width, device=device,
                                   precision="bf16")
            out[f"batch_{batch}"] = _measure(step, repeats=sizes.repeats, device=device, cap_s=cap_s / 2)
            del step
            _free(device)
    t1, tb = out["batch_1"]["ms"], out[f"batch_{b}"]["ms"]
    out["fixed_ms_per_step"] = (b * t1 - tb) / (b - 1)
    out["per_sample_ms"] = (tb - t1) / (b - 1)
    out["batch_vs_1_per_sample"] = tb / (b * t1)  # < 1: the larger batch amortises the fixed cost
    return out


def check_inference(sizes: SmokeSizes, *, device: torch.device, cap_s: float = float("inf")) -> dict:
    """Forward and backward flow of one pair at ``sizes.infer`` (as ``distillflow infer``): ms and peak memory."""
    torch.manual_seed(0)
    model = build_model("irr_pwc", width=sizes.width).to(device).eval()
    img1, img2 = synthetic_pair(sizes.infer)
    a, b = to_tensor(img1, device), to_tensor(img2, device)

    def run() -> None:
        with torch.no_grad():
            predict_pair(model, a, b, both=True)

    return dict(_measure(run, repeats=sizes.repeats, device=device, cap_s=cap_s), size=list(sizes.infer))


def check_input_rate(sizes: SmokeSizes, *, device: torch.device, workdir: Path, student_ms: float) -> dict:
    """The student's loader at the paper preset's loader workers (auto on this device, at least 1), one shard of
    ``sizes.rows_per_shard`` rows of ``sizes.rows`` per worker (workers own whole shards: fewer shards leave
    workers idle) → ``sizes.train`` crops: samples/s against the bf16 student step's need, batch ÷ ``student_ms``."""
    paper = load_config(preset="paper").student
    workers = max(1, default_loader_workers(configured=paper.loader_workers, device_type=device.type,
                                            num_cpus=paper.num_cpus))
    paths = [write_input_shard(workdir / f"input-rate-{k}.parquet", size=sizes.rows, rows=sizes.rows_per_shard,
                               seed=30 + k)["path"] for k in range(workers)]
    log(f"gpu-smoke: input rate of {workers} loader workers on {len(paths)} shards, {sizes.rows[0]}x{sizes.rows[1]}")
    rate = loader_rate(paths, workers=workers, crop=sizes.train, batch=sizes.batch, epochs=2,
                       pin_memory=device.type == "cuda")  # as the student's loader runs there
    need = sizes.batch / (student_ms / 1e3)
    out = {"loader_workers": workers, "shards": len(paths), "rows": list(sizes.rows), "crop": list(sizes.train),
           "student_precision": paper.precision, "student_ms": student_ms,
           "samples_per_s": rate["samples_per_s"], "step_needs_samples_per_s": need,
           "decodes_per_shard_per_epoch": rate["decodes_per_shard_per_epoch"],
           "keeps_up": rate["samples_per_s"] >= need, "wire_exact": _wire_exact(device)}
    out["ok"] = (out["keeps_up"] or device.type != "cuda") and out["wire_exact"]  # speed judged on a GPU only
    return out


def _wire_exact(device: torch.device) -> bool:
    """A batch of frames (x / 255, as the shard reader makes them), masks and float16-exact flows, sent as wire
    batches and widened on ``device``: bit for bit the batch."""
    g = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (2, 3, 64, 96), generator=g, dtype=torch.uint8).numpy()
    batch = {"img1": torch.from_numpy(pixels.astype(np.float32) / np.float32(255.0)),
             "conf_fw": (torch.rand(2, 1, 64, 96, generator=g) > 0.5).float(),
             "flow_fw": torch.randint(-512, 512, (2, 2, 64, 96), generator=g).float() / 64}
    back = from_wire(to_wire(batch), device)
    return all(torch.equal(back[k].cpu(), batch[k]) for k in batch)


def check_labeling(sizes: SmokeSizes, *, device: torch.device, workdir: Path) -> dict:
    """Pairs/s of one labelling actor's work on ``device`` (the ensemble of ``sizes.members``, pairs of
    ``sizes.label_size``, ``sizes.label_pairs`` a shard), after a first shard that warms the device up."""
    spec = synthetic_spec(n=sizes.label_pairs, size=sizes.label_size)
    cfg = demo_config(["train_data=" + json.dumps([spec]), f"model.width={sizes.width}",
                       f"labels.shard_size={sizes.label_pairs}", f"device={device.type}"])
    members = make_checkpoints(workdir / "teachers", teachers=sizes.members[0],
                               members_per_teacher=sizes.members[1], width=sizes.width)
    items = plan_shards(cfg.train_data, shard_size=sizes.label_pairs)[0]
    metadata = shard_metadata(cfg, members, checkpoint_fingerprint(members))
    labeller = ShardLabeller(to_dict(cfg), members)
    labeller.label(items, str(workdir / "labels" / "part-00000.parquet"), metadata)  # frames rendered, kernels chosen
    synchronize(device)
    t0 = time.perf_counter()
    stats = labeller.label(items, str(workdir / "labels" / "part-00001.parquet"), metadata)
    synchronize(device)
    wall = time.perf_counter() - t0
    return {"members": len(members), "size": list(sizes.label_size), "pairs": len(items),
            "pairs_per_batch": pairs_per_batch(device), "pairs_per_s": len(items) / wall,
            "label_s": stats["label_s"], "write_s": stats["write_s"], "ok": wall > 0 and stats["rows"] == len(items)}


def _small_teacher(sizes: SmokeSizes, device: torch.device, *sets: str):
    """A teacher config at ``sizes.small`` on ``device`` (the ddp and checkpoint sections' runs)."""
    spec = synthetic_spec(n=4, size=sizes.small)
    return demo_config(["train_data=" + json.dumps([spec]), f"model.width={sizes.small_width}",
                        f"teacher.crop=[{sizes.small[0]}, {sizes.small[1]}]", "teacher.batch_size=2",
                        f"device={device.type}", *sets])


def _group_all_true(flag: bool) -> bool:
    """True on every rank iff ``flag`` is on all of them: a MIN all-reduce over the process group."""
    on = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")
    value = torch.tensor([int(flag)], dtype=torch.int32, device=on)
    dist.all_reduce(value, op=dist.ReduceOp.MIN)
    return bool(value.item())


def check_ddp(sizes: SmokeSizes, *, device: torch.device, workdir: Path) -> dict:
    """A one-rank process group (NCCL on CUDA, gloo on CPU) and a teacher trained through ``train``'s replica path
    (DistributedDataParallel, the guard agreed by an all-reduce), against the same teacher alone: ms per step
    (after the first) and the weights' relative difference (0 on CPU; CUDA's backward need not be bitwise)."""
    backend = "nccl" if device.type == "cuda" else "gloo"
    workdir.mkdir(parents=True, exist_ok=True)
    dist.init_process_group(backend, init_method=f"file://{workdir / 'rendezvous'}", rank=0, world_size=1)
    try:
        index = torch.cuda.current_device() if device.type == "cuda" else None
        replicas = Replicas(rank=0, size=1, all_true=_group_all_true,
                            wrap=lambda m: DistributedDataParallel(m, device_ids=None if index is None else [index]))
        cfg = _small_teacher(sizes, device, f"teacher.steps={sizes.ddp_steps}", f"teacher.ckpt_every={sizes.ddp_steps}")
        alone = train_teacher(cfg, 0, str(workdir / "alone"))
        ranked = train_teacher(cfg, 0, str(workdir / "ddp"), replicas=replicas)
        reduced = _group_all_true(True) and not _group_all_true(False)
    finally:
        dist.destroy_process_group()
    per_step = lambda r: r.loop_s / max(1, r.step - 1) * 1e3  # noqa: E731
    diff = _weights_rel_diff(alone.checkpoints[-1], ranked.checkpoints[-1])
    tolerance = 0.0 if device.type == "cpu" else 1e-3
    return {"backend": backend, "world_size": 1, "steps": ranked.step, "alone_ms": per_step(alone),
            "ddp_ms": per_step(ranked), "ddp_vs_alone": per_step(ranked) / max(1e-9, per_step(alone)),
            "weights_rel_diff": diff, "tolerance": tolerance, "all_reduce_ok": reduced,
            "ok": ranked.finished and reduced and diff <= tolerance}


def _optimizer_devices(optimizer: torch.optim.Optimizer) -> set[str]:
    return {v.device.type for s in optimizer.state.values() for v in s.values() if torch.is_tensor(v) and v.dim()}


def check_checkpoint(sizes: SmokeSizes, *, device: torch.device, workdir: Path) -> dict:
    """A teacher trained on ``device`` into checkpoints twice in one go and once stopped after 2 steps and resumed
    (2 + 2 against 4): the resume must give the same checkpoints, and weights bitwise those of the uninterrupted run
    when two uninterrupted runs agree bitwise (else within the two runs' own spread); its last checkpoint loaded on
    CPU (optimiser state on CPU) and back on ``device`` (state there)."""
    cfg = _small_teacher(sizes, device, "teacher.steps=4", "teacher.ckpt_every=2")
    whole = train_teacher(cfg, 0, str(workdir / "whole"))
    again = train_teacher(cfg, 0, str(workdir / "again"))
    train_teacher(cfg, 0, str(workdir / "split"), stop_after=2)
    split = train_teacher(cfg, 0, str(workdir / "split"))
    names = lambda r: [Path(p).name for p in r.checkpoints]  # noqa: E731
    state = ckpt.load_checkpoint(whole.checkpoints[-1])
    devices = {}
    for where in ("cpu", device.type):
        model = build_stage_model(cfg).to(where)
        optimizer = make_optimizer(model, cfg.teacher.optim)
        ckpt.apply_checkpoint(state, model=model, optimizer=optimizer, restore_rng=False)
        devices[where] = sorted(_optimizer_devices(optimizer))
    rerun = _weights_rel_diff(whole.checkpoints[-1], again.checkpoints[-1])
    resume = _weights_rel_diff(whole.checkpoints[-1], split.checkpoints[-1])
    same = names(whole) == names(split) and split.resumed_from == 2
    within = resume == 0 or (rerun > 0 and resume <= max(10 * rerun, 1e-4))
    return {"optimizer_state_on": devices, "same_checkpoints": same, "rerun_weights_rel_diff": rerun,
            "resume_weights_rel_diff": resume, "resume_bitwise": resume == 0, "device_deterministic": rerun == 0,
            "ok": devices == {"cpu": ["cpu"], device.type: [device.type]} and same and within}


def _loss_curve(out_dir: Path) -> list[tuple[int, float]]:
    """(step, loss) of each line of a stage's metrics.jsonl."""
    lines = (json.loads(line) for line in (out_dir / METRICS_FILE).read_text().splitlines() if line.strip())
    return [(int(r["step"]), float(r["loss"])) for r in lines if r.get("loss") is not None]


def check_trajectory(sizes: SmokeSizes, *, device: torch.device, workdir: Path) -> dict:
    """``sizes.trajectory_steps`` teacher steps from the same init and data in fp32 and in bf16 (the paper preset's
    precision), through ``train`` itself: both loss curves (a line every ``trajectory_every`` steps), their
    largest relative gap, and the bf16 end (mean of the last quarter) against fp32's: at most TRAJECTORY_RTOL
    above it."""
    n, (h, w), b = sizes.trajectory_steps, sizes.trajectory_size, sizes.trajectory_batch
    spec = synthetic_spec(n=max(8, 2 * b), size=(h, w))
    curves = {}
    for precision in ("fp32", "bf16"):
        cfg = demo_config(["train_data=" + json.dumps([spec]), f"model.width={sizes.width}", f"teacher.crop=[{h}, {w}]",
                           f"teacher.batch_size={b}", f"teacher.steps={n}", f"teacher.ckpt_every={n}",
                           f"teacher.log_every={sizes.trajectory_every}", f"teacher.precision={precision}",
                           # 7 loader workers on a GPU (num_cpus − 1): the synthetic frames must not starve the step
                           "teacher.num_cpus=8", f"device={device.type}"])
        result = train_teacher(cfg, 0, str(workdir / precision))
        curves[precision] = {"curve": _loss_curve(workdir / precision), "skipped_steps": result.skipped_steps,
                             "ms_per_step": result.loop_s / max(1, n - 1) * 1e3}
    fp32 = dict(curves["fp32"]["curve"])
    bf16 = dict(curves["bf16"]["curve"])
    common = sorted(set(fp32) & set(bf16))
    tail = common[-max(1, len(common) // 4):]
    end = {p: float(np.mean([c[s] for s in tail])) for p, c in (("fp32", fp32), ("bf16", bf16))}
    gap = max(abs(bf16[s] - fp32[s]) / max(abs(fp32[s]), 1e-12) for s in common)
    finite = all(np.isfinite(v) for c in (fp32, bf16) for v in c.values())
    return {"steps": n, "size": [h, w], "batch": b, "fp32": curves["fp32"], "bf16": curves["bf16"],
            "max_rel_gap": gap, "end_fp32": end["fp32"], "end_bf16": end["bf16"],
            "end_bf16_vs_fp32": end["bf16"] / max(end["fp32"], 1e-12), "tolerance": TRAJECTORY_RTOL,
            "ok": finite and len(common) >= 2 and curves["bf16"]["skipped_steps"] == 0
                  and end["bf16"] <= (1 + TRAJECTORY_RTOL) * end["fp32"]}


def run_gpu_smoke(*, device: torch.device, workdir: Path, sizes: SmokeSizes = SmokeSizes(),
                  budget_s: float = BUDGET_S) -> dict:
    """Every section without Ray on ``device``, in order, within ``budget_s``: {section: figures} with
    ``bench_s`` and ``cap_s`` per section. A section that raises reports its error (``ok`` false) and the others
    still run; one whose cap no longer fits the budget is skipped (``ok`` false: the check is incomplete)."""
    caps = section_caps(sizes)
    out: dict = {}

    def student_ms() -> float:
        steps = out.get("steps", {})
        if "student_bf16" not in steps:
            raise RuntimeError("input_rate needs the bf16 student step of the steps section, which did not run")
        return steps["student_bf16"]["ms"]

    sections = {
        "parity": lambda cap: check_parity(sizes, device=device),
        "steps": lambda cap: check_steps(sizes, device=device, cap_s=cap),
        "dispatch": lambda cap: check_dispatch(sizes, device=device, cap_s=cap),
        "inference": lambda cap: check_inference(sizes, device=device, cap_s=cap),
        "input_rate": lambda cap: check_input_rate(sizes, device=device, workdir=workdir / "input",
                                                   student_ms=student_ms()),
        "labeling": lambda cap: check_labeling(sizes, device=device, workdir=workdir / "labeling"),
        "ddp": lambda cap: check_ddp(sizes, device=device, workdir=workdir / "ddp"),
        "checkpoint": lambda cap: check_checkpoint(sizes, device=device, workdir=workdir / "checkpoint"),
        "trajectory": lambda cap: check_trajectory(sizes, device=device, workdir=workdir / "trajectory"),
    }
    t_start = time.perf_counter()
    for name, fn in sections.items():
        cap, left = caps[name], budget_s - (time.perf_counter() - t_start)
        if cap > left:
            out[name] = {"skipped": f"its cap of {cap:.0f} s no longer fits the {budget_s:.0f} s budget "
                                    f"({left:.0f} s left)", "cap_s": cap, "ok": False}
            continue
        log(f"gpu-smoke: {name} (cap {cap:.0f} s)")
        (workdir / name).mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        try:
            result = fn(cap)
        except Exception as err:  # noqa: BLE001 - one section's failure is reported; the others still run
            result = {"error": f"{type(err).__name__}: {err}", "ok": False}
        spent = time.perf_counter() - t0
        out[name] = dict(result, bench_s=spent, cap_s=cap, over_cap=spent > cap)
        _free(device)
    return out


def smoke_ok(report: dict) -> bool:
    """Every check that judges itself (``ok``) passed."""
    def walk(value) -> list[bool]:
        if isinstance(value, dict):
            return ([bool(value["ok"])] if "ok" in value else []) + [x for v in value.values() for x in walk(v)]
        return []

    return all(walk(report))


def ray_sections_skipped() -> dict:
    """The Ray sections of ``distillflow bench --gpu-smoke``, each skipped here with the reason."""
    reason = "this command runs without Ray; `distillflow bench --gpu-smoke` runs it"
    try:
        missing = importlib.util.find_spec("ray") is None
    except ImportError:  # a finder that refuses Ray (the test of this module) answers so
        missing = True
    if missing:
        reason = "Ray is not installed here; " + reason + " where Ray is"
    return {"ray_placement": {"skipped": reason}, "tiny_pipeline": {"skipped": reason}}


def smoke_report(*, dry: bool, budget_s: float = BUDGET_S, listed_gpus: int | None = None) -> dict:
    """The whole report: the GPU visibility check, then every section (on CUDA, or with ``dry`` at tiny sizes on
    the CPU); {"skipped": reason} where there is no CUDA and no GPU is listed."""
    t_start = time.perf_counter()
    visibility = gpu_visibility(listed=listed_gpus)
    if not visibility["ok"]:
        return {"gpu_visibility": visibility, "error": visibility["error"], "ok": False}
    if not dry and (reason := skip_reason()) is not None:
        return {"gpu_visibility": visibility, "skipped": reason, "ok": True}
    device = torch.device("cpu") if dry else torch.device("cuda")
    sizes = TINY if dry else SmokeSizes()
    report = dict(device_info(device), dry=dry, budget_s=budget_s, sizes=dataclasses.asdict(sizes),
                  gpu_visibility=visibility)
    with tempfile.TemporaryDirectory(prefix="distillflow-gpu-smoke-") as tmp:
        report["checks"] = run_gpu_smoke(device=device, workdir=Path(tmp), sizes=sizes, budget_s=budget_s)
    report["checks"].update(ray_sections_skipped())
    report["ok"] = smoke_ok(report["checks"])
    report["wall_s"] = time.perf_counter() - t_start
    return report


def main(argv: list[str] | None = None) -> int:
    """``python -m distillflow.benchmarks.gpu_smoke [--json] [--dry] [--out FILE]``; 0 when every check passed."""
    parser = argparse.ArgumentParser(prog="python -m distillflow.benchmarks.gpu_smoke",
                                     description="DistillFlow's GPU check without Ray: one JSON report on stdout.")
    parser.add_argument("--json", action="store_true", help="one line of JSON (default: indented)")
    parser.add_argument("--dry", action="store_true", help="every section at tiny sizes on the CPU (gloo)")
    parser.add_argument("--budget-s", type=float, default=BUDGET_S, help="the whole run's time budget in seconds")
    parser.add_argument("--out", type=Path, help="also write the JSON to this file")
    args = parser.parse_args(argv)
    report = smoke_report(dry=args.dry, budget_s=args.budget_s)
    text = json.dumps(report, indent=None if args.json else 2, default=str)
    if args.out is not None:
        atomic_write_text(args.out, text + "\n")
    sys.stdout.write(text + "\n")
    sys.stdout.flush()
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
