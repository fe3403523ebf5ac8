"""One training loop for every stage of the paper: teacher, student (variant 1 / 2), supervised fine-tuning.

A stage is an :class:`Objective` — how to build the batch of a step and what loss it gives — run by :func:`train`,
which owns the optimiser, schedule, NaN/Inf guard, checkpoints and resume. The data position is the step
(see :mod:`tasks.data.batching`), so resuming from any checkpoint continues bitwise as if never stopped (CPU, same seed and
thread count).
"""

from __future__ import annotations

import functools
import json
import math
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
import torch
import torch.nn.functional as F

from ...models import build_model
from ..config import Config, OptimConfig, StageConfig
from ..data.batching import DeviceFeed, batch_loader, default_loader_workers
from ..errors import CheckpointError, NumericalError
from ..io import checkpoint as ckpt
from ..io.io_atomic import is_temp_name
from ..io.modelfile import DEFAULT_LEVELS, MODEL_FILE, model_record, network_options, save_model_file
from ..io.storage import RunFS, StorageNotFoundError, split_location
from ..runtime import AutocastForward, autocast_dtype, cpu_name
from .curves import CurveOptions, StageCurves
from .schedule import make_scheduler, member_steps, warmup_steps

# ---------------------------------------------------------------------------------------------------------------
# Optimiser (the learning-rate schedules are in tasks/training/schedule.py)

def make_optimizer(model: torch.nn.Module, optim: OptimConfig) -> torch.optim.Optimizer:
    """Adam, lr 1e-4 by default (paper); fused on CUDA (one kernel a step, and it can skip a non-finite update on
    the device: the deferred guard of :func:`train`), torch's default implementation on CPU."""
    params = list(model.parameters())
    fused = bool(params) and all(p.is_cuda for p in params)
    return torch.optim.Adam(params, lr=optim.lr, weight_decay=optim.weight_decay, fused=fused or None)


# ---------------------------------------------------------------------------------------------------------------
# Objectives

class Objective(Protocol):
    """What a stage trains on and for. It may also have ``step_group(step, *, slots=None)``, the shard a step's
    batch reads: loader workers then own whole spans of steps of one shard (tasks.data.batching.SpanLoader)."""

    name: str
    input_norm: str

    def make_batch(self, step: int) -> dict[str, torch.Tensor]:
        """The batch of ``step`` (deterministic in the step)."""

    def loss(self, model: torch.nn.Module, batch: dict[str, torch.Tensor], step: int) -> tuple[torch.Tensor, dict]:
        """Scalar loss and a dict of scalar terms for the log (floats, or 0-d tensors read when logged)."""


@dataclass
class Progress:
    """One progress report of a running stage."""

    stage: str
    step: int
    steps: int
    loss: float
    eta_s: float
    terms: dict = field(default_factory=dict)
    done: bool = False


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    stage: str
    step: int
    steps: int
    finished: bool
    resumed_from: int | None
    checkpoints: list[str]
    #: the smoothed (EMA 0.9) loss at the end, as in the progress log and state.json
    last_loss: float | None
    wall_s: float
    data_wait_s: float
    skipped_steps: int
    #: seconds of the steps after this call's first (which carries one-off set-up: allocations, DDP's buckets), so
    #: loop_s / (steps run − 1) = one step's time
    loop_s: float = 0.0
    #: the part of data_wait_s spent on the first batch (filling the input pipeline)
    data_wait_first_s: float = 0.0


