"""IRR-PWC: PWC-Net with one flow decoder and one context network shared by every pyramid level (Hur & Roth 2019).

Per level l = 6 .. 2 (1/64 .. 1/4 resolution, stride s_l = 2^l), with u the flow so far (zero at level 6) in
*normalised* units, u = full-resolution pixels × FLOW_SCALE, so the shared decoder sees the same magnitudes at
every level (IRR's ``div_flow``):
    u     = up2(u_{l+1})                                   (bilinear, no rescaling: units do not change)
    cv    = lrelu(cost_volume(f1_l, warp(f2_l, u / (FLOW_SCALE·s_l))))   (±4 px, 81 channels)
    x     = [cv, conv1x1_l(f1_l), u]                       (1×1 conv brings f1_l to the common width, 32)
    feat, du = decoder(x);          u = u + du             (shared DenseNet-style decoder)
    u     = u + context([feat, u])                         (shared dilated context network)
The level-2 flow (u / (FLOW_SCALE·4) pixels of that level) is upsampled 4× to the input resolution.

Parameter count (width 1): 3.34 M (3,335,434). The published 6.36 M of IRR-PWC also counts its occlusion
decoder, occlusion context network, and the bilateral flow/occlusion refinement and occlusion upsampling layers.
DistillFlow takes occlusion from the forward-backward check instead, so those heads are left out (flow branch only).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from .blocks import LEAKY_SLOPE, ContextNetwork, DenseDecoder, FlowNet, conv, init_weights, scaled
from .correlation import cost_volume, num_displacements
from .pyramid import PYRAMID_CHANNELS, FeaturePyramid
from .warp import warp

__all__ = ["IRRPWC", "FLOW_SCALE", "LEVELS"]

#: flow inside the shared decoder, per full-resolution pixel (IRR-PWC's div_flow = 0.05)
FLOW_SCALE = 0.05
#: the pyramid depths the decoder can start from: 6 (the paper's, 1/64) down to 3 (1/8); the finest is always 1/4
LEVELS = (3, 4, 5, 6)


class IRRPWC(FlowNet):
    """IRR-PWC flow network; ``width`` multiplies every channel count except the 81 cost-volume channels."""

    arch = "irr_pwc"
    multiple = 64
    min_size = 32

    def __init__(self, *, width: float = 1.0, pyramid_channels: Sequence[int] = PYRAMID_CHANNELS,
                 common_channels: int = 32, max_displacement: int = 4, convs_per_level: int = 2, levels: int = 6):
        super().__init__(width=width, pyramid_channels=tuple(pyramid_channels), common_channels=common_channels,
                         max_displacement=max_displacement, convs_per_level=convs_per_level, levels=levels)
        if len(pyramid_channels) != 6:
            raise ValueError(f"pyramid_channels needs 6 levels, got {tuple(pyramid_channels)}")
        if levels not in LEVELS:
            raise ValueError(f"levels must be one of {LEVELS} (the coarsest pyramid level the decoder starts at), "
                             f"got {levels!r}")
        self.max_displacement, self.levels = max_displacement, levels
        self.multiple = 2 ** levels  # the coarsest level's stride: inputs are padded to a multiple of it
        n_corr = num_displacements(max_displacement=max_displacement)
        common = scaled(common_channels, self.width)
        self.pyramid = FeaturePyramid(pyramid_channels[:levels], width=self.width, convs_per_level=convs_per_level)
        # one 1×1 conv per used level (2..6), index 0 = level 2
        self.reduce = nn.ModuleList(conv(c, common, kernel=1) for c in self.pyramid.channels[1:])
        self.decoder = DenseDecoder(n_corr + common + 2, width=self.width)
        self.context = ContextNetwork(self.decoder.out_channels + 2, width=self.width)
        init_weights(self)

    def predict(self, img1: torch.Tensor, img2: torch.Tensor) -> list[torch.Tensor]:
        """Flows at levels 2..6 on padded inputs (finest first), each in pixels of its level."""
        b = img1.shape[0]
        feats = self.pyramid(torch.cat([img1, img2], dim=0))
        u = None  # the shared decoder's flow: full-resolution pixels × FLOW_SCALE, the same units at every level
        preds = []
        for level in range(self.levels - 1, 0, -1):  # pyramid index 5 = level 6 (1/64) ... 1 = level 2 (1/4)
            f1, f2 = feats[level][:b], feats[level][b:]
            stride = 2 ** (level + 1)
            if u is None:
                u = f1.new_zeros(b, 2, *f1.shape[-2:], dtype=torch.float32)  # accumulated in float32 (autocast)
                f2w = f2
            else:
                u = F.interpolate(u, size=f1.shape[-2:], mode="bilinear", align_corners=False)
                f2w, _ = warp(f2, u / (FLOW_SCALE * stride))
            cv = F.leaky_relu(cost_volume(f1, f2w, max_displacement=self.max_displacement), LEAKY_SLOPE)
            feat, delta = self.decoder(torch.cat([cv, self.reduce[level - 1](f1), u.to(cv.dtype)], dim=1))
            u = u + delta.float()
            u = u + self.context(torch.cat([feat, u.to(feat.dtype)], dim=1)).float()
            preds.append(u / (FLOW_SCALE * stride))
        return preds[::-1]
