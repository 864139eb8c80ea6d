"""The confidence scorer's network: per-pixel features of a flow -> log of the Laplace scale of its error.

Imports torch at the top: import this module only where the network is built (:func:`nfvo.flow.confidence.
load_confidence`, the training).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from nfvo.flow.confidence.features import FEATURES

LOG_B_MIN, LOG_B_MAX = math.log(0.01), math.log(100.0)


class ConfidenceNet(nn.Module):
    """A three-scale U-Net (full, 1/2, 1/4 resolution): features (B, C, H, W) of
    :func:`nfvo.flow.confidence.features.flow_features` -> log b (B, 1, H, W), b in pixels of n.g error."""

    def __init__(self, channels: int = len(FEATURES), width: int = 16):
        super().__init__()
        c1, c2, c3 = width, width * 3 // 2, width * 2
        self.stem = nn.Conv2d(channels, c1, 3, 1, 1)
        self.down1 = nn.Conv2d(c1, c2, 3, 2, 1)
        self.mid1 = nn.Conv2d(c2, c2, 3, 1, 1)
        self.down2 = nn.Conv2d(c2, c3, 3, 2, 1)
        self.mid2 = nn.Conv2d(c3, c3, 3, 1, 2, dilation=2)
        self.up2 = nn.Conv2d(c2 + c3, c2, 3, 1, 1)
        self.up1 = nn.Conv2d(c1 + c2, c1, 3, 1, 1)
        self.head = nn.Conv2d(c1, 1, 1)

    def forward(self, x):
        h, w = x.shape[-2:]
        f1 = F.relu(self.stem(x))
        f2 = F.relu(self.mid1(F.relu(self.down1(f1))))
        f3 = F.relu(self.mid2(F.relu(self.down2(f2))))
        u2 = F.interpolate(f3, size=f2.shape[-2:], mode="bilinear", align_corners=False)
        u2 = F.relu(self.up2(torch.cat([f2, u2], 1)))
        u1 = F.interpolate(u2, size=(h, w), mode="bilinear", align_corners=False)
        u1 = F.relu(self.up1(torch.cat([f1, u1], 1)))
        return self.head(u1).clamp(LOG_B_MIN, LOG_B_MAX)


def make_net(width: int = 16) -> ConfidenceNet:
    """A fresh :class:`ConfidenceNet` over all of ``FEATURES``, ``width`` channels at full resolution."""
    return ConfidenceNet(len(FEATURES), width)
