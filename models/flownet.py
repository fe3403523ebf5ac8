"""FlowNetS and FlowNetC (Dosovitskiy et al. 2015): conv encoder to 1/64, then the refinement decoder.

Refinement (both variants), for level l = 5 .. 2 with e_l the encoder features at 1/2^l:
    w_6 = head_6(e_6);  x_6 = e_6
    x_l = [e_l, lrelu(deconv_l(x_{l+1})), upflow_l(w_{l+1})];  w_l = head_l(x_l)
``upflow_l`` is a learned 2→2 transposed conv initialised to bilinear 2× upsampling times 2 (pixels of level l).
Every w_l is in pixels of its own level; w_2 (1/4) is upsampled to the input size.
Width 1: FlowNetS 38.68 M parameters (published 38.7 M), FlowNetC 39.18 M (published 39.2 M).
FlowNetC correlates the 1/8 features over ±20 px with displacement stride 2 (21² = 441 channels), as the original.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .blocks import LEAKY_SLOPE, FlowNet, bilinear_upsampling_kernel, conv, deconv, flow_head, init_weights, scaled
from .correlation import cost_volume, num_displacements

__all__ = ["FlowNetS", "FlowNetC", "RefinementDecoder"]


class RefinementDecoder(nn.Module):
    """FlowNet's upconvolution decoder over encoder features at 1/4 .. 1/64 (channels finest first)."""

    def __init__(self, enc_channels: tuple[int, int, int, int, int], *, width: float = 1.0):
        super().__init__()
        e2, e3, e4, e5, e6 = enc_channels
        d5, d4, d3, d2 = (scaled(c, width) for c in (512, 256, 128, 64))
        # x_l channel counts: x_6 = e6, x_l = e_l + d_l + 2
        x6, x5, x4, x3, x2 = e6, e5 + d5 + 2, e4 + d4 + 2, e3 + d3 + 2, e2 + d2 + 2
        self.deconvs = nn.ModuleList([deconv(x6, d5), deconv(x5, d4), deconv(x4, d3), deconv(x3, d2)])
        self.heads = nn.ModuleList([flow_head(c) for c in (x6, x5, x4, x3, x2)])  # coarsest first
        self.upflows = nn.ModuleList(nn.ConvTranspose2d(2, 2, 4, stride=2, padding=1) for _ in range(4))

    def reset_upflows(self) -> None:
        """Initialise the flow upsamplers to bilinear 2× with the vectors doubled."""
        with torch.no_grad():
            for up in self.upflows:
                up.weight.copy_(bilinear_upsampling_kernel(2, scale=2.0))
                up.bias.zero_()

    def forward(self, enc: list[torch.Tensor]) -> list[torch.Tensor]:
        """enc = [e_2, .., e_6]; returns flows at 1/4 .. 1/64 (finest first)."""
        x = enc[4]
        flow = self.heads[0](x)
        flows = [flow]
        for i in range(4):  # levels 5, 4, 3, 2
            x = torch.cat([enc[3 - i], self.deconvs[i](x), self.upflows[i](flow)], dim=1)
            flow = self.heads[i + 1](x)
            flows.append(flow)
        return flows[::-1]


def _encoder_tail(c_in: int, width: float) -> nn.ModuleList:
    """Encoder after 1/8: [conv3_1, conv4 + conv4_1, conv5 + conv5_1, conv6 + conv6_1]."""
    c3, c4, c5, c6 = (scaled(c, width) for c in (256, 512, 512, 1024))
    return nn.ModuleList([
        conv(c_in, c3),
        nn.Sequential(conv(c3, c4, stride=2), conv(c4, c4)),
        nn.Sequential(conv(c4, c5, stride=2), conv(c5, c5)),
        nn.Sequential(conv(c5, c6, stride=2), conv(c6, c6)),
    ])


class FlowNetS(FlowNet):
    """FlowNetSimple: both images stacked as 6 input channels; ``width`` multiplies every channel count."""

    arch = "flownets"
    multiple = 64
    min_size = 32

    def __init__(self, *, width: float = 1.0):
        super().__init__(width=width)
        c1, c2, c3 = (scaled(c, self.width) for c in (64, 128, 256))
        self.conv1 = conv(6, c1, kernel=7, stride=2)
        self.conv2 = conv(c1, c2, kernel=5, stride=2)
        self.conv3 = conv(c2, c3, kernel=5, stride=2)
        self.tail = _encoder_tail(c3, self.width)
        self.decoder = RefinementDecoder((c2, scaled(256, self.width), scaled(512, self.width),
                                          scaled(512, self.width), scaled(1024, self.width)), width=self.width)
        init_weights(self)
        self.decoder.reset_upflows()

    def predict(self, img1: torch.Tensor, img2: torch.Tensor) -> list[torch.Tensor]:
        """Flows at 1/4 .. 1/64 on padded inputs (finest first), each in pixels of its level."""
        e2 = self.conv2(self.conv1(torch.cat([img1, img2], dim=1)))
        x = self.conv3(e2)
        enc = [e2]
        for block in self.tail:
            x = block(x)
            enc.append(x)
        return self.decoder(enc)


class FlowNetC(FlowNet):
    """FlowNetCorr: shared 3-conv tower per image, correlation at 1/8, then FlowNetS's encoder tail and decoder."""

    arch = "flownetc"
    multiple = 64
    min_size = 32

    def __init__(self, *, width: float = 1.0, max_displacement: int = 20, corr_stride: int = 2):
        super().__init__(width=width, max_displacement=max_displacement, corr_stride=corr_stride)
        self.max_displacement, self.corr_stride = max_displacement, corr_stride
        n_corr = num_displacements(max_displacement=max_displacement, stride=corr_stride)
        c1, c2, c3, redir = (scaled(c, self.width) for c in (64, 128, 256, 32))
        self.tower = nn.Sequential(conv(3, c1, kernel=7, stride=2), conv(c1, c2, kernel=5, stride=2))
        self.conv3 = conv(c2, c3, kernel=5, stride=2)
        self.redir = conv(c3, redir, kernel=1)
        self.tail = _encoder_tail(n_corr + redir, self.width)
        self.decoder = RefinementDecoder((c2, scaled(256, self.width), scaled(512, self.width),
                                          scaled(512, self.width), scaled(1024, self.width)), width=self.width)
        init_weights(self)
        self.decoder.reset_upflows()

    def predict(self, img1: torch.Tensor, img2: torch.Tensor) -> list[torch.Tensor]:
        """Flows at 1/4 .. 1/64 on padded inputs (finest first), each in pixels of its level."""
        b = img1.shape[0]
        e2 = self.tower(torch.cat([img1, img2], dim=0))
        e3 = self.conv3(e2)
        a, c = e3[:b], e3[b:]
        cv = cost_volume(a, c, max_displacement=self.max_displacement, stride=self.corr_stride)
        x = torch.cat([F.leaky_relu(cv, LEAKY_SLOPE), self.redir(a)], dim=1)
        enc = [e2[:b]]
        for block in self.tail:
            x = block(x)
            enc.append(x)
        return self.decoder(enc)
