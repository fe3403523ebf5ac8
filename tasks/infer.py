"""Inference with a trained checkpoint: flow, and the model's own fw-bw occlusion / confidence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from models import build_model
from tasks import checkpoint as ckpt
from tasks.errors import CheckpointError, DataError
from tasks.occlusion import fb_occlusion
from tasks.sample import FlowSample
from tasks.train import choose_device, predict_pair


def to_tensor(img: np.ndarray, device: torch.device) -> torch.Tensor:
    """H×W×3 float image → 1×3×H×W tensor."""
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None].to(device)


def load_flow_model(path: str | Path, *, device: torch.device) -> tuple[torch.nn.Module, dict]:
    """The network stored in a checkpoint (arch and width from its metadata), in eval mode on ``device``."""
    state_dict, extra = ckpt.load_model_weights(path)
    arch, width = extra.get("arch"), extra.get("width")
    if arch is None or width is None:
        raise CheckpointError(f"checkpoint {path} does not say which network it holds (no 'arch'/'width' in its "
                              f"metadata); it was not written by distillflow")
    try:
        model = build_model(str(arch), width=float(width))
    except (ValueError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {path} names a network this package cannot build (arch {arch!r}, width "
                              f"{width!r}: {exc}); it was written by another version or program, or edited") from None
    try:
        model.load_state_dict(state_dict)
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {path} does not fit the network {arch} (width {width}): {exc}") from None
    return model.to(device).eval(), extra


class FlowPredictor:
    """Callable on a :class:`FlowSample`: returns {"flow", "flow_bw", "occ", "occ_bw"} as NumPy arrays."""

    def __init__(self, checkpoint: str | Path, *, device: str = "auto", alpha1: float = 0.01, alpha2: float = 0.5):
        self.device = choose_device(device)
        self.model, self.extra = load_flow_model(checkpoint, device=self.device)
        self.input_norm = self.extra.get("input_norm", "unit")
        self.alpha1, self.alpha2 = alpha1, alpha2

    @torch.no_grad()
    def predict(self, img1: np.ndarray, img2: np.ndarray) -> dict[str, np.ndarray]:
        """Forward and backward flow of one pair at full resolution, and their fw-bw occlusion."""
        if img1.shape != img2.shape:
            raise DataError(f"the two frames have different sizes {img1.shape[:2]} and {img2.shape[:2]}; "
                            f"both frames of a pair must have the same height and width")
        min_size = getattr(self.model, "min_size", 1)
        if min(img1.shape[:2]) < min_size:
            raise DataError(f"frames of {img1.shape[1]}×{img1.shape[0]} are smaller than this network's minimum "
                            f"side of {min_size} pixels; upscale the frames or use larger images")
        a, b = to_tensor(img1, self.device), to_tensor(img2, self.device)
        fw, bw = predict_pair(self.model, a, b, input_norm=self.input_norm, both=True)
        occ_fw, occ_bw = fb_occlusion(fw[0], bw[0], alpha1=self.alpha1, alpha2=self.alpha2)
        as_np = lambda t: t[0].permute(1, 2, 0).float().cpu().numpy()  # noqa: E731
        return {"flow": as_np(fw[0]), "flow_bw": as_np(bw[0]),
                "occ": as_np(occ_fw)[..., 0] > 0.5, "occ_bw": as_np(occ_bw)[..., 0] > 0.5}

    def __call__(self, sample: FlowSample) -> dict[str, np.ndarray]:
        return self.predict(sample.img1, sample.img2)
