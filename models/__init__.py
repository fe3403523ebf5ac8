"""Flow networks and their building blocks (torch only): warp, cost volume, IRR-PWC, PWC-Net, FlowNetS/C.

``build_model(arch, width=...)`` with ``arch in ARCHS``. ``width`` multiplies every channel count (not the cost
volume's displacement channels nor the 2 flow channels), so ``width=0.25`` gives a ~16× smaller, much faster model
for CPU presets and tests; ``width=1.0`` is the published network.
Every network maps two B×3×H×W images in [0, 1] to a list of flows: ``flows[0]`` at the input resolution in input
pixels, then the predictions at 1/4, 1/8, 1/16, 1/32, 1/64 (each cropped to ceil(H/s)×ceil(W/s), in pixels of its
own resolution).
"""

from .blocks import FlowNet, resize_flow, upsample_flow
from .builders import ARCHS, PUBLISHED_PARAMS, build_model, count_parameters, flownet_c, flownet_s, irr_pwc, pwc_net
from .correlation import cost_volume, cost_volume_loop, num_displacements
from .flownet import FlowNetC, FlowNetS
from .irr_pwc import IRRPWC
from .pwcnet import PWCNet
from .pyramid import FeaturePyramid
from .warp import warp

__all__ = [
    "ARCHS", "PUBLISHED_PARAMS", "build_model", "count_parameters", "irr_pwc", "pwc_net", "flownet_s", "flownet_c",
    "FlowNet", "IRRPWC", "PWCNet", "FlowNetS", "FlowNetC", "FeaturePyramid",
    "warp", "cost_volume", "cost_volume_loop", "num_displacements", "resize_flow", "upsample_flow",
]
