"""Feature pyramid of the PWC-type networks: 6 levels, each halving the resolution."""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

from .blocks import conv, scaled

__all__ = ["PYRAMID_CHANNELS", "FeaturePyramid"]

PYRAMID_CHANNELS = (16, 32, 64, 96, 128, 192)


class FeaturePyramid(nn.Module):
    """Level l (1..6) is at 1/2^l resolution: a stride-2 3×3 conv then (convs_per_level - 1) 3×3 convs, leaky ReLU."""

    def __init__(self, channels: Sequence[int] = PYRAMID_CHANNELS, *, width: float = 1.0, convs_per_level: int = 2,
                 in_channels: int = 3):
        super().__init__()
        if convs_per_level < 1:
            raise ValueError(f"convs_per_level must be >= 1, got {convs_per_level!r}")
        self.channels = tuple(scaled(c, width) for c in channels)
        self.levels = nn.ModuleList()
        c_in = in_channels
        for c in self.channels:
            layers = [conv(c_in, c, stride=2)] + [conv(c, c) for _ in range(convs_per_level - 1)]
            self.levels.append(nn.Sequential(*layers))
            c_in = c

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Features of every level, finest (1/2) first."""
        feats = []
        for level in self.levels:
            x = level(x)
            feats.append(x)
        return feats
