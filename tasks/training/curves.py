"""Training curves of a stage: ``metrics.jsonl`` in the stage folder, optional TensorBoard events, and validation
of the current weights during training.

One JSON object per line, one line per logged step (every ``log_every`` steps, every ``logging.eval_every`` steps,
and the last step), in step order::

    {"step", "time", "lr", "loss", "loss_ema", "terms": {...}, "samples_per_s", "data_wait_share",
     ["cuda_mem_mb"], ["val_epe_all", "val_epe_noc", "val_epe_occ", "val_fl_all", "val_occ_f1", "val_s"]}

``step`` counts the steps done (as checkpoint names do); ``lr`` is the rate that step trained with; ``loss`` the raw
loss of that step (null when the NaN/Inf guard skipped it) and ``loss_ema`` its EMA 0.9 (kept in every checkpoint,
so a resumed run continues it); ``terms`` the objective's scalar terms; ``samples_per_s`` and ``data_wait_share``
(the share of the interval spent waiting for the data loader) cover the steps since the previous line, validation
time excluded; ``cuda_mem_mb`` is the peak allocated CUDA memory (CUDA devices only); the ``val_*`` fields are the
means of :func:`tasks.evaluation.evaluate.evaluate` on ``logging.val_data`` at validation steps, ``val_s`` its seconds.

Object stores have no append: the lines are kept in memory and the whole file is rewritten atomically at every
checkpoint (before the checkpoint itself) and at the end of the call. On resume from the checkpoint of step S the
file is read back and its lines past S dropped, so after any kill the file holds each step once, equal to an
uninterrupted run's but for the timing fields (``time``, ``samples_per_s``, ``data_wait_share``, ``val_s``).

TensorBoard (``logging.tensorboard``): the same values as scalars in ``STAGE/tb/``, and at each validation step the
picture of the first validation sample (frame 1, ground truth, prediction with its EPE) under ``val/flow``. A local stage folder gets the
event files directly; for a URI (``s3://...``) they are written in a local temp folder and each is uploaded whole to
``STAGE/tb/`` at every checkpoint and at the end of the call (a kill loses only the events after the last
checkpoint, which the resumed run writes again). A resumed call starts a new event file with ``purge_step`` = S + 1,
so TensorBoard hides the older file's events past the checkpoint it resumed from.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..data.datasets import open_dataset
from ..errors import ConfigError
from ..evaluation.evaluate import evaluate, require_labelled
from ..evaluation.flow_vis import flow_scale, flow_to_color, labelled_grid
from ..evaluation.metrics import flow_metrics
from ..io import checkpoint as ckpt
from ..io.storage import StorageNotFoundError

#: the stage folder's curves file
METRICS_FILE = "metrics.jsonl"
#: the stage folder's TensorBoard folder
TB_FOLDER = "tb"
#: the fields that measure time, not training: they differ between runs of the same config
TIMING_FIELDS = ("time", "samples_per_s", "data_wait_share", "val_s")


@dataclass(frozen=True)
class CurveOptions:
    """What :func:`tasks.training.train.train` logs besides metrics.jsonl (the config's ``logging`` section and the fw-bw
    check's constants of the validation's occlusion F1)."""

    tensorboard: bool = False
    eval_every: int = 0
    val_data: str | None = None
    alpha1: float = 0.01
    alpha2: float = 0.5
    #: what validation predicts with: ``predictor(network, info=..., alpha1=..., alpha2=...)`` → a callable of a
    #: FlowSample giving {"flow", "occ", ...} (the stages pass :class:`tasks.infer.FlowModel`); needed only with
    #: ``val_data`` and ``eval_every`` set
    predictor: Callable[..., Callable] | None = None

    @classmethod
    def of(cls, cfg, *, predictor: Callable[..., Callable] | None = None) -> "CurveOptions":
        """The options of a :class:`~tasks.config.Config`, validating with ``predictor``."""
        lg = cfg.logging
        return cls(tensorboard=lg.tensorboard, eval_every=lg.eval_every, val_data=lg.val_data,
                   alpha1=cfg.alpha1, alpha2=cfg.alpha2, predictor=predictor)


# ---------------------------------------------------------------------------------------------------------------
# metrics.jsonl

def _finite(value) -> float | None:
    """A JSON-safe float: None for NaN/Inf (JSON has no such numbers)."""
    value = float(value)
    return value if math.isfinite(value) else None


def parse_lines(text: str, *, where: str, warn: Callable[[str], None] | None = None) -> list[dict]:
    """The JSON objects of a metrics.jsonl text; lines that are not one (edited by hand) are dropped, named once."""
    lines, bad = [], 0
    for raw in text.splitlines():
        if not raw.strip():
            continue
        try:
            line = json.loads(raw)
        except ValueError:
            line = None
        if isinstance(line, dict) and isinstance(line.get("step"), int):
            lines.append(line)
        else:
            bad += 1
    if bad and warn is not None:
        warn(f"{where}: {bad} line(s) are not metrics JSON objects with a step and were dropped")
    return lines


def read_metrics(fs, *, warn: Callable[[str], None] | None = None) -> list[dict]:
    """The lines of a stage folder's metrics.jsonl (a RunFS), [] when it has none."""
    try:
        text = fs.read_text(METRICS_FILE)
    except StorageNotFoundError:
        return []
    return parse_lines(text, where=fs.join(METRICS_FILE), warn=warn)