@dataclass
class Replicas:
    """This process's part in a data-parallel stage (default: it trains alone, as one actor).

    Step ``s`` trains on the global batch of ``batch_size`` samples that :mod:`tasks.data.batching` names for ``s``;
    replica ``rank`` of ``size`` builds only its equal share of it, slots ``rank·b/size … (rank+1)·b/size − 1``,
    each with the augmentation draws of its global slot, so any ``size`` sees the same data at every step. The
    orchestrator supplies ``wrap`` (the model as one replica whose backward averages gradients with the others',
    e.g. DDP) and ``all_true`` (True on every replica iff the flag is True on all of them), and may supply
    ``report``, called on every replica with its own metrics line at each line of the curves (Ray Train's report,
    a barrier every worker must reach; rank 0's line carries the validation). Only rank 0 writes the stage folder
    (checkpoints, ``state.json``, ``metrics.jsonl``); every replica reads it to resume.

    ``all_sum`` (a tensor's SUM all-reduce over the replicas, e.g. ``torch.distributed.all_reduce``) makes the
    loss the single-process loss of the global batch: the stages pass this object to the losses as their
    ``global_batch`` (tasks.method.losses.GlobalBatch), whose masked means then divide by the global ΣM, each
    replica's loss scaled so that the gradient average of ``wrap`` is the global gradient. Each replica's logged
    loss is then its share of the global loss times ``size`` (their mean is the global loss).
    """

    rank: int = 0
    size: int = 1
    wrap: Callable[[torch.nn.Module], torch.nn.Module] | None = None
    all_true: Callable[[bool], bool] | None = None
    report: Callable[[dict], None] | None = None
    all_sum: Callable[[torch.Tensor], torch.Tensor] | None = None

    def global_sum(self, value: torch.Tensor) -> torch.Tensor:
        """``value`` (detached) summed over every replica: itself when alone; every replica must call it."""
        if self.size == 1:
            return value
        if self.all_sum is None:
            raise ValueError(f"replica {self.rank} of {self.size} has no all_sum hook: a data-parallel loss needs the "
                             f"global ΣM of its masked means (give Replicas(all_sum=...), e.g. a SUM all-reduce)")
        return self.all_sum(value.detach())

    @property
    def writer(self) -> bool:
        """Whether this replica writes checkpoints and state (rank 0)."""
        return self.rank == 0

    def slots(self, batch_size: int) -> range:
        """The global batch slots this replica trains on."""
        if batch_size % self.size:
            raise ValueError(f"a global batch of {batch_size} cannot be split into {self.size} equal shares")
        share = batch_size // self.size
        return range(self.rank * share, (self.rank + 1) * share)


ALONE = Replicas()


def _params_finite(model: torch.nn.Module) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in model.parameters())


def _stage_fs(out_dir) -> RunFS:
    """The stage folder as a RunFS (a local path, or any URI of :mod:`tasks.io.storage`)."""
    return RunFS.open(out_dir)


def _write_state(fs, state: dict) -> None:
    fs.write_text_atomic("state.json", json.dumps(state, indent=2, sort_keys=True))


def _remove_temp_files(fs) -> None:
    """Delete the temp files of atomic writes a killed process left in a stage folder (one trainer owns a folder;
    readers never look at temp names, so this only frees the space)."""
    local = fs.local_path()
    if local is not None:
        for entry in Path(local).iterdir():
            if is_temp_name(entry.name) and entry.is_file():
                entry.unlink(missing_ok=True)
    # object stores have no temp names: their objects appear only once fully uploaded (tasks.io.storage)


def read_state(out_dir, *, warn: Callable[[str], None] | None = None) -> dict | None:
    """The stage's ``state.json`` (step, steps, finished, config_hash), or None when absent or unreadable (``warn``
    names a damaged one: the stage is then judged from its checkpoints alone)."""
    fs = _stage_fs(out_dir)
    try:
        state = json.loads(fs.read_text("state.json"))
    except StorageNotFoundError:
        return None
    except (OSError, ValueError) as err:
        state = err
    if isinstance(state, dict):
        return state
    if warn is not None:
        warn(f"{fs.join('state.json')} is damaged ({str(state)[:80] or type(state).__name__}); the stage is judged "
             f"from its checkpoints (it resumes from the newest valid one and is finished again)")
    return None


# ---------------------------------------------------------------------------------------------------------------
# The pieces of train(): resume, one step, its guard, the checkpoint

@dataclass
class ResumePoint:
    """Where a stage (re)starts: its first step, the checkpoint step it resumed from (None: a fresh start), the
    loss EMA and fp16 loss scale saved with that checkpoint, and the stage's checkpoints so far."""

    start: int
    resumed_from: int | None
    loss_ema: float | None
    grad_scaler: dict | None
    checkpoints: list[str]


