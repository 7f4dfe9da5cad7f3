"""The learned deblurrer's network: a small U-Net of NAFNet-style blocks (Chen et al., "Simple Baselines for Image
Restoration", ECCV 2022: layer norm, a depth-wise convolution, a *simple gate* instead of an activation, *simplified
channel attention*, a gated feed-forward part, learned residual scales) that predicts a residual on its sRGB input.

Shapes: input ``x [B, 3, H, W]`` float32 sRGB in [0, 1] with ``H`` and ``W`` multiples of :data:`MULTIPLE_OF`
(16; the deblurrer reflect-pads to it); output ``x + residual`` ``[B, 3, H, W]`` (not clipped; the deblurrer clips).
Inside: a pixel unshuffle (2×2 space to depth: the network works at half resolution, which makes a training step
about four times cheaper on a CPU) and a 3×3 convolution to ``width`` channels, ``len(enc_blocks)`` encoder levels
(blocks, then a 2×2 stride-2 convolution doubling the channels), ``middle`` blocks, decoder levels (a 1×1
convolution and a pixel shuffle halving the channels and doubling the size, the encoder's features added, blocks),
a 3×3 convolution to 12 channels and a pixel shuffle back to the full-resolution RGB residual (that last convolution
starts at zero, so a fresh network is the identity). About 1 M parameters at ``width`` 24. Every operation exports
to ONNX with dynamic height and width.
"""

from __future__ import annotations

import torch
from torch import nn

WIDTH = 24
"""Channels at the first level (doubled at each encoder level)."""
ENC_BLOCKS = (1, 1, 2)
"""NAF blocks per encoder level (three levels: the input is downsampled three times)."""
MIDDLE_BLOCKS = 2
DEC_BLOCKS = (1, 1, 1)
SHUFFLE = 2
"""The network works at 1/SHUFFLE of the resolution: a pixel unshuffle (space to depth) first, a pixel shuffle at
the end, so the full-resolution residual is still predicted per pixel."""
MULTIPLE_OF = SHUFFLE * 2 ** len(ENC_BLOCKS)
"""Height and width must be multiples of this (16)."""


class LayerNorm2d(nn.Module):
    """Layer normalisation over the channels of each pixel (``[B, C, H, W]``), with a per-channel scale and shift."""

    def __init__(self, channels: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(1, channels, 1, 1))
        self.bias = nn.Parameter(torch.zeros(1, channels, 1, 1))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mu = x.mean(dim=1, keepdim=True)
        var = ((x - mu) ** 2).mean(dim=1, keepdim=True)
        return (x - mu) / torch.sqrt(var + self.eps) * self.weight + self.bias


class SimpleGate(nn.Module):
    """``[B, 2C, H, W] -> [B, C, H, W]``: the first half of the channels times the second (no activation)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = x.chunk(2, dim=1)
        return a * b


class NAFBlock(nn.Module):
    """``x + β · conv(SCA(gate(dwconv(conv(LN(x))))))``, then ``y + γ · conv(gate(conv(LN(y))))``; β and γ start
    at 0, so a fresh block is the identity."""

    def __init__(self, c: int):
        super().__init__()
        self.norm1 = LayerNorm2d(c)
        self.conv1 = nn.Conv2d(c, 2 * c, 1)
        self.dwconv = nn.Conv2d(2 * c, 2 * c, 3, padding=1, groups=2 * c)
        self.gate = SimpleGate()
        self.sca = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(c, c, 1))  # simplified channel attention
        self.conv2 = nn.Conv2d(c, c, 1)
        self.norm2 = LayerNorm2d(c)
        self.conv3 = nn.Conv2d(c, 2 * c, 1)
        self.conv4 = nn.Conv2d(c, c, 1)
        self.beta = nn.Parameter(torch.zeros(1, c, 1, 1))
        self.gamma = nn.Parameter(torch.zeros(1, c, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.gate(self.dwconv(self.conv1(self.norm1(x))))
        y = x + self.beta * self.conv2(h * self.sca(h))
        return y + self.gamma * self.conv4(self.gate(self.conv3(self.norm2(y))))


class DeblurNet(nn.Module):
    """``forward(x [B, 3, H, W] sRGB in [0, 1]) -> [B, 3, H, W]`` sharp sRGB (see the module docstring)."""

    def __init__(self, width: int = WIDTH, enc_blocks: tuple[int, ...] = ENC_BLOCKS, middle: int = MIDDLE_BLOCKS,
                 dec_blocks: tuple[int, ...] = DEC_BLOCKS, shuffle: int = SHUFFLE):
        super().__init__()
        if len(dec_blocks) != len(enc_blocks):
            raise ValueError("DeblurNet: as many decoder levels as encoder levels")
        s2 = shuffle * shuffle
        self.intro = nn.Sequential(nn.PixelUnshuffle(shuffle), nn.Conv2d(3 * s2, width, 3, padding=1))
        self.encoders, self.downs, self.ups, self.decoders = (nn.ModuleList() for _ in range(4))
        c = width
        for n in enc_blocks:
            self.encoders.append(nn.Sequential(*[NAFBlock(c) for _ in range(n)]))
            self.downs.append(nn.Conv2d(c, 2 * c, 2, stride=2))
            c *= 2
        self.middle = nn.Sequential(*[NAFBlock(c) for _ in range(middle)])
        for n in dec_blocks:
            self.ups.append(nn.Sequential(nn.Conv2d(c, 2 * c, 1, bias=False), nn.PixelShuffle(2)))
            c //= 2
            self.decoders.append(nn.Sequential(*[NAFBlock(c) for _ in range(n)]))
        self.ending = nn.Sequential(nn.Conv2d(width, 3 * s2, 3, padding=1), nn.PixelShuffle(shuffle))
        nn.init.zeros_(self.ending[0].weight)  # a fresh network returns its input: training starts at the input's PSNR
        nn.init.zeros_(self.ending[0].bias)
        self.config = {"width": width, "enc_blocks": list(enc_blocks), "middle": middle,
                       "dec_blocks": list(dec_blocks), "shuffle": shuffle}
        self.multiple_of = shuffle * 2 ** len(enc_blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.intro(x)
        skips = []
        for enc, down in zip(self.encoders, self.downs):
            h = enc(h)
            skips.append(h)
            h = down(h)
        h = self.middle(h)
        for up, dec, skip in zip(self.ups, self.decoders, reversed(skips)):
            h = dec(up(h) + skip)
        return x + self.ending(h)


def parameter_count(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def export_onnx(model: DeblurNet, path, opset: int = 17) -> None:
    """Write ``model`` as ONNX (input ``image [1, 3, H, W]``, output ``sharp [1, 3, H, W]``; height and width
    dynamic, multiples of :data:`MULTIPLE_OF`), atomically (:func:`blurbench.learn.loop.export_onnx`)."""
    from .loop import export_onnx as _export

    _export(model, path, torch.rand(1, 3, 64, 64), "image", "sharp", {2: "height", 3: "width"}, opset=opset)
