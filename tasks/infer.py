"""Inference: :func:`load_model` and :class:`FlowModel`, the Python API (flow and the fw-bw confidence mask).

    model = distillflow.load_model("runs/demo")     # a run directory, a stage folder, a ckpt-*.pt or a model.pt
    flow = model.predict(img1, img2)                 # H×W×2 float32, pixels, img1 → img2

Frames: NumPy arrays (OpenCV / PIL layout: H×W, H×W×1, H×W×3, or a batch B×H×W×C) or torch tensors (torchvision
layout: H×W, C×H×W, B×C×H×W), uint8 / uint16, or float in [0, 1]; RGB, or BGR with ``bgr=True``; a grey frame is
repeated into three channels. Anything else raises :class:`~distillflow.tasks.errors.InputError` saying what was
given and what to pass instead (a float frame in 0..255 included: it would give wrong flows without a word).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import torch

from ..models import build_model
from .data.sample import FlowSample
from .errors import CheckpointError, InputError
from .io import checkpoint as ckpt
from .io.modelfile import MODEL_FILE, MODEL_FORMAT, check_model_record, network_options
from .io.storage import RunFS, StorageNotFoundError, locate
from .method.occlusion import fb_occlusion
from .runtime import choose_device, normalize_images, predict_pair


def to_tensor(img: np.ndarray, device: torch.device) -> torch.Tensor:
    """H×W×3 float image → 1×3×H×W tensor."""
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None].to(device)


def load_flow_model(path: str | Path, *, device: torch.device) -> tuple[torch.nn.Module, dict]:
    """The network stored in a checkpoint (arch and width from its metadata), in eval mode on ``device``."""
    state_dict, extra = ckpt.load_model_weights(path)
    return build_network(state_dict, extra, path=path, device=device)


def build_network(state_dict: dict, extra: dict, *, path, device: torch.device) -> tuple[torch.nn.Module, dict]:
    """The network ``extra`` names (arch, width) holding ``state_dict``, in eval mode on ``device``."""
    arch, width = extra.get("arch"), extra.get("width")
    if arch is None or width is None:
        raise CheckpointError(f"checkpoint {path} does not say which network it holds (no 'arch'/'width' in its "
                              f"metadata); it was not written by distillflow")
    try:
        model = build_model(str(arch), width=float(width), **network_options(extra))
    except (ValueError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {path} names a network this package cannot build (arch {arch!r}, width "
                              f"{width!r}: {exc}); it was written by another version or program, or edited") from None
    try:
        model.load_state_dict(state_dict)
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {path} does not fit the network {arch} (width {width}): {exc}") from None
    return model.to(device).eval(), extra



# ---------------------------------------------------------------------------------------------------------------
# Which model a path names, and reading it

#: a run directory's final model: the first of these stage folders that holds one
RUN_STAGES = ("semi", "finetune", "student", "teachers/t0")


def resolve_model_path(source: str | os.PathLike) -> str:
    """The model file ``source`` names: itself when a file; in a stage folder its ``model.pt``, else its newest
    valid checkpoint; in a run directory that of the first stage of :data:`RUN_STAGES` that has one."""
    fs, location = locate(source)
    if fs.is_file(location):
        return location
    if not fs.exists(location):
        raise CheckpointError(f"{source} does not exist; give a run directory, a stage folder (RUN/student), a "
                              f"ckpt-*.pt checkpoint or a model.pt file")
    folder = RunFS.open(location)
    is_run = folder.exists("config.yaml") or folder.exists("teachers")
    for stage in RUN_STAGES if is_run else ("",):
        sub = folder.sub(*stage.split("/")) if stage else folder
        if not sub.exists(""):
            continue
        if sub.is_file(MODEL_FILE):
            return sub.join(MODEL_FILE)
        for _, path in reversed(ckpt.list_checkpoints(sub)):
            if ckpt.verify_checkpoint(path, fs=sub):
                return str(path)
    looked = ", ".join(f"{location}/{s}/" for s in RUN_STAGES) if is_run else "a model.pt or ckpt-*.pt in it"
    raise CheckpointError(f"{source} holds no model (looked for {looked}); finish a stage first, or give the "
                          f"path of a checkpoint file")


#: exported files by suffix: what they are and how to load one (tasks/export.py writes them)
EXPORTED_FILES = {".pt2": "a torch.export program: load it with torch.export.load(path).module()",
                  ".onnx": "an ONNX graph: load it with onnxruntime.InferenceSession(path)"}


def refuse_exported(location: str) -> None:
    """CheckpointError for an exported program (.pt2 / .onnx) given where a model.pt or checkpoint belongs."""
    suffix = os.path.splitext(str(location))[1].lower()
    if suffix in EXPORTED_FILES:
        raise CheckpointError(f"{location} is {EXPORTED_FILES[suffix]}, not a model file distillflow reads; pass "
                              f"the model.pt it was exported from (or a checkpoint, a stage folder or a run "
                              f"directory) instead")


def read_model(source: str | os.PathLike) -> tuple[dict, dict]:
    """``(state_dict, info)`` of the model ``source`` names (:func:`resolve_model_path`): a model.pt, checked
    against the hash inside it, or a checkpoint, checked against its sidecar (one copied without its sidecar loads
    with a warning). ``info``: arch, width, input_norm, alpha1, alpha2 and ``source`` (file, step, stage,
    config_hash)."""
    fs, location = locate(resolve_model_path(source))
    refuse_exported(location)
    try:
        data = fs.read_bytes(location)
    except StorageNotFoundError as err:
        raise CheckpointError(f"{location} does not exist; give a run directory, a checkpoint or a model.pt") from err
    state = ckpt.torch_load_bytes(data, location)
    fmt = state.get("format") if isinstance(state, dict) else None
    if fmt == MODEL_FORMAT:
        record = check_model_record(state, location)
        ckpt.check_finite(record["model"], location)
        info = {key: record[key] for key in ("arch", "width", "input_norm")}
        info.update(network_options(record))
        info.update(alpha1=record.get("alpha1", 0.01), alpha2=record.get("alpha2", 0.5),
                    source=dict(record.get("source") or {}, file=location))
        return record["model"], info
    if fs.exists(ckpt.sidecar_location(location)):
        ckpt.verify_bytes(fs, location, data)
    else:
        warnings.warn(f"checkpoint {location} has no .sha256 sidecar, so its bytes were not checked against one "
                      f"(copy the sidecar with it, or ship the model.pt of `distillflow export`, which carries "
                      f"its own hash)", RuntimeWarning, stacklevel=3)
    state = ckpt.check_state(state, location)
    ckpt.check_finite(state["model"], location)
    extra = dict(state["extra"] or {})
    info = {"arch": extra.get("arch"), "width": extra.get("width"), "input_norm": extra.get("input_norm", "unit"),
            **network_options(extra), "alpha1": 0.01, "alpha2": 0.5,
            "source": {"file": location, "step": int(state["step"]), "stage": extra.get("stage"),
                       "config_hash": extra.get("config_hash")}}
    return state["model"], info


def load_model(source: str | os.PathLike, *, device: str | torch.device = "auto", alpha1: float | None = None,
               alpha2: float | None = None) -> "FlowModel":
    """The trained model ``source`` names, ready to :meth:`~FlowModel.predict`: a run directory (its final stage's
    model), a stage folder, a ``ckpt-*.pt`` checkpoint or an exported ``model.pt``, as a local path or a URI.
    ``device``: 'auto', 'cpu', 'cuda', 'cuda:N', 'mps' or a ``torch.device`` (ConfigError for one not here).
    ``alpha1``/``alpha2``: the fw-bw check's constants of the confidence mask (default: the model file's, else the
    paper's 0.01 / 0.5)."""
    state_dict, info = read_model(source)
    network, _ = build_network(state_dict, info, path=info["source"]["file"], device=choose_device(device))
    return FlowModel(network, info=info, alpha1=info["alpha1"] if alpha1 is None else alpha1,
                     alpha2=info["alpha2"] if alpha2 is None else alpha2)