def resume_stage(fs: RunFS, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler, extra: dict,
                 init_state: dict | None, warn: Callable[[str], None] | None) -> ResumePoint:
    """Load the newest valid checkpoint of the stage folder into ``model``, ``optimizer``, ``scheduler`` and the
    RNGs (a checkpoint of another config hash is a CheckpointError); without one, ``init_state`` or the seeded init."""
    found = ckpt.latest_valid_checkpoint(fs, warn=warn)
    checkpoints = [str(p) for _, p in ckpt.list_checkpoints(fs)]
    if found is None:
        if init_state is not None:
            model.load_state_dict(init_state)
        return ResumePoint(0, None, None, None, checkpoints)
    step0, path, state = found
    saved = state.get("extra", {})
    if saved.get("config_hash") is not None and extra.get("config_hash") is not None \
            and saved["config_hash"] != extra["config_hash"]:
        raise CheckpointError(
            f"checkpoint {path} was written with config hash {saved['config_hash']}, this run has "
            f"{extra['config_hash']}; use the config of that run, another run directory, or --force")
    ckpt.apply_checkpoint(state, model=model, optimizer=optimizer, scheduler=scheduler, restore_rng=True)
    # the loss EMA and the fp16 loss scale go on as if never stopped
    return ResumePoint(int(step0), int(step0), saved.get("loss_ema"), saved.get("grad_scaler"), checkpoints)


def defers_guard(optimizer: torch.optim.Optimizer, *, device: torch.device, scaler, replicas: Replicas) -> bool:
    """Whether the NaN/Inf guard's verdict is read on the host a step late (CUDA, so the CPU runs ahead): only
    where the optimiser can skip a non-finite update on the device by itself (fused Adam's ``found_inf``), there
    is no fp16 loss scaler (it reads its own flag) and no replicas to agree with (``all_true`` takes a host bool)."""
    fused = all(group.get("fused") for group in optimizer.param_groups)
    return device.type == "cuda" and fused and scaler is None and replicas.all_true is None


@dataclass
class StepFlag:
    """A step's guard verdict on its way to the host: the device's finite flag copied without blocking (into
    pinned memory on CUDA) and the event after that copy; ``ok()`` waits for the event only."""

    step: int
    loss: torch.Tensor
    finite: torch.Tensor
    ready: object = None

    @classmethod
    def send(cls, step: int, loss: torch.Tensor, finite: torch.Tensor, *, feed: DeviceFeed) -> "StepFlag":
        """Start the copy of ``finite`` (a 0-d bool on the device) to the host."""
        host = torch.empty((), dtype=torch.bool, pin_memory=finite.is_cuda)
        host.copy_(finite, non_blocking=True)
        return cls(step, loss.detach(), host, feed.record_event())

    def ok(self) -> bool:
        """The verdict (a host read: waits for the copy, not for the whole device)."""
        if self.ready is not None:
            self.ready.synchronize()
        return bool(self.finite)


@dataclass
class StepGuard:
    """The NaN/Inf guard's count: steps skipped, the run of non-finite ones; ``max_bad`` in a row stop training."""

    name: str
    max_bad: int
    out_dir: str
    warn: Callable[[str], None] | None = None
    skipped: int = 0
    bad_in_row: int = 0

    def settle(self, step: int, *, ok: bool, overflow: bool = False) -> None:
        """Count the verdict of ``step``; a NumericalError after ``max_bad`` non-finite steps in a row (an fp16
        overflow, which only halves the loss scale, is skipped without counting toward them)."""
        if ok:
            self.bad_in_row = 0
            return
        self.skipped += 1
        if overflow:
            return
        self.bad_in_row += 1
        if self.warn:
            self.warn(f"{self.name}: non-finite loss or gradient at step {step}; step skipped "
                      f"({self.bad_in_row}/{self.max_bad})")
        if self.bad_in_row >= self.max_bad:
            raise NumericalError(
                f"{self.name}: {self.bad_in_row} consecutive steps gave NaN/Inf (last at step {step}); training "
                f"stopped, the last good checkpoint in {self.out_dir} is untouched. Lower the learning rate "
                f"(optim.lr), enable gradient clipping (optim.grad_clip) or check the input data.")


