"""Frame statistics appended to the classifier's pooled vector; the novelty monitor reads them.

Two kinds, because each misses what the other catches (docs/results/novelty-style.md):
- style statistics: per-channel mean and std of early RGB backbone maps. They flag a scene
  the detectors were trained on but the classifier was not (paper protocol), and a new camera
  on the real samples, but a fog the backbone never saw falls inside snow.
- image statistics: per-channel mean and std of the RGB image and the log variance of its
  Laplacian (contrast, colour cast, blur: what weather and light change first). They need no
  backbone, so they still flag that fog.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

IMAGE_STATS = 7  # 3 channel means, 3 channel stds, log Laplacian variance of the luma
_LUMA = (0.299, 0.587, 0.114)  # ITU-R BT.601, as OpenCV's RGB2GRAY
_LAPLACIAN = ((0.0, 1.0, 0.0), (1.0, -4.0, 1.0), (0.0, 1.0, 0.0))  # OpenCV's ksize=1 kernel


def style_statistics(maps: list[torch.Tensor]) -> list[torch.Tensor]:
    """Per map: channel means (B, C) and channel stds (B, C), in order."""
    out = []
    for m in maps:
        out += [m.mean(dim=(2, 3)), m.float().std(dim=(2, 3), correction=0).to(m.dtype)]
    return out


def image_statistics(rgb: torch.Tensor) -> torch.Tensor:
    """rgb (B, 3, H, W) in [0, 1] -> (B, IMAGE_STATS) float32."""
    rgb = rgb.float()
    luma = (rgb * rgb.new_tensor(_LUMA).view(1, 3, 1, 1)).sum(1, keepdim=True)
    lap = F.conv2d(luma, rgb.new_tensor(_LAPLACIAN).view(1, 1, 3, 3))
    sharp = torch.log(lap.var(dim=(2, 3), correction=0) + 1e-6)
    return torch.cat([rgb.mean(dim=(2, 3)), rgb.std(dim=(2, 3), correction=0), sharp], 1)