# ---------------------------------------------------------------------------------------------------------------
# The model and its input convention

_NUMPY_SCALES = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}
#: how far outside [0, 1] a float frame may stray (resampling overshoot) before it is taken for 0..255 data
FLOAT_SLACK = 0.01


def _layout(shape: tuple, *, channels_last: bool) -> tuple[tuple, bool] | None:
    """``(axes to add, batched)`` that bring a frame of ``shape`` to B×H×W×C (NumPy) or B×C×H×W (torch)."""
    ndim, c = len(shape), (shape[-1] if channels_last else shape[-3] if len(shape) >= 3 else None)
    if ndim == 2:
        return ((0, 3) if channels_last else (0, 1)), False
    if ndim == 3 and c in (1, 3):
        return (0,), False
    if ndim == 4 and c in (1, 3):
        return (), True
    return None


def as_frames(img, name: str, *, bgr: bool = False) -> tuple[torch.Tensor, bool]:
    """``(B×3×H×W float32 tensor in [0, 1] on the CPU or the tensor's device, batched)`` of one frame argument of
    :meth:`FlowModel.predict` (see the module doc); InputError for anything it does not take."""
    if not isinstance(img, (np.ndarray, torch.Tensor)):
        if not hasattr(img, "__array_interface__"):
            raise InputError(f"{name} is a {type(img).__name__}; pass a NumPy array (H×W×3, as OpenCV and PIL give) "
                             f"or a torch tensor (3×H×W)")
        img = np.asarray(img)  # a PIL image
    from_torch = isinstance(img, torch.Tensor)
    shape = tuple(img.shape)
    layout = _layout(shape, channels_last=not from_torch)
    if layout is None:
        if from_torch:
            hint = "; an H×W×3 tensor: pass img.permute(2, 0, 1)" if len(shape) == 3 and shape[-1] in (1, 3) else ""
            raise InputError(f"{name} has shape {shape}; a torch frame is H×W, 1×H×W or 3×H×W, a batch B×1×H×W or "
                             f"B×3×H×W{hint}")
        raise InputError(f"{name} has shape {shape}; a NumPy frame is H×W, H×W×1 or H×W×3, a batch B×H×W×1 or "
                         f"B×H×W×3 (a grey batch: add the channel axis, frames[..., None])")
    axes, batched = layout
    if from_torch:
        t = img
        for axis in axes:
            t = t.unsqueeze(axis)
        scale = 255.0 if t.dtype == torch.uint8 else None
        if scale is None and not t.is_floating_point():
            raise InputError(f"{name} has dtype {t.dtype}; pass uint8, or float frames in [0, 1]")
    else:
        scale = _NUMPY_SCALES.get(img.dtype)
        if scale is None and img.dtype.kind != "f":
            raise InputError(f"{name} has dtype {img.dtype}; pass uint8, uint16, or float frames in [0, 1]")
        arr = np.expand_dims(img, axes) if axes else img
        # a read-only array (PIL's np.asarray, np.frombuffer) is copied: torch warns on non-writable memory
        arr = np.ascontiguousarray(arr) if arr.flags.writeable else np.array(arr, order="C")
        t = torch.from_numpy(arr).permute(0, 3, 1, 2)
    t = t.float()
    if scale is not None:
        t = t / scale
    else:
        if not bool(torch.isfinite(t).all()):
            raise InputError(f"{name} holds NaN or Inf values; pass finite frames")
        low, high = float(t.min()), float(t.max())
        if low < -FLOAT_SLACK or high > 1 + FLOAT_SLACK:
            raise InputError(f"{name} is a float frame with values in [{low:g}, {high:g}], not [0, 1]; pass uint8 "
                             f"frames as they are, or divide 0..255 floats by 255")
        t = t.clamp(0.0, 1.0)
    if t.shape[1] == 1:
        t = t.expand(-1, 3, -1, -1)
    elif bgr:
        t = t.flip(1)
    return t.contiguous(), batched