def backward_step(objective: Objective, forward, model: torch.nn.Module, batch: dict, step: int, *,
                  optimizer: torch.optim.Optimizer, scaler, max_norm: float) -> tuple[torch.Tensor, dict, torch.Tensor]:
    """The loss of ``step``, its gradients (unscaled under fp16) clipped to ``max_norm``, and the device flags
    [loss finite, gradient norm finite]. Every replica backpropagates, a non-finite loss too (its gradients are
    averaged in backward and never applied)."""
    loss, terms = objective.loss(forward, batch, step)
    optimizer.zero_grad(set_to_none=True)
    (loss if scaler is None else scaler.scale(loss)).backward()
    if scaler is not None:
        scaler.unscale_(optimizer)
    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm)
    return loss, terms, torch.stack([torch.isfinite(loss), torch.isfinite(norm)])


def apply_step_now(optimizer: torch.optim.Optimizer, flags: torch.Tensor, step: int, *, scaler, guard: StepGuard,
                   all_true: Callable[[bool], bool]) -> bool:
    """The guard read on the host at once (one sync), then the update applied only to a finite step (Adam's
    moments never see a non-finite gradient); the verdict, agreed by every replica."""
    finite_loss, finite_norm = flags.tolist()
    overflow = scaler is not None and finite_loss and not finite_norm  # fp16: the scale was too large
    ok = all_true(finite_loss and finite_norm)
    if scaler is not None:
        scaler.update()  # halves the scale after an overflow, grows it after a run of good steps
    if ok:
        optimizer.step()
    else:
        optimizer.zero_grad(set_to_none=True)  # the model and its checkpoints stay as they were
    guard.settle(step, ok=ok, overflow=overflow and not ok)
    return ok


def apply_step_deferred(optimizer: torch.optim.Optimizer, flags: torch.Tensor) -> torch.Tensor:
    """The update applied on the device unless a flag is false (fused Adam skips it, its step count too, when
    ``found_inf`` is 1): no host sync; the finite flag (0-d bool on the device) is read later."""
    finite = flags.all()
    optimizer.found_inf = (~finite).float()
    try:
        optimizer.step()
    finally:
        del optimizer.found_inf
    return finite


def save_stage_checkpoint(fs: RunFS, step: int, *, model: torch.nn.Module, optimizer, scheduler, stage: StageConfig,
                          extra: dict, name: str, total: int, ema: torch.Tensor | None, scaler,
                          spare: set[int] = frozenset()) -> list[str]:
    """The checkpoint after ``step`` (never of non-finite weights: a NumericalError keeps the last good one), the
    finished stage's ``model.pt`` after the last step, and ``state.json``; the stage's checkpoints after it.
    ``spare``: steps whose checkpoints the rotation keeps beyond ``stage.keep`` (the ensemble members)."""
    if not _params_finite(model):
        raise NumericalError(f"{name}: the weights became non-finite by step {step}; not saved, the last good "
                             f"checkpoint in {fs.location} is kept")
    path = ckpt.save_checkpoint(fs, step, model=model, optimizer=optimizer, scheduler=scheduler,
                                extra=dict(extra, step=step, loss_ema=_host(ema),
                                           torch_threads=torch.get_num_threads(), cpu=cpu_name(),
                                           grad_scaler=scaler_state(scaler)), keep=stage.keep, spare=spare)
    if step >= total:
        write_stage_model(fs, model, extra, checkpoint=path, step=step)
    _write_state(fs, {"step": step, "steps": total, "finished": step >= total, "config_hash": extra.get("config_hash"),
                      "stage": name, "loss": _host(ema), "checkpoint": split_location(path)[1]})
    return [str(p) for _, p in ckpt.list_checkpoints(fs)]