class MetricsLog:
    """The lines of one stage's metrics.jsonl, kept in memory and written whole (atomically) on :meth:`flush`."""

    def __init__(self, fs, *, resumed_from: int, warn: Callable[[str], None] | None = None):
        self.fs = fs
        kept = [line for line in read_metrics(fs, warn=warn) if line["step"] <= resumed_from]
        self.lines = list({line["step"]: line for line in kept}.values())  # one line per step, the last one kept
        self._dirty = len(self.lines) != len(kept)

    def add(self, line: dict) -> None:
        """Append the line of a step."""
        self.lines.append(line)
        self._dirty = True

    def flush(self) -> None:
        """Rewrite metrics.jsonl from memory (temp file + rename, or one upload) when lines changed."""
        if not self._dirty:
            return
        text = "".join(json.dumps(line, separators=(",", ":")) + "\n" for line in self.lines)
        self.fs.write_text_atomic(METRICS_FILE, text)
        self._dirty = False


# ---------------------------------------------------------------------------------------------------------------
# TensorBoard

def summary_writer_class():
    """tensorboardX's SummaryWriter, else torch.utils.tensorboard's; ConfigError when neither can be imported."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise ConfigError("logging.tensorboard = true needs tensorboardX (pip install tensorboardX) or the "
                              "tensorboard package, and neither can be imported; install one, or set "
                              "logging.tensorboard=false (metrics.jsonl is written either way)") from None
    return SummaryWriter


def scalars(line: dict) -> dict[str, float]:
    """The TensorBoard tags and values of a metrics line (train/*, terms/*, val/*, system/*)."""
    out = {}
    for key in ("loss", "loss_ema", "lr"):
        out[f"train/{key}"] = line.get(key)
    out.update({f"terms/{k}": v for k, v in (line.get("terms") or {}).items()})
    out.update({f"val/{k[4:]}": v for k, v in line.items() if k.startswith("val_") and k != "val_s"})
    for key in ("samples_per_s", "data_wait_share", "cuda_mem_mb"):
        out[f"system/{key}"] = line.get(key)
    return {tag: float(v) for tag, v in out.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


class TensorBoardLog:
    """Event files of a stage in ``STAGE/tb/`` (local), or staged locally and uploaded there (URI stage folders)."""

    def __init__(self, fs, *, resumed_from: int):
        writer_class = summary_writer_class()
        self.fs = fs
        local = fs.local_path(TB_FOLDER)
        self._staging = None if local is not None else tempfile.mkdtemp(prefix="distillflow-tb-")
        logdir = local if local is not None else self._staging
        Path(logdir).mkdir(parents=True, exist_ok=True)
        kwargs = {"purge_step": resumed_from + 1} if resumed_from > 0 else {}
        # a file of its own per call (the default name has only a time in seconds and the host)
        suffix = f".from{resumed_from}.{uuid.uuid4().hex[:8]}"
        self.writer = writer_class(logdir, flush_secs=30, filename_suffix=suffix, **kwargs)

    def add(self, line: dict) -> None:
        """The scalars of one metrics line, at its step and wall time."""
        for tag, value in scalars(line).items():
            self.writer.add_scalar(tag, value, global_step=line["step"], walltime=line.get("time"))

    def add_picture(self, tag: str, picture, *, step: int) -> None:
        """An H×W×3 uint8 RGB picture (TensorBoard's Images tab) at ``step``."""
        self.writer.add_image(tag, picture, global_step=step, dataformats="HWC")

    def flush(self) -> None:
        """Write the pending events; a URI stage folder gets every event file of this call uploaded whole."""
        self.writer.flush()
        if self._staging is None:
            return
        for path in sorted(Path(self._staging).iterdir()):
            if path.is_file():
                self.fs.write_bytes_atomic(f"{TB_FOLDER}/{path.name}", path.read_bytes())

    def close(self) -> None:
        """Flush (and upload), close the writer and drop the local staging folder."""
        try:
            self.flush()
        finally:
            self.writer.close()
            if self._staging is not None:
                shutil.rmtree(self._staging, ignore_errors=True)


# ---------------------------------------------------------------------------------------------------------------
# Validation of the current weights

class Validator:
    """Evaluates the live network on a labelled dataset SPEC with :func:`tasks.evaluation.evaluate.evaluate`, through
    ``predictor(network, info=, alpha1=, alpha2=)`` (a :class:`tasks.infer.FlowModel`, say), leaving training
    untouched: no RNG draw survives it (torch, CUDA, NumPy and Python states restored) and every module's train/eval
    mode is put back."""

    def __init__(self, spec: str, *, info: dict, alpha1: float, alpha2: float, predictor: Callable[..., Callable]):
        if not callable(predictor):
            raise TypeError(f"predictor = {predictor!r}; validation needs a callable that turns the network into a "
                            f"predictor of samples (e.g. tasks.infer.FlowModel)")
        self.predictor = predictor
        rng = ckpt.capture_rng()
        try:
            self.dataset = require_labelled(open_dataset(spec))
        finally:
            ckpt.restore_rng(rng)
        self.spec, self.info, self.alpha1, self.alpha2 = spec, info, alpha1, alpha2
        self._warned = False
        #: the last validation's picture of the first sample (frame 1 | GT | prediction, one scale), H×W×3 uint8
        self.picture = None

    def __call__(self, model: torch.nn.Module, *, step: int, warn: Callable[[str], None] | None = None) -> dict:
        """{"val_epe_all", "val_epe_noc", "val_epe_occ", "val_fl_all", "val_occ_f1", "val_s"} of ``model`` now."""
        t0 = time.perf_counter()
        modes = [(m, m.training) for m in model.modules()]
        rng = ckpt.capture_rng()
        try:
            predictor = self.predictor(model, info=dict(self.info, source={"step": step}), alpha1=self.alpha1,
                                       alpha2=self.alpha2)
            # the dataset's coverage warning (e.g. no occlusion GT) is said once, not at every validation
            result = evaluate(self.dataset, predictor, method="validation",
                              warn=None if self._warned else warn)
            self._warned = True
            self.picture = validation_picture(self.dataset[0], predictor)
        finally:
            ckpt.restore_rng(rng)
            for module, training in modes:
                module.training = training
        out = {f"val_{k}": (None if v is None else _finite(v)) for k, v in result["mean"].items()}
        out["val_s"] = round(time.perf_counter() - t0, 3)
        return out


def validation_picture(sample, predictor) -> np.ndarray:
    """Frame 1, the ground truth and the prediction of ``sample`` side by side, both flows on the ground truth's
    scale, with the prediction's EPE: what TensorBoard shows under val/flow."""
    flow = predictor(sample)["flow"]
    scale = flow_scale([sample.flow if sample.flow is not None else flow])
    epe = flow_metrics(flow, sample.flow, valid=sample.valid)["epe_all"] if sample.flow is not None else None
    panels = [("frame 1", sample.img1)]
    if sample.flow is not None:
        panels.append((f"ground truth ({scale:.3g} px = full colour)",
                       flow_to_color(sample.flow, max_flow=scale, valid=sample.valid)))
    panels.append((f"prediction, EPE {epe:.2f}" if epe is not None else "prediction",
                   flow_to_color(flow, max_flow=scale)))
    return labelled_grid(panels, panel_height=max(160, sample.height), border=1)


# ---------------------------------------------------------------------------------------------------------------
# What train() drives

class StageCurves:
    """The curves of one :func:`tasks.training.train.train` call: which steps get a line, the line's values (host syncs
    happen here only), metrics.jsonl / TensorBoard on the writing replica, validation at ``eval_every`` steps."""

    def __init__(self, fs, options: CurveOptions, *, start: int, total: int, log_every: int, batch_size: int,
                 device: torch.device, writer: bool, info: dict, warn: Callable[[str], None] | None = None):
        self.options, self.total, self.log_every, self.batch_size = options, total, log_every, batch_size
        self.device, self.writer, self.warn = device, writer, warn
        self.log = MetricsLog(fs, resumed_from=start, warn=warn) if writer else None
        self.validator = (Validator(options.val_data, info=info, alpha1=options.alpha1, alpha2=options.alpha2,
                                    predictor=options.predictor)
                          if writer and options.eval_every > 0 and options.val_data else None)
        self.tb = TensorBoardLog(fs, resumed_from=start) if writer and options.tensorboard else None
        self._mark_step, self._mark_time, self._mark_wait = start, time.perf_counter(), 0.0

    def due(self, step: int) -> bool:
        """Whether the state after ``step`` steps gets a line (log steps, validation steps, the last step)."""
        every = self.options.eval_every
        return step % self.log_every == 0 or step == self.total or (every > 0 and step % every == 0)

    def line(self, step: int, *, lr: float, loss: torch.Tensor, ema: torch.Tensor | None, terms: dict,
             wait_s: float, model: torch.nn.Module) -> dict:
        """The line of ``step`` (validated when due), recorded by the writer; returned for the caller's reports."""
        now = time.perf_counter()
        elapsed = max(now - self._mark_time, 1e-9)
        line = {"step": step, "time": round(time.time(), 3), "lr": float(lr), "loss": _finite(loss),
                "loss_ema": None if ema is None else _finite(ema),
                "terms": {k: _finite(v) for k, v in terms.items()},
                "samples_per_s": round(self.batch_size * (step - self._mark_step) / elapsed, 3),
                "data_wait_share": round(min(1.0, max(0.0, (wait_s - self._mark_wait) / elapsed)), 4)}
        if self.device.type == "cuda":
            line["cuda_mem_mb"] = round(torch.cuda.max_memory_allocated(self.device) / 2**20, 1)
        every = self.options.eval_every
        if self.validator is not None and step % every == 0:
            line.update(self.validator(model, step=step, warn=self.warn))
        if self.log is not None:
            self.log.add(line)
        if self.tb is not None:
            self.tb.add(line)
            if self.validator is not None and step % every == 0 and self.validator.picture is not None:
                self.tb.add_picture("val/flow", self.validator.picture, step=step)
        self._mark_step, self._mark_time, self._mark_wait = step, time.perf_counter(), wait_s
        return line

    def flush(self) -> None:
        """Write metrics.jsonl (and TensorBoard's events) as they stand: at a checkpoint and at the end."""
        if self.log is not None:
            self.log.flush()
        if self.tb is not None:
            self.tb.flush()

    def close(self, *, failed: bool = False) -> None:
        """Flush and close at the end of the call; ``failed``: an error is on its way, so a storage error here is
        swallowed rather than hiding it."""
        try:
            self.flush()
            if self.tb is not None:
                self.tb.close()
        except Exception:  # noqa: BLE001 - the training's own error is the one to report
            if not failed:
                raise
