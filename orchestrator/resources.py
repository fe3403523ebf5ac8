"""Resource pre-flight: before any work starts, every stage the command will run must fit on one node of the Ray
cluster, or the command stops with a ConfigError naming the stage, what it asked for and what exists (a Ray request
that fits no node would otherwise wait forever: Ray only logs it). On a cluster that autoscales
(``ray.resource_wait_s`` > 0) a stage that fits no node yet is waited for, with a message, up to that timeout."""

from __future__ import annotations

import sys
import time
from typing import Callable

import ray

from distillflow.tasks.config import Config
from distillflow.tasks.errors import ConfigError

#: how often the nodes are looked at again while waiting for an autoscaling cluster
POLL_S = 1.0


def stage_requests(cfg: Config, command: str) -> dict[str, tuple[str, dict[str, float]]]:
    """{stage: (config section, {'CPU': c, 'GPU': g})} of each actor or task the command starts (one of each)."""
    def ask(section: str) -> tuple[str, dict[str, float]]:
        stage = getattr(cfg, section)
        return section, {"CPU": float(stage.num_cpus), "GPU": float(stage.num_gpus)}

    finetune = cfg.finetune.enabled
    plan = {
        "run": ["teachers", "labels", "student"] + (["finetune"] if finetune else []) + ["eval"],
        "teachers": ["teachers"], "label": ["labels"], "student": ["labels", "student"],
        "finetune": ["finetune"] + (["labels"] if cfg.finetune.semi_supervised else []),
        "ablate": ["teachers", "labels", "student", "eval"],
    }.get(command, [])
    sections = {"teachers": "teacher", "labels": "labels", "student": "student", "finetune": "finetune"}
    out = {name: ask(sections[name]) for name in plan if name != "eval"}
    if "eval" in plan:
        out["eval"] = ("teacher/student", eval_resources(cfg))
    return out


def eval_resources(cfg: Config) -> dict[str, float]:
    """The evaluation task's resources: those of the largest model stage it evaluates (teachers, student,
    fine-tuned model)."""
    stages = [cfg.teacher, cfg.student] + ([cfg.finetune] if cfg.finetune.enabled else [])
    return {"CPU": max(float(s.num_cpus) for s in stages), "GPU": max(float(s.num_gpus) for s in stages)}


def _nodes() -> list[dict[str, float]]:
    """The resources of every alive node."""
    return [dict(n.get("Resources", {})) for n in ray.nodes() if n.get("Alive")]


def gpu_workers_reusable(cfg: Config) -> bool:
    """True when a worker that ran on a GPU may run the next GPU task too: no alive node has more than one GPU (a
    worker then always gets the same one) and the cluster does not autoscale (no node with more may join)."""
    return cfg.ray.resource_wait_s == 0 and all(n.get("GPU", 0.0) <= 1 for n in _nodes())


def _fits(ask: dict[str, float], node: dict[str, float]) -> bool:
    return all(node.get(k, 0.0) + 1e-9 >= v for k, v in ask.items() if v > 0)


def _describe(nodes: list[dict[str, float]]) -> str:
    """'2 nodes: the largest has 8 CPU and 1 GPU (in all 16 CPU, 2 GPU)'."""
    if not nodes:
        return "no alive node"
    big = max(nodes, key=lambda n: (n.get("GPU", 0.0), n.get("CPU", 0.0)))
    total = {k: sum(n.get(k, 0.0) for n in nodes) for k in ("CPU", "GPU")}
    fmt = lambda r: f"{r.get('CPU', 0.0):g} CPU and {r.get('GPU', 0.0):g} GPU"  # noqa: E731
    if len(nodes) == 1:
        return f"1 node with {fmt(big)}"
    return f"{len(nodes)} nodes: the largest has {fmt(big)} (in all {fmt(total)})"


def _misfits(requests: dict, nodes: list[dict[str, float]]) -> dict:
    return {name: req for name, req in requests.items() if not any(_fits(req[1], n) for n in nodes)}


def _message(cfg: Config, misfits: dict, nodes: list[dict[str, float]], *, waited_s: float) -> str:
    lines = []
    for name, (section, ask) in misfits.items():
        keys = (f"{section}.num_cpus = {ask['CPU']:g}, {section}.num_gpus = {ask['GPU']:g}" if "/" not in section
                else f"the largest of teacher/student/finetune num_cpus = {ask['CPU']:g}, num_gpus = {ask['GPU']:g}")
        lines.append(f"stage {name} asks for {ask['CPU']:g} CPU and {ask['GPU']:g} GPU per actor or task ({keys})")
    waited = f" after waiting {waited_s:.0f} s (ray.resource_wait_s)" if waited_s else ""
    hint = ("Lower those values, or run where the resources exist: a local Ray detects the machine's GPUs unless "
            "ray.num_gpus is set")
    if cfg.ray.address is None and cfg.ray.num_gpus is not None:
        hint += f" (this config sets ray.num_gpus = {cfg.ray.num_gpus})"
    hint += "; on a cluster that autoscales, set ray.resource_wait_s to wait for the nodes."
    return "; ".join(lines) + f", but the Ray cluster has {_describe(nodes)}{waited}, so Ray would wait forever. " \
        + hint


def _request_scale_up(misfits: dict) -> None:
    """Ask an autoscaler (if the cluster has one) for one bundle per missing stage (none: withdraw the request);
    harmless without one."""
    try:
        from ray.autoscaler.sdk import request_resources

        request_resources(bundles=[{k: v for k, v in ask.items() if v > 0} for _, ask in misfits.values()])
    except Exception:  # no autoscaler API / not permitted: waiting still works if nodes join
        pass


def check_cluster_resources(cfg: Config, command: str, *, wait_s: float | None = None,
                            log: Callable[[str], None] | None = None) -> None:
    """Raise ConfigError unless every stage ``command`` runs fits on one alive node (after waiting up to ``wait_s``,
    default ``cfg.ray.resource_wait_s``, for an autoscaling cluster to add nodes). Also refuses ``device = cuda`` for
    a stage that asks for no GPU (Ray gives it none; it runs on CPU)."""
    requests = stage_requests(cfg, command)
    if cfg.device.startswith("cuda"):
        cpu_only = [f"{name} ({section}.num_gpus = 0)" for name, (section, ask) in requests.items()
                    if ask["GPU"] == 0]
        if cpu_only:
            raise ConfigError(f"device = {cfg.device!r} but stage(s) {', '.join(cpu_only)} ask Ray for no GPU, and a "
                              f"stage uses exactly the devices Ray gives it; set their num_gpus (e.g. "
                              f"--set labels.num_gpus=0.5) or use device=auto")
    wait_s = cfg.ray.resource_wait_s if wait_s is None else wait_s
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    t0 = time.monotonic()
    misfits = _misfits(requests, _nodes())
    if misfits and wait_s > 0:
        asks = ", ".join(f"{name}: {ask['CPU']:g} CPU + {ask['GPU']:g} GPU" for name, (_, ask) in misfits.items())
        log(f"waiting up to {wait_s:g} s (ray.resource_wait_s) for the cluster to add a node for {asks}")
        _request_scale_up(misfits)
        try:
            while misfits and time.monotonic() - t0 < wait_s:
                time.sleep(min(POLL_S, max(0.0, wait_s - (time.monotonic() - t0))))
                misfits = _misfits(requests, _nodes())
        finally:
            _request_scale_up({})  # withdraw the standing request: the stages' own actors ask from here on
    if misfits:
        raise ConfigError(_message(cfg, misfits, _nodes(), waited_s=time.monotonic() - t0 if wait_s > 0 else 0.0))