def train(objective: Objective, model: torch.nn.Module, stage: StageConfig, *, out_dir: str | Path, seed: int,
          device: torch.device, extra: dict, init_state: dict | None = None,
          on_progress: Callable[[Progress], None] | None = None, stop_after: int | None = None,
          warn: Callable[[str], None] | None = None, replicas: Replicas = ALONE,
          curves: CurveOptions | None = None) -> TrainResult:
    """Train ``model`` for ``stage.steps`` steps, checkpointing every ``stage.ckpt_every`` steps into ``out_dir``.

    Resumes from the newest valid checkpoint in ``out_dir`` (a corrupt one is skipped with a warning); otherwise
    starts from ``init_state`` (a model state dict, e.g. a teacher's weights for the student) or the seeded random
    init. ``stop_after`` ends early after that many steps of this call (tests of resume). ``extra`` (JSON-able) is
    stored in every checkpoint: arch, width, config hash, input normalisation. ``replicas``: this process's share
    of a data-parallel stage (see :class:`Replicas`); rank 0 alone writes, and its reports are the ones to show.
    ``curves``: TensorBoard and validation during training (:mod:`tasks.training.curves`); ``metrics.jsonl`` is always
    written. Neither changes the weights: logging reads values only, validation restores every RNG and mode.

    On CUDA the batch of step k + 1 is copied on a side stream while step k computes (tasks.data.batching.DeviceFeed)
    and the guard's verdict on step k is read at step k + 1, or at once on a step that logs, checkpoints or ends
    (:func:`defers_guard`), so the host never waits for the device between steps.
    """
    t_start = time.perf_counter()
    fs = _stage_fs(out_dir)
    out_dir = fs.location
    writer = replicas.writer
    if writer:
        fs.makedirs()
        _remove_temp_files(fs)
    model.to(device)
    optimizer = make_optimizer(model, stage.optim)
    scheduler = make_scheduler(optimizer, stage.optim, steps=stage.steps, warmup=warmup_steps(stage))
    members = set(member_steps(stage))  # checkpoints written and kept for the ensemble (teacher.members)
    extra = dict(extra, stage=objective.name, input_norm=objective.input_norm)
    resume = resume_stage(fs, model=model, optimizer=optimizer, scheduler=scheduler, extra=extra,
                          init_state=init_state, warn=warn)
    start, checkpoints, total = resume.start, resume.checkpoints, stage.steps
    stop = total if stop_after is None else min(total, start + stop_after)
    if writer:
        _write_state(fs, {"step": start, "steps": total, "finished": start >= total,
                          "config_hash": extra.get("config_hash"), "stage": objective.name})
    if start >= total:
        return TrainResult(objective.name, start, total, True, resume.resumed_from, checkpoints, None,
                           time.perf_counter() - t_start, 0.0, 0)

    model.train()
    net = replicas.wrap(model) if replicas.wrap is not None else model  # checkpoints hold ``model``'s own keys
    dtype = autocast_dtype(stage.precision, device=device, where=f"{objective.name}.precision")
    forward = net if dtype is None else AutocastForward(net, dtype=dtype, device_type=device.type)
    # fp16: the loss scaled before backward, gradients unscaled before clipping (a step whose gradients overflow
    # is skipped and halves the scale); the scale and its growth tracker are checkpointed and resumed
    scaler = torch.amp.GradScaler(device.type) if stage.precision == "fp16" else None
    restore_scaler(scaler, resume.grad_scaler)
    deferred = defers_guard(optimizer, device=device, scaler=scaler, replicas=replicas)
    all_true = replicas.all_true or bool
    make_batch, group = objective.make_batch, getattr(objective, "step_group", None)
    if replicas.size > 1:
        make_batch = functools.partial(objective.make_batch, slots=replicas.slots(stage.batch_size))
        group = group and functools.partial(group, slots=replicas.slots(stage.batch_size))
    guard = StepGuard(objective.name, stage.optim.max_bad_steps, out_dir, warn)
    last_loss: torch.Tensor | None = None  # kept on the device: read on the host only when logged or saved
    ema = None if resume.loss_ema is None else torch.tensor(float(resume.loss_ema), device=device)
    info = {"arch": extra.get("arch"), "width": extra.get("width"), "input_norm": objective.input_norm,
            "stage": objective.name}
    log = StageCurves(fs, curves or CurveOptions(), start=start, total=total, log_every=stage.log_every,
                      batch_size=stage.batch_size, device=device, writer=writer, info=info, warn=warn)
    max_norm = stage.optim.grad_clip if stage.optim.grad_clip > 0 else math.inf
    t_loop = time.perf_counter()
    t_first: float | None = None  # when this call's first step ended
    workers = default_loader_workers(configured=stage.loader_workers, device_type=device.type,
                                     num_cpus=stage.num_cpus)
    # batches in their narrowest exact dtype where they cross a process or the PCIe bus (tasks.data.batching.to_wire)
    wire = workers > 0 or device.type == "cuda"
    try:
        prefetch = batch_loader(make_batch, start, stop, workers=workers, depth=2,
                                pin_memory=device.type == "cuda", wire=wire, group=group)
    except BaseException:
        log.close(failed=True)
        raise
    feed = DeviceFeed(prefetch, device=device, wire=wire)
    pending: StepFlag | None = None  # the step whose verdict is still on its way (deferred guard)

    def add_loss(value: torch.Tensor) -> None:
        """A finite step's loss into the EMA (device ops, no host sync)."""
        nonlocal last_loss, ema
        last_loss = value
        ema = value if ema is None else 0.9 * ema + 0.1 * value

    def settle(flag: StepFlag) -> bool:
        """Count a deferred verdict (its loss into the EMA when finite); the verdict."""
        ok = flag.ok()
        guard.settle(flag.step, ok=ok)
        if ok:
            add_loss(flag.loss)
        return ok

    benchmark = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = device.type == "cuda"  # fixed crops: cuDNN times its kernels once, then reuses
    failed = True
    try:
        for step, batch in feed:
            loss, terms, flags = backward_step(objective, forward, model, batch, step, optimizer=optimizer,
                                               scaler=scaler, max_norm=max_norm)
            if deferred:
                flag = StepFlag.send(step, loss, apply_step_deferred(optimizer, flags), feed=feed)
            else:  # one host sync a step: whether to apply the update is known before Adam's moments take it
                ok = apply_step_now(optimizer, flags, step, scaler=scaler, guard=guard, all_true=all_true)
            lr = optimizer.param_groups[0]["lr"]  # the rate this step trained with (a host float: no sync)
            scheduler.step()
            feed.prefetch()  # the next batch's copy starts while this step computes
            done_steps = step + 1
            if t_first is None:
                t_first = time.perf_counter()
            if pending is not None:  # the previous step's verdict: its copy is long done
                settle(pending)
                pending = None
            ckpt_due = writer and (done_steps % stage.ckpt_every == 0 or done_steps in members or done_steps == total)
            progress_due = on_progress is not None and (done_steps % stage.log_every == 0 or done_steps == stop)
            if deferred:
                if not (log.due(done_steps) or ckpt_due or progress_due or done_steps == stop):
                    pending = flag
                    continue
                ok = settle(flag)
            elif ok:
                add_loss(loss.detach())
            line = None
            if log.due(done_steps):  # the host syncs of the curves happen on these steps only
                line = log.line(done_steps, lr=lr, loss=loss.detach(), ema=ema, terms=terms,
                                wait_s=prefetch.wait_s, model=model)
                if replicas.report is not None:
                    replicas.report(line)
            # no checkpoint right after a skipped step (the last good one stays the newest), except the final one
            if ckpt_due and (ok or done_steps == total):
                log.flush()  # before the checkpoint: a resume from it never lacks the lines up to its step
                checkpoints = save_stage_checkpoint(fs, done_steps, model=model, optimizer=optimizer,
                                                    scheduler=scheduler, stage=stage, extra=extra, spare=members,
                                                    name=objective.name, total=total, ema=ema, scaler=scaler)
            if progress_due:
                rate = (time.perf_counter() - t_loop) / max(1, done_steps - start)
                ema_host = _host(ema) if line is None else line["loss_ema"]
                on_progress(Progress(objective.name, done_steps, total, math.nan if ema_host is None else ema_host,
                                     rate * (total - done_steps),
                                     {k: float(v) for k, v in terms.items()}, done_steps >= total))
        failed = False
    finally:
        torch.backends.cudnn.benchmark = benchmark
        prefetch.close()
        log.close(failed=failed)
    t_end = time.perf_counter()
    # last_loss is the smoothed loss the progress log and state.json show (the raw last step is noisier)
    return TrainResult(objective.name, stop, total, stop >= total, resume.resumed_from, checkpoints,
                       _host(ema if ema is not None else last_loss), t_end - t_start, prefetch.wait_s, guard.skipped,
                       loop_s=t_end - (t_first or t_end), data_wait_first_s=prefetch.wait_first_s)


