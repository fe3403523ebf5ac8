"""The weights-only ``model.pt`` format (``format`` = ``"distillflow-model-1"``): one ``torch.save`` dict that
``torch.load(weights_only=True)`` reads, with everything needed to use the weights and nothing needed to train on::

    {"format", "arch", "width", "input_norm", "alpha1", "alpha2", "distillflow_version", "torch_version",
     "source": {"path", "step", "stage", "config_hash"}, "sha256", "model": state_dict}

plus ``levels`` for an irr_pwc of fewer pyramid levels than the paper's 6 (``model.levels``; absent = 6).

``sha256`` is :func:`weights_sha256` of ``model``: the file carries its own check, so it is loaded with no sidecar
(a copied file whose tensors changed is refused)."""

from __future__ import annotations

import hashlib
import io
import os

import torch

from ... import __version__
from ..errors import CheckpointError
from .storage import locate

MODEL_FORMAT = "distillflow-model-1"
#: the name of the weights-only model file a stage leaves in its folder when it finishes
MODEL_FILE = "model.pt"
_REQUIRED = ("format", "arch", "width", "input_norm", "sha256", "model")
#: the pyramid levels of a network whose file does not say (the paper's IRR-PWC)
DEFAULT_LEVELS = 6


def weights_sha256(state_dict: dict) -> str:
    """sha256 over every tensor's name, dtype, shape and bytes, in key order (independent of the file's layout)."""
    h = hashlib.sha256()
    for key in sorted(state_dict):
        value = state_dict[key]
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"model weights hold a {type(value).__name__} at {key!r}, not a tensor")
        t = value.detach().to("cpu").contiguous()
        h.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def network_options(meta: dict) -> dict:
    """The keyword options beyond arch and width that rebuild the network a checkpoint's ``extra`` or a model
    file's record describes: ``levels`` when it is not the paper's 6 (files without it hold 6-level networks)."""
    levels = int(meta.get("levels") or DEFAULT_LEVELS)
    return {} if levels == DEFAULT_LEVELS else {"levels": levels}


def model_record(state_dict: dict, *, arch: str, width: float, input_norm: str, alpha1: float = 0.01,
                 alpha2: float = 0.5, source: dict | None = None, levels: int = DEFAULT_LEVELS) -> dict:
    """The dict stored in a ``model.pt``: the weights (on the CPU), their convention and their hash."""
    weights = {k: v.detach().to("cpu").clone() for k, v in state_dict.items()}
    return {"format": MODEL_FORMAT, "arch": str(arch), "width": float(width), "input_norm": str(input_norm),
            "alpha1": float(alpha1), "alpha2": float(alpha2), "distillflow_version": __version__,
            "torch_version": str(torch.__version__), "source": dict(source or {}),
            "sha256": weights_sha256(weights), "model": weights, **network_options({"levels": levels})}


def save_model_file(dest: str | os.PathLike, record: dict) -> str:
    """Write a :func:`model_record` to ``dest`` (a path or URI) atomically; returns its location."""
    fs, location = locate(dest)
    buf = io.BytesIO()
    torch.save(record, buf)
    fs.makedirs()
    return fs.write_bytes_atomic(location, buf.getvalue())


def check_model_record(record: dict, location: str) -> dict:
    """``record`` if it is a complete model file whose weights match its hash, else CheckpointError naming it."""
    missing = [key for key in _REQUIRED if key not in record]
    if missing:
        raise CheckpointError(f"model file {location} lacks {missing}; write it again with `distillflow export`")
    actual = weights_sha256(record["model"])
    if actual != record["sha256"]:
        raise CheckpointError(f"model file {location} is damaged: its weights hash to {actual[:16]}… but the file "
                              f"records {str(record['sha256'])[:16]}…; copy it again or export it again from its "
                              f"checkpoint")
    return record
