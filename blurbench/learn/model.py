"""The learned detector's network: a small fully convolutional CNN that maps an sRGB image of any size to one
sharpness score (higher = sharper; a logit: above 0 the network calls the image sharp).

Shapes: input ``x [B, 3, H, W]`` float32 sRGB in [0, 1]; output ``[B]``. Inside: luma (the panel's grey
weights), contrast normalisation over the image (:data:`blurbench.metrics.learned.CONTRAST_EPS`), five 3×3
convolutions (1→8 at full resolution, then stride 2: 16, 32, 64, 96 channels), a 1×1 head giving a score map and
an attention map, and attention-weighted global pooling (softmax over positions): flat regions, which carry no
evidence of blur, can be given little weight. About 80 k parameters; ~0.09 GMAC at 320×240.
"""

from __future__ import annotations

import torch
from torch import nn

from ..metrics.learned import CONTRAST_EPS, INPUT_LUMA_WEIGHTS

CHANNELS = (8, 16, 32, 64, 96)
"""Output channels of the five 3×3 convolutions (the first at full resolution, the others with stride 2)."""


class SharpnessNet(nn.Module):
    """``forward(x [B, 3, H, W] sRGB in [0, 1]) -> [B]`` sharpness logits (see the module docstring)."""

    def __init__(self, channels: tuple[int, ...] = CHANNELS):
        super().__init__()
        self.register_buffer("luma", torch.tensor(INPUT_LUMA_WEIGHTS, dtype=torch.float32).view(1, 3, 1, 1))
        layers: list[nn.Module] = []
        c_in = 1
        for k, c in enumerate(channels):
            layers += [nn.Conv2d(c_in, c, 3, stride=1 if k == 0 else 2, padding=1), nn.ReLU(inplace=True)]
            c_in = c
        self.body = nn.Sequential(*layers)
        self.head = nn.Conv2d(c_in, 2, 1)  # channel 0: local score, channel 1: attention logit

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W]`` sRGB -> ``[B, 1, H, W]`` contrast-normalised luma."""
        y = (x * self.luma).sum(dim=1, keepdim=True)
        mu = y.mean(dim=(2, 3), keepdim=True)
        sd = ((y - mu) ** 2).mean(dim=(2, 3), keepdim=True).sqrt()
        return (y - mu) / (sd + CONTRAST_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.head(self.body(self.normalise(x)))  # [B, 2, h, w]
        score = h[:, 0].flatten(1)
        weight = torch.softmax(h[:, 1].flatten(1), dim=1)
        return (score * weight).sum(dim=1)


def parameter_count(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def export_onnx(model: SharpnessNet, path, opset: int = 17) -> None:
    """Write ``model`` as ONNX (input ``image [1, 3, H, W]``, output ``score [1]``; height and width dynamic),
    atomically, with the TorchScript exporter (no onnxscript needed): :func:`blurbench.learn.loop.export_onnx`."""
    from .loop import export_onnx as _export

    _export(model, path, torch.rand(1, 3, 64, 64), "image", "score", {}, opset=opset)