def scaler_state(scaler: "torch.amp.GradScaler | None") -> dict | None:
    """An fp16 loss scaler's state as plain JSON values (scale, growth tracker, factors), None without one."""
    return None if scaler is None else scaler.state_dict()


def restore_scaler(scaler: "torch.amp.GradScaler | None", saved: dict | None) -> None:
    """Continue an fp16 loss scaler from a checkpoint's :func:`scaler_state` (nothing when either is missing)."""
    if scaler is not None and saved:
        scaler.load_state_dict(saved)


def write_stage_model(fs, model: torch.nn.Module, extra: dict, *, checkpoint: str, step: int) -> str | None:
    """The finished stage's weights-only ``model.pt`` beside its checkpoints (see :mod:`tasks.io.modelfile`); None
    for a network that names no ``arch``/``width`` (a model of the caller's own, which load_model could not rebuild)."""
    if extra.get("arch") is None or extra.get("width") is None:
        return None
    record = model_record(model.state_dict(), arch=extra["arch"], width=extra["width"],
                          input_norm=extra["input_norm"], alpha1=extra.get("alpha1", 0.01),
                          alpha2=extra.get("alpha2", 0.5), levels=extra.get("levels", DEFAULT_LEVELS),
                          source={"path": checkpoint, "step": step, "stage": extra.get("stage"),
                                  "config_hash": extra.get("config_hash")})
    return save_model_file(fs.join(MODEL_FILE), record)


