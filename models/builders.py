"""Model registry: build a flow network by name, count its parameters."""

from __future__ import annotations

import torch.nn as nn

from .blocks import FlowNet
from .flownet import FlowNetC, FlowNetS
from .irr_pwc import IRRPWC
from .pwcnet import PWCNet

__all__ = ["ARCHS", "PUBLISHED_PARAMS", "build_model", "irr_pwc", "pwc_net", "flownet_s", "flownet_c",
           "count_parameters"]

ARCHS = ("irr_pwc", "pwc", "flownets", "flownetc")

# Parameter counts published with each network (width 1.0). IRR-PWC's figure includes occlusion heads that this
# package leaves out; see models/irr_pwc.py.
PUBLISHED_PARAMS = {"irr_pwc": 6.36e6, "pwc": 8.75e6, "flownets": 38.7e6, "flownetc": 39.2e6}


def irr_pwc(**kw) -> IRRPWC:
    """IRR-PWC (the default DistillFlow backbone)."""
    return IRRPWC(**kw)


def pwc_net(**kw) -> PWCNet:
    """PWC-Net with a separate decoder per level."""
    return PWCNet(**kw)


def flownet_s(**kw) -> FlowNetS:
    """FlowNetS (images stacked on the channel axis)."""
    return FlowNetS(**kw)


def flownet_c(**kw) -> FlowNetC:
    """FlowNetC (correlation of the two images' 1/8 features)."""
    return FlowNetC(**kw)


_BUILDERS = {"irr_pwc": irr_pwc, "pwc": pwc_net, "flownets": flownet_s, "flownetc": flownet_c}


def build_model(arch: str, *, width: float = 1.0, **kw) -> FlowNet:
    """Network ``arch`` (one of ARCHS); ``width`` multiplies every channel count, other options go to its class."""
    if arch not in _BUILDERS:
        raise ValueError(f"unknown model arch {arch!r}; choose one of {', '.join(ARCHS)}")
    return _BUILDERS[arch](width=width, **kw)


def count_parameters(model: nn.Module, *, trainable_only: bool = False) -> int:
    """Number of scalar parameters (all of them, or only those with requires_grad)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
