"""The Blur Proposal Network (BPN; BRIEF §4, after BAGS — Peng et al., "BAGS: Blur Agnostic Gaussian Splatting
through Multi-Scale Kernel Modeling", ECCV 2024): a small CNN that proposes, per pixel, how the camera blurred
the map's sharp render, so that deblurred and failed keyframes can be compared with their observation without
the residual blur (motion or defocus) leaking into the Gaussians.

Per pixel ``x`` of a render the network predicts a ``K x K`` kernel ``h(x)`` (softmax over its ``K²`` logits) and a
mask ``m(x)`` (sigmoid) and the keyframe is predicted as

    C_out(x) = (1 − m(x)) · C(x) + m(x) · Σ_d h_d(x) · C(x + d)

with ``C`` the render **in linear light**: blur is an average of light over the exposure / the lens aperture, so the
kernel averages linear radiance, never sRGB codes (the callers convert; :class:`blurbench.slam.mapping.Mapper`).

Inputs (per pixel): the rendered linear RGB, the rendered depth divided by its largest value in the image (0 where
nothing was rendered), a learned embedding of the keyframe (``embedding_dim``, one per keyframe, broadcast over the
image) and a Fourier positional encoding of the pixel coordinates (``sin, cos`` of ``2^k·π·x``, ``2^k·π·y``,
``x, y ∈ [−1, 1]``, ``k < frequencies``). The render and depth enter detached: the network reads them to propose a
kernel, the Gaussians get their gradient only through ``C`` in the blur itself. Layers: a 3×3 convolution of the
RGB-D (replicate padding) plus 1×1 maps of the positional encoding and the embedding, ReLU, a 1×1 layer, ReLU, then
1×1 heads for the kernel logits and the mask. The embedding's term is a per-image constant, so it costs one matrix
product, not one per pixel. The network runs at ``1/downsample`` of the render's resolution (``bpn_downsample``,
default 2: the inputs averaged over 2×2 pixels) and its kernels (nearest: each serves its 2×2 pixels) and mask
(bilinear) are brought to every pixel, where the kernels are applied (:func:`apply_pixel_kernels`). Measured on one
thread of this (shared) machine at 160×120, ``K = 9``, forward + backward: ~40 ms per call, against ~350 ms for a
full-resolution network with ``F.unfold`` kernels; a blur's kernel field is smooth at the 2-pixel scale anyway.

**Coarse to fine.** The kernel size grows 3 → 5 → 9 (``MappingConfig.bpn_kernel_sizes``) with the mapping
iterations a keyframe has had (``bpn_switch_iterations``, authors 30 and 50). The head predicts the logits of the
largest kernel; a size ``K`` uses the central ``K x K`` of them, so a switch keeps what the smaller kernel had learned
and starts the new outer taps from their initial logit. BRIEF's ¼ / ½ / full resolution per stage is simplified:
every stage runs at the mapping resolution, because the map is rendered and compared at that one resolution in the
mapper (a coarse stage would need renders at ¼ size and a second loss, for a keyframe that gets ~30 iterations).

**Initial state.** The head weights start at zero, the kernel logits uniform and the mask at ``sigmoid(−4.6) ≈ 0.01``:
the BPN starts within 1 % of the identity everywhere, and Adam (step sizes independent of the gradient's scale) opens
the mask where blurring the render lowers the loss. Weights are drawn from a generator seeded by ``seed`` (torch's
global random state is left untouched): two runs of one configuration build one network.

Shapes: ``rgb_linear [H, W, 3]``, ``depth [H, W]`` (metres), ``embedding [D]``; float32 on the network's device
(CPU or CUDA alike).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

MASK_INIT_LOGIT = -4.6
"""Initial mask logit: ``sigmoid(−4.6) ≈ 0.0100``."""


def kernel_size_at(iterations: int, kernel_sizes: tuple[int, ...], switch_iterations: tuple[int, ...]) -> int:
    """The kernel size of a keyframe that has had ``iterations`` mapping iterations (coarse to fine)."""
    k = kernel_sizes[0]
    for size, at in zip(kernel_sizes[1:], switch_iterations):
        if iterations >= at:
            k = size
    return int(k)


def positional_encoding(height: int, width: int, frequencies: int, device=None) -> torch.Tensor:
    """``[4·frequencies, H, W]``: ``sin, cos`` of ``2^k·π·x`` and ``2^k·π·y`` at the pixel centres, ``x, y`` in
    ``[−1, 1]``."""
    ys = torch.linspace(-1.0, 1.0, height, device=device)
    xs = torch.linspace(-1.0, 1.0, width, device=device)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    out = []
    for k in range(int(frequencies)):
        f = (2.0 ** k) * math.pi
        out += [torch.sin(f * xx), torch.cos(f * xx), torch.sin(f * yy), torch.cos(f * yy)]
    if not out:
        return torch.zeros(0, height, width, device=device)
    return torch.stack(out)


class _PixelKernels(torch.autograd.Function):
    """``out[c, y, x] = Σ_k w[k, y, x] · P[c, y + dy_k, x + dx_k]`` over the ``K²`` offsets of a padded image ``P``:
    one multiply-add of two ``[3, H, W]`` views per offset, forward and backward, instead of the ``[3·K², H·W]``
    patch matrix of ``F.unfold`` (the same sums, ~5x faster here at ``K = 9``; the reference is
    :func:`apply_pixel_kernels_reference`, compared in the tests with gradients)."""

    @staticmethod
    def forward(ctx, padded, weights, kernel_size: int):  # padded [3, H + K − 1, W + K − 1], weights [K², H, W]
        H, W = weights.shape[1:]
        out = padded.new_zeros(3, H, W)
        for k in range(kernel_size * kernel_size):
            dy, dx = divmod(k, kernel_size)
            out.addcmul_(padded[:, dy:dy + H, dx:dx + W], weights[k][None])
        ctx.save_for_backward(padded, weights)
        ctx.kernel_size = kernel_size
        return out

    @staticmethod
    def backward(ctx, grad):  # grad [3, H, W]
        padded, weights = ctx.saved_tensors
        K = ctx.kernel_size
        H, W = weights.shape[1:]
        grad = grad.contiguous()
        g_pad = torch.zeros_like(padded) if ctx.needs_input_grad[0] else None
        g_w = torch.empty_like(weights) if ctx.needs_input_grad[1] else None
        for k in range(K * K):
            dy, dx = divmod(k, K)
            if g_w is not None:  # Σ over the 3 channels without a reduction kernel
                win = padded[:, dy:dy + H, dx:dx + W]
                torch.mul(grad[0], win[0], out=g_w[k])
                g_w[k].addcmul_(grad[1], win[1]).addcmul_(grad[2], win[2])
            if g_pad is not None:
                g_pad[:, dy:dy + H, dx:dx + W].addcmul_(grad, weights[k][None])
        return g_pad, g_w, None


def _padded(rgb_linear: torch.Tensor, kernel_size: int) -> torch.Tensor:
    r = kernel_size // 2
    x = rgb_linear.permute(2, 0, 1)[None]
    return (F.pad(x, (r, r, r, r), mode="replicate") if r else x)[0]


def apply_pixel_kernels(rgb_linear: torch.Tensor, weights: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """``C ⊗ h``: each pixel the weighted sum of its ``K x K`` neighbourhood (edges replicated).

    rgb_linear: ``[H, W, 3]``; weights: ``[K², H, W]`` (row-major over the window, summing to 1 per pixel).
    Returns ``[H, W, 3]``."""
    return _PixelKernels.apply(_padded(rgb_linear, kernel_size), weights, int(kernel_size)).permute(1, 2, 0)


def apply_pixel_kernels_reference(rgb_linear: torch.Tensor, weights: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """:func:`apply_pixel_kernels` through ``F.unfold`` (the reference of the fast path)."""
    H, W, _ = rgb_linear.shape
    cols = F.unfold(_padded(rgb_linear, kernel_size)[None], kernel_size).view(3, kernel_size * kernel_size, H, W)
    return (cols * weights[None]).sum(1).permute(1, 2, 0)


class BlurProposalNetwork(nn.Module):
    """The BPN (module docstring). ``max_kernel``: the largest kernel size the head predicts logits for."""

    def __init__(self, embedding_dim: int = 32, hidden: int = 32, frequencies: int = 4, max_kernel: int = 9,
                 seed: int = 0, downsample: int = 2):
        super().__init__()
        if max_kernel < 1 or max_kernel % 2 == 0:
            raise ValueError(f"BlurProposalNetwork: max_kernel must be odd and >= 1, got {max_kernel}")
        if downsample < 1:
            raise ValueError(f"BlurProposalNetwork: downsample must be >= 1, got {downsample}")
        self.downsample = int(downsample)
        self.embedding_dim, self.hidden = int(embedding_dim), int(hidden)
        self.frequencies, self.max_kernel = int(frequencies), int(max_kernel)
        with torch.random.fork_rng(devices=[]):  # seeded weights, the global random state untouched
            torch.manual_seed(int(seed))
            self.rgbd = nn.Conv2d(4, hidden, 3)
            self.pos = nn.Conv2d(4 * self.frequencies, hidden, 1, bias=False) if self.frequencies else None
            self.embed = nn.Linear(self.embedding_dim, hidden, bias=False)
            self.mid = nn.Conv2d(hidden, hidden, 1)
            self.kernel_head = nn.Conv2d(hidden, max_kernel * max_kernel, 1)
            self.mask_head = nn.Conv2d(hidden, 1, 1)
        with torch.no_grad():
            for head in (self.kernel_head, self.mask_head):
                head.weight.zero_()
                head.bias.zero_()
            self.mask_head.bias.fill_(MASK_INIT_LOGIT)
        self._pe_cache: tuple[tuple, torch.Tensor] | None = None

    def _encoding(self, H: int, W: int, device) -> torch.Tensor:
        key = (H, W, str(device))
        if self._pe_cache is None or self._pe_cache[0] != key:
            self._pe_cache = (key, positional_encoding(H, W, self.frequencies, device))
        return self._pe_cache[1]

    def _window(self, kernel_size: int) -> torch.Tensor:
        """Head channels of the central ``K x K`` window of the largest kernel (row-major)."""
        M, o = self.max_kernel, (self.max_kernel - kernel_size) // 2
        rows = torch.arange(o, o + kernel_size)
        return (rows[:, None] * M + rows[None, :]).reshape(-1)

    def forward(self, rgb_linear: torch.Tensor, depth: torch.Tensor, embedding: torch.Tensor, kernel_size: int
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(weights [K², H, W], mask [H, W])`` for a render ``rgb_linear [H, W, 3]`` with ``depth [H, W]`` of a
        keyframe with ``embedding [D]``."""
        if not 1 <= kernel_size <= self.max_kernel or kernel_size % 2 == 0:
            raise ValueError(f"BlurProposalNetwork: kernel_size must be odd in [1, {self.max_kernel}], got "
                             f"{kernel_size}")
        H, W, _ = rgb_linear.shape
        d = depth.detach()
        d = d / d.max().clamp_min(1e-6)
        x = torch.cat([rgb_linear.detach().permute(2, 0, 1), d[None]], 0)[None]
        s = self.downsample
        if s > 1:  # the network at 1/s of the resolution (2x2 means for s = 2), its outputs upsampled
            x = F.adaptive_avg_pool2d(x, (-(-H // s), -(-W // s)))
        h_, w_ = x.shape[-2:]
        f = self.rgbd(F.pad(x, (1, 1, 1, 1), mode="replicate"))
        if self.pos is not None:
            f = f + self.pos(self._encoding(h_, w_, x.device)[None])
        f = f + self.embed(embedding)[None, :, None, None]
        h = torch.relu(self.mid(torch.relu(f)))
        idx = self._window(kernel_size).to(x.device)
        weights = torch.softmax(F.conv2d(h, self.kernel_head.weight[idx], self.kernel_head.bias[idx]), dim=1)
        mask = self.mask_head(h)
        if s > 1:  # kernels: each low-resolution pixel's to its s x s pixels; the mask: bilinear
            weights = F.interpolate(weights, size=(H, W), mode="nearest")
            mask = F.interpolate(mask, size=(H, W), mode="bilinear", align_corners=False)
        return weights[0], torch.sigmoid(mask[0, 0])

    def blur(self, rgb_linear: torch.Tensor, depth: torch.Tensor, embedding: torch.Tensor, kernel_size: int
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(C_out [H, W, 3] linear, mask [H, W])``: ``(1 − m)·C + m·(C ⊗ h)`` (module docstring)."""
        weights, mask = self(rgb_linear, depth, embedding, kernel_size)
        blurred = apply_pixel_kernels(rgb_linear, weights, kernel_size)
        m = mask[..., None]
        return (1 - m) * rgb_linear + m * blurred, mask
