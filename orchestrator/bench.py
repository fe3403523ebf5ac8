"""``distillflow bench [--json] [--quick] [--gpu-smoke]``: the performance benchmarks (the `benchmarks` package) and
the Ray one; ``--gpu-smoke`` instead runs the GPU smoke checks (benchmarks.gpu_smoke, plus Ray placement and the
tiny pipeline on the GPU), skipped with the reason where there is no CUDA, failed where ``nvidia-smi`` lists GPUs
torch cannot see. Where Ray is not installed, ``python -m distillflow.benchmarks.gpu_smoke`` runs the same checks
without the two Ray ones (docs/gpu.md).

The Ray benchmark compares, in interleaved rounds, two short teacher runs (a) one after the other in one fresh
process with 2 torch threads, (b) as two ``TeacherActor``s in parallel with 1 CPU each, and (c) as two bare
subprocesses in parallel with 1 thread each (every variant starts cold, as a real run does):
``parallel_speedup`` = a / b and ``overhead_vs_processes`` = b / c − 1 (medians of per-round ratios).

The data-parallel benchmark (``ddp``) trains one teacher on the same global batch, in interleaved rounds, as one
``TeacherActor`` and as a Ray Train job of 2 workers, every worker with the same resources (1 GPU each when there
are 2, else 1 CPU: two NCCL ranks never share a GPU): ``step_ratio`` = a 2-worker global step's time / a 1-worker step's (benchmarks.ddp).
Output: an aligned table, or with ``--json`` exactly one JSON object on stdout (progress on stderr).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator

import ray
import torch

from .. import benchmarks as bm
from ..tasks.config import to_dict
from . import actors, ddp


@contextlib.contextmanager
def stdout_to_stderr() -> Iterator[object]:
    """Send everything written to stdout (Python, C code, child processes, Ray's log forwarding) to stderr;
    yields a text stream on the real stdout."""
    sys.stdout.flush()
    saved = os.dup(1)
    real = os.fdopen(os.dup(saved), "w", encoding="utf-8")
    old_stdout = sys.stdout
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    try:
        yield real
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved, 1)
        os.close(saved)
        sys.stdout = old_stdout
        real.close()


def run_teachers_ray(cfg_dict: dict, out_dirs: list[str], *, num_gpus: float) -> float:
    """Seconds from creating one TeacherActor (1 CPU) per output folder to all their ``train`` results."""
    t0 = time.perf_counter()
    running = [actors.TeacherActor.options(num_cpus=1, num_gpus=num_gpus).remote(cfg_dict, i, out)
               for i, out in enumerate(out_dirs)]
    try:
        ray.get([a.train.remote() for a in running])
        return time.perf_counter() - t0
    finally:
        actors.kill(running)
        _wait_for_cpus(len(out_dirs))


def _wait_for_cpus(n: int, *, timeout: float = 30.0) -> None:
    """Block until ``n`` CPUs are free again (killed actors release theirs asynchronously)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if ray.available_resources().get("CPU", 0.0) >= n:
            return
        time.sleep(0.1)


def bench_ray(settings: bm.BenchSettings, *, workdir: Path, num_gpus: float) -> dict:
    """Interleaved rounds of sequential (2 threads) / Ray actors (1 CPU each) / bare processes (1 thread each)."""
    cfg = bm.ray_teacher_config(settings)
    cfg_dict = to_dict(cfg)
    counter = iter(range(10**6))

    def fresh_dirs() -> list[str]:
        k = next(counter)
        return [str(workdir / f"round{k}" / f"t{i}") for i in range(2)]

    cases = {
        "sequential": lambda: bm.run_teachers_sequential(cfg, fresh_dirs(), threads=2),
        "ray": lambda: run_teachers_ray(cfg_dict, fresh_dirs(), num_gpus=num_gpus),
        "processes": lambda: bm.run_teachers_parallel(cfg, fresh_dirs(), threads=1),
    }
    bm.log(f"ray: 2 teachers × {settings.teacher_steps} steps, {settings.ray_repeats} rounds")
    times = bm.interleave(cases, repeats=settings.ray_repeats, device=torch.device("cpu"), warmup=0)
    return {
        "teacher_steps": settings.teacher_steps, "workers": 2,
        "sequential_s": bm.median(times["sequential"]), "ray_s": bm.median(times["ray"]),
        "processes_s": bm.median(times["processes"]),
        # speed-up = t(one after the other, 2 threads) / t(two actors, 1 CPU each)
        "parallel_speedup": bm.paired_ratio(times["sequential"], times["ray"]),
        # overhead = t(two actors) / t(two bare processes) − 1
        "overhead_vs_processes": bm.paired_ratio(times["ray"], times["processes"]) - 1.0,
        "process_speedup": bm.paired_ratio(times["sequential"], times["processes"]),
    }


@contextlib.contextmanager
def _ray_for_benchmarks(device: torch.device) -> Iterator[float]:
    """The running Ray, or one local Ray started here for the Ray benchmarks (and stopped after them); yields the
    seconds its start took."""
    t0 = time.perf_counter()
    started = actors.init_ray(address=None, num_cpus=max(2, os.cpu_count() or 2),
                              num_gpus=torch.cuda.device_count() if device.type == "cuda" else None)
    try:
        yield time.perf_counter() - t0
    finally:
        if started:
            ray.shutdown()


def bench_driver(settings: bm.BenchSettings, *, workdir: Path) -> dict:
    """The planning figures (benchmarks.driver) and ``rerun_s``: the labelling stage rerun on a finished run of
    ``driver_rerun_pairs`` pairs, after a first rerun that checked every shard in full (as an older manifest asks)."""
    from . import driver
    from .progress import ProgressBoard
    from .rundir import RunDirectory

    out = bm.bench_plan(settings, workdir=workdir / "plan")
    cfg, members = bm.finished_labels(settings, workdir=workdir / "rerun")
    run = RunDirectory.open(str(workdir / "rerun" / "run"), cfg)
    board = ProgressBoard(enabled=False)
    bm.log(f"driver: rerun of a finished labelling run of {settings.driver_rerun_pairs} pairs")
    times, infos = [], []
    for _ in range(2):
        t0 = time.perf_counter()
        infos.append(driver.label_with(cfg, run, board, members=members, folder=run.path("labels"), desc="labels"))
        times.append(time.perf_counter() - t0)
    if any(info["computed"] for info in infos) or infos[1]["verified_in_full"] or not infos[1]["plan_reused"]:
        raise RuntimeError(f"the rerun of a finished labelling run did work it should not: {infos}")
    return dict(out, rerun_pairs=settings.driver_rerun_pairs, rerun_shards=infos[1]["shards"],
                rerun_full_check_s=times[0], rerun_s=times[1])


def _train_one_teacher(cfg, out_dir: str) -> dict:
    """The TrainResult (a dict) of teacher 0 trained in its stage's actor or Ray Train job (freed afterwards)."""
    actor = ddp.teacher_actor(cfg, 0, out_dir, None)
    try:
        return ray.get(actor.train.remote())
    finally:
        actors.kill([actor])
        _wait_for_cpus(int(cfg.teacher.num_cpus * cfg.teacher.workers))


def ddp_gpus_per_worker(gpus: int) -> float:
    """The GPUs of each worker in the ddp benchmark: 1 when there are 2 GPUs or more, else 0 (both variants on 1 CPU
    each, gloo): NCCL needs a whole GPU per rank (ddp.ddp_backend), so 2 ranks never share one."""
    return 1.0 if gpus >= 2 else 0.0


def bench_ddp(settings: bm.BenchSettings, *, workdir: Path, device: torch.device) -> dict:
    """Interleaved rounds of one teacher on 1 worker (an actor) and on 2 Ray Train workers, same resources each."""
    gpus = torch.cuda.device_count() if device.type == "cuda" else 0
    per_gpu = ddp_gpus_per_worker(gpus)
    configs = {n: bm.ddp_config(settings, workers=n, num_cpus=1.0, num_gpus=per_gpu) for n in (1, 2)}
    times: dict[int, list[float]] = {1: [], 2: []}
    bm.log(f"ddp: 1 teacher × {settings.ddp_steps} steps of batch {settings.ddp_batch} on 1 and 2 workers, "
           f"{settings.ddp_repeats} rounds")
    for r in range(settings.ddp_repeats):
        for n in ((1, 2) if r % 2 == 0 else (2, 1)):
            result = _train_one_teacher(configs[n], str(workdir / f"round{r}" / f"w{n}"))
            times[n].append(bm.step_seconds(result))
    return dict(bm.ddp_figures(times[1], times[2]), steps=settings.ddp_steps, global_batch=settings.ddp_batch,
                per_worker="1 GPU" if per_gpu else ("1 CPU" if gpus == 0 else
                                                    f"1 CPU ({gpus} GPU: two NCCL ranks cannot share one)"))


def run_benchmarks(*, quick: bool) -> dict:
    """Every benchmark; the report as one JSON-able dict (``bench_s`` in each section: its own run time)."""
    from ..tasks.runtime import choose_device

    t_start = time.perf_counter()
    device = choose_device("auto")
    settings = bm.bench_settings(quick=quick, device=device)
    report = dict(bm.device_info(device), quick=quick)
    results: dict[str, dict] = {}

    def section(name: str, fn) -> object:
        t0 = time.perf_counter()
        value = fn()
        out = value[0] if isinstance(value, tuple) else value
        results[name] = dict(out, bench_s=time.perf_counter() - t0)
        return value

    with tempfile.TemporaryDirectory(prefix="distillflow-bench-") as tmp:
        work = Path(tmp)
        section("train_step", lambda: bm.bench_train_step(settings, device=device))
        section("inference", lambda: bm.bench_inference(settings, device=device))
        section("cost_volume", lambda: bm.bench_cost_volume(settings, device=device))
        _, labelled = section("labeling", lambda: bm.bench_labeling(settings, device=device,
                                                                     workdir=work / "labeling"))
        section("driver", lambda: bench_driver(settings, workdir=work / "driver"))
        section("student_input", lambda: bm.bench_student_input(
            settings, shards=labelled["shards"], sha256=labelled["sha256"], init_checkpoint=labelled["members"][0],
            label_config=labelled["config"], workdir=work, device=device))
        section("teacher_input", lambda: bm.bench_teacher_input(settings, label_config=labelled["config"],
                                                                 workdir=work))
        section("scale", lambda: bm.bench_scale(settings, device=device, workdir=work / "scale"))
        # the two on Ray share one and come last: nothing of this process's own work runs beside what a Ray leaves
        # behind after ray.shutdown (its threads; Ray Train's detached helpers)
        with _ray_for_benchmarks(device) as ray_init_s:
            section("ray", lambda: dict(bench_ray(settings, workdir=work / "ray",
                                                  num_gpus=0.5 if device.type == "cuda" else 0.0),
                                        ray_init_s=ray_init_s))
            section("ddp", lambda: bench_ddp(settings, workdir=work / "ddp", device=device))
    report["benchmarks"] = {name: bm.attach_targets(name, results[name]) for name in bm.SECTIONS}
    report["targets"] = bm.target_summary(report["benchmarks"])
    report["wall_s"] = time.perf_counter() - t_start
    return report


def gpu_placement(*, gpus: float = 0.5) -> dict:
    """Two tasks asking for ``gpus`` each and one asking for none, at once: each GPU task sees one device id and
    runs on it; the CPU task sees none, stays on CPU and never starts CUDA."""
    shared = [actors.placement_task.options(num_cpus=0.5, num_gpus=gpus).remote() for _ in range(2)]
    cpu = actors.placement_task.options(num_cpus=0.5, num_gpus=0).remote()
    out = {"gpu_tasks": ray.get(shared), "cpu_task": ray.get(cpu)}
    out["ok"] = (all(len(p["gpu_ids"]) == 1 and p["device"].startswith("cuda") for p in out["gpu_tasks"])
                 and out["cpu_task"]["device"] == "cpu" and not out["cpu_task"]["gpu_ids"]
                 and not out["cpu_task"]["cuda_initialized"])
    return out


def gpu_tiny_pipeline(workdir: Path) -> dict:
    """``distillflow run --preset tiny`` with every stage on the GPU (teachers 0.5 each, labels 0.5, student 1), as
    the command a user runs: a process of its own (its own Ray), its output passed through."""
    run_dir = workdir / "tiny"
    sets = ["teacher.num_gpus=0.5", "labels.num_gpus=0.5", "student.num_gpus=1"]
    t0 = time.perf_counter()
    code = subprocess.run([sys.executable, "-m", "distillflow", "run", "--preset", "tiny", "--run-dir", str(run_dir),
                           "--no-progress", *[a for s in sets for a in ("--set", s)]], check=False).returncode
    out = {"exit_code": code, "wall_s": time.perf_counter() - t0}
    if code == 0:
        report = json.loads((run_dir / "report.json").read_text())
        out["epe_all"] = {r["model"]: r["mean"].get("epe_all") for r in report["results"]}
    out["ok"] = code == 0
    return out


def run_gpu_smoke(*, listed_gpus: int | None = None) -> dict:
    """``distillflow bench --gpu-smoke``: the sections of benchmarks.gpu_smoke, then Ray placement with fractional
    GPUs and the tiny pipeline on the GPU; not ok (exit 1) when ``nvidia-smi -L`` lists GPUs torch cannot see;
    {"skipped": reason} on a machine without CUDA or GPUs."""
    from ..benchmarks import gpu_smoke

    visibility = gpu_smoke.gpu_visibility(listed=listed_gpus)
    if not visibility["ok"]:
        return {"gpu_visibility": visibility, "error": visibility["error"], "ok": False}
    reason = gpu_smoke.skip_reason()
    if reason is not None:
        return {"gpu_visibility": visibility, "skipped": reason, "ok": True}
    t_start = time.perf_counter()
    device = torch.device("cuda")
    report = dict(bm.device_info(device), gpu_smoke=True, gpu_visibility=visibility)
    with tempfile.TemporaryDirectory(prefix="distillflow-gpu-smoke-") as tmp:
        work = Path(tmp)
        checks = gpu_smoke.run_gpu_smoke(device=device, workdir=work)
        started = actors.init_ray(address=None, num_cpus=max(2, os.cpu_count() or 2), num_gpus=None)
        try:
            for name, fn in (("ray_placement", gpu_placement), ("tiny_pipeline", lambda: gpu_tiny_pipeline(work))):
                bm.log(f"gpu-smoke: {name}")
                t0 = time.perf_counter()
                checks[name] = dict(fn(), bench_s=time.perf_counter() - t0)
        finally:
            if started:
                ray.shutdown()
    report["checks"] = checks
    report["ok"] = gpu_smoke.smoke_ok(checks)
    report["wall_s"] = time.perf_counter() - t_start
    return report


def main(args: argparse.Namespace) -> int:
    """Entry of ``distillflow bench``."""
    quick = bool(getattr(args, "quick", False))
    if getattr(args, "gpu_smoke", False):
        with stdout_to_stderr() as real_stdout:
            report = run_gpu_smoke()
            real_stdout.write(json.dumps(report, indent=None if getattr(args, "json", False) else 2) + "\n")
        return 0 if report["ok"] else 1
    with stdout_to_stderr() as real_stdout:
        report = run_benchmarks(quick=quick)
        text = json.dumps(report, indent=None if getattr(args, "json", False) else 2) \
            if getattr(args, "json", False) else bm.format_table(report)
        real_stdout.write(text + "\n")
    return 0