def _host(value: torch.Tensor | None) -> float | None:
    """A device scalar read on the host (one sync), or None."""
    return None if value is None else float(value)


def build_stage_model(cfg: Config) -> torch.nn.Module:
    """The network of the config, seeded by ``cfg.seed`` for a reproducible init."""
    return build_model(cfg.model.arch, width=cfg.model.width, **network_options({"levels": cfg.model.levels}))


def seed_everything(seed: int) -> None:
    """Seed torch, numpy and python RNGs."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def resize_to_at_least(d: dict, crop: tuple[int, int]) -> dict:
    """Upscale a sample dict whose images are smaller than ``crop`` (flows scaled, masks nearest)."""
    import cv2

    h, w = d["img1"].shape[:2]
    s = max(crop[0] / h, crop[1] / w)
    if s <= 1:
        return d
    nh, nw = math.ceil(h * s), math.ceil(w * s)
    sy, sx = nh / h, nw / w
    out = {}
    for key, value in d.items():
        if value is None:
            out[key] = None
            continue
        a = np.asarray(value)
        if a.ndim == 3 and a.shape[2] == 2 and key.startswith("flow"):
            r = cv2.resize(a.astype(np.float32), (nw, nh), interpolation=cv2.INTER_LINEAR)
            out[key] = (r * np.array([sx, sy], np.float32)).astype(np.float32)
        elif a.ndim == 3:
            out[key] = cv2.resize(a.astype(np.float32), (nw, nh), interpolation=cv2.INTER_LINEAR)
        else:
            r = cv2.resize(a.astype(np.float32), (nw, nh), interpolation=cv2.INTER_NEAREST)
            out[key] = r.astype(a.dtype)
    return out


def downsample_flow(flow: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Area-downsample a flow to ``size`` with vectors rescaled to the new pixel units."""
    h, w = flow.shape[-2:]
    out = F.interpolate(flow, size=size, mode="area")
    # u·(W'/W), v·(H'/H) by Python scalars: no small host→device tensor per call
    return torch.cat([out[:, :1] * (size[1] / w), out[:, 1:] * (size[0] / h)], dim=1)


def confidence_weighted_downsample(flow: torch.Tensor, conf: torch.Tensor,
                                   size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """A pseudo-label at a coarser level: w_k = area(w·M) / area(M) (only confident pixels vote, vectors rescaled
    to the new pixel units) and M_k = [area(M) ≥ ½], binary as the paper's M; B×2×h×w and B×1×h×w."""
    if flow.dim() != 4 or flow.shape[1] != 2 or conf.shape != (flow.shape[0], 1, *flow.shape[2:]):
        raise ValueError(f"flow must be B×2×H×W and conf B×1×H×W of the same B, H, W; got {tuple(flow.shape)} and "
                         f"{tuple(conf.shape)}")
    share = F.interpolate(conf, size=size, mode="area")                       # area(M)
    weighted = downsample_flow(flow * conf, size)                             # area(w·M), rescaled
    return weighted / share.clamp_min(1e-6), (share >= 0.5).to(conf.dtype)