def flows_as_numpy(fw: torch.Tensor, bw: torch.Tensor, occ_fw: torch.Tensor, occ_bw: torch.Tensor) -> dict:
    """:meth:`FlowModel.flows` of one pair as {"flow", "flow_bw", "occ", "occ_bw"}: H×W×2 float32, H×W bool."""
    as_np = lambda t: t[0].permute(1, 2, 0).cpu().numpy()  # noqa: E731
    return {"flow": as_np(fw), "flow_bw": as_np(bw), "occ": as_np(occ_fw)[..., 0] > 0.5,
            "occ_bw": as_np(occ_bw)[..., 0] > 0.5}


class FlowNetwork(torch.nn.Module):
    """The flow network as an ``nn.Module`` with its input normalisation inside: ``net(img1, img2)`` maps two
    B×3×H×W RGB images in [0, 1] to the forward flow img1 → img2, B×2×H×W in pixels (x, y), at full resolution.

    Differentiable and trainable (``net.train()``, an optimiser over ``net.parameters()``), movable with ``.to()``,
    and embeddable in a larger module; :meth:`FlowModel.predict` computes the same flow."""

    def __init__(self, network: torch.nn.Module, *, input_norm: str = "unit"):
        super().__init__()
        normalize_images(torch.zeros(1, 3, 2, 2), input_norm)  # an unknown normalisation fails here, not mid-forward
        self.network, self.input_norm = network, input_norm

    @property
    def min_size(self) -> int:
        """The smallest image side the network takes."""
        return getattr(self.network, "min_size", 1)

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
        """B×3×H×W, B×3×H×W in [0, 1] → B×2×H×W forward flow in pixels."""
        if img1.ndim != 4 or img1.shape[1] != 3 or img1.shape != img2.shape:
            raise ValueError(f"FlowNetwork takes two B×3×H×W images of one shape, got {tuple(img1.shape)} and "
                             f"{tuple(img2.shape)}")
        if min(img1.shape[-2:]) < self.min_size:
            raise ValueError(f"images of {img1.shape[-1]}×{img1.shape[-2]} are smaller than this network's minimum "
                             f"side of {self.min_size} pixels")
        fw, _ = predict_pair(self.network, img1, img2, input_norm=self.input_norm, both=False)
        return fw[0]


class FlowModel:
    """A trained flow network with its input convention: :meth:`predict` gives the flow of two frames (and the
    fw-bw confidence mask); ``info`` says what it is (arch, width, input_norm, the source file and step);
    :attr:`module` is the network as a :class:`FlowNetwork` (an ``nn.Module``, normalisation inside)."""

    def __init__(self, network: torch.nn.Module, *, info: dict, alpha1: float = 0.01, alpha2: float = 0.5):
        self.network = network.eval()
        self.info = info
        self.input_norm = info.get("input_norm", "unit")
        self.alpha1, self.alpha2 = alpha1, alpha2
        self.device = next(network.parameters()).device
        self.module = FlowNetwork(self.network, input_norm=self.input_norm)

    def to(self, device: str | torch.device) -> "FlowModel":
        """This model on ``device`` (as :func:`load_model` names devices); returns itself."""
        self.device = choose_device(device)
        self.network.to(self.device)
        return self

    def __repr__(self) -> str:
        src = self.info.get("source", {})
        return (f"FlowModel({self.info.get('arch')}, width={self.info.get('width')}, input_norm={self.input_norm!r}, "
                f"step={src.get('step')}, file={src.get('file')!r}, device={self.device})")

    def _check_pair(self, a: torch.Tensor, b: torch.Tensor) -> None:
        """InputError for frames of two shapes or under the network's minimum side."""
        if a.shape != b.shape:
            raise InputError(f"the two frames have different shapes {tuple(a.shape)} and {tuple(b.shape)}; both "
                             f"frames of a pair must have the same height and width (and batch size)")
        min_size = getattr(self.network, "min_size", 1)
        if min(a.shape[-2:]) < min_size:
            raise InputError(f"frames of {a.shape[-1]}×{a.shape[-2]} are smaller than this network's minimum "
                             f"side of {min_size} pixels; upscale the frames or use larger images")

    @torch.no_grad()
    def flows(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Forward and backward full-resolution flow of B×3×H×W frames in [0, 1], and their fw-bw occlusion maps
        (B×1×H×W, 1 = occluded), on the model's device."""
        self._check_pair(a, b)
        fw, bw = predict_pair(self.network, a.to(self.device), b.to(self.device), input_norm=self.input_norm,
                              both=True)
        occ_fw, occ_bw = fb_occlusion(fw[0], bw[0], alpha1=self.alpha1, alpha2=self.alpha2)
        return fw[0].float(), bw[0].float(), occ_fw, occ_bw

    def predict(self, img1, img2, *, bgr: bool = False, return_confidence: bool = False):
        """The forward flow img1 → img2 in pixels (x, y): H×W×2 float32 for NumPy frames (B×H×W×2 for a batch),
        2×H×W (B×2×H×W) on the frames' device for torch frames. With ``return_confidence``, ``(flow, confidence)``:
        True where the fw-bw check finds the flow consistent (the paper's M = 1 − O), H×W (B×H×W) bool. Only the
        confidence needs the backward flow: without it one forward run of the network is made."""
        a, batched = as_frames(img1, "img1", bgr=bgr)
        b, _ = as_frames(img2, "img2", bgr=bgr)
        if return_confidence:
            flow, _, occ, _ = self.flows(a, b)
            outputs = [flow, occ[:, 0] < 0.5]
        else:
            self._check_pair(a, b)
            with torch.no_grad():
                outputs = [self.module(a.to(self.device), b.to(self.device)).float()]
        if isinstance(img1, torch.Tensor):
            outputs = [t.to(img1.device) for t in outputs]
        else:
            outputs = [outputs[0].permute(0, 2, 3, 1).cpu().numpy(), *(t.cpu().numpy() for t in outputs[1:])]
        if not batched:
            outputs = [t[0] for t in outputs]
        return tuple(outputs) if return_confidence else outputs[0]

    def predict_both(self, img1: np.ndarray, img2: np.ndarray) -> dict[str, np.ndarray]:
        """Forward and backward flow of one pair of H×W×3 frames at full resolution and their fw-bw occlusion:
        {"flow", "flow_bw", "occ", "occ_bw"} as NumPy arrays (H×W×2 float32, H×W bool)."""
        return flows_as_numpy(*self.flows(as_frames(img1, "img1")[0], as_frames(img2, "img2")[0]))

    def __call__(self, sample: FlowSample) -> dict[str, np.ndarray]:
        """:meth:`predict_both` of a :class:`FlowSample` (what the evaluation calls)."""
        return self.predict_both(sample.img1, sample.img2)
