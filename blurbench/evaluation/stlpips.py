"""ST-LPIPS: the shift-tolerant learned perceptual distance (Ghildyal & Liu, "Shift-tolerant Perceptual
Similarity Metric", ECCV 2022), blurbench's own network definition, run offline.

The metric is LPIPS (Zhang et al. 2018) on a backbone made tolerant to small shifts: every down-sampling step
is a stride-1 operation followed by an anti-aliasing blur pool (Zhang 2019), the first convolution runs at
stride 1, and each blur pool reflect-pads by ``filter − 1`` pixels on every side (the paper's "pad more").
The trained weights — backbone *and* linear calibration layers — are the ones the PyPI package
``stlpips-pytorch`` (BSD-2, Ghildyal & Liu) ships as data files; blurbench reads them from that installed
package (or from a path you give) and never copies them. The package itself is only the weights' carrier here:
its code is not imported (it needs torchvision and IPython); ``tests/test_stlpips.py`` checks this definition
against it to 1e-5 on real image pairs.

Architecture (as the weights expect; ``k`` kernel, ``s`` stride, ``p`` zero padding, ``BP(c)`` a depth-wise
blur pool over ``c`` channels: reflect pad 2 px per side, 3×3 binomial ``[1, 2, 1]ᵀ[1, 2, 1] / 16``, stride 2;
``MP(k)`` max pool, stride 1, no padding):

- AlexNet ("alex", 5 feature taps):
  ``conv 3→64 k11 s1 p2 → BP(64) → ReLU`` ⟶ tap 1;
  ``MP(3) → BP(64) → conv 64→192 k5 p2 → ReLU`` ⟶ tap 2;
  ``MP(3) → BP(192) → conv 192→384 k3 p1 → ReLU`` ⟶ tap 3;
  ``conv 384→256 k3 p1 → ReLU`` ⟶ tap 4; ``conv 256→256 k3 p1 → ReLU`` ⟶ tap 5.
- VGG-16 ("vgg", taps after relu1_2, relu2_2, relu3_3, relu4_3, relu5_3): the 13 3×3 (p1) convolutions of
  VGG-16, each followed by ReLU; before blocks 2–5 ``MP(2) → BP(c)`` replaces VGG's stride-2 max pool.

Distance: inputs ``x ∈ [-1, 1]`` are standardised per channel, ``(x − shift) / scale`` with
``shift = (−0.030, −0.088, −0.188)``, ``scale = (0.458, 0.448, 0.450)``; each tap's features are divided by
their L2 norm over channels (``+1e-10``); the squared difference of the two images' normalised features is
weighted per channel by the tap's non-negative 1×1 linear layer (no bias), averaged over the tap's spatial
positions, and the five tap values are summed. 0 = identical; larger = more different.

Conventions: images are **sRGB-encoded values in [0, 1]** (code / 255, no linearisation), as ``[H, W, 3]``
numpy arrays / tensors or ``[B, 3, H, W]`` tensors; they are mapped to [-1, 1] (``2x − 1``) here. Any torch
device; the model follows its inputs' device in :func:`st_lpips_distance`.
"""

from __future__ import annotations

import functools
import importlib.metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import MissingDependencyError

__all__ = [
    "NETS", "PACKAGE", "TESTED_VERSION", "INSTALL_COMMAND", "MIN_SIZE", "StlpipsUnavailable", "STLPIPS",
    "stlpips_status", "stlpips_weights_path", "load_stlpips", "st_lpips_distance",
]

PACKAGE = "stlpips-pytorch"  # the PyPI distribution that ships the weights
TESTED_VERSION = "0.0.2"
INSTALL_COMMAND = "pip install --no-deps stlpips-pytorch"
NETS = ("alex", "vgg")
# where the trained weights lie inside the installed distribution (state dicts, float32)
_WEIGHT_FILES = {
    "alex": "stlpips_pytorch/weights/vST0.0/alex_shift_tolerant.pth",
    "vgg": "stlpips_pytorch/weights/vST0.0/vgg_shift_tolerant.pth",
}
# smallest image side (pixels) the backbone can process (each blur pool reflect-pads 2 px: needs > 2 px)
MIN_SIZE = {"alex": 21, "vgg": 18}

SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)
_NORM_EPS = 1e-10
_BLUR_PAD = 2  # reflect padding per side of each blur pool ("pad more": filter size − 1)

# Each backbone as a list of stages (one feature tap at the end of each). A stage is a list of steps, run in
# order: ("conv", c_in, c_out, kernel, stride, padding), ("relu",), ("blur", channels) (blur pool, stride 2),
# ("maxpool", kernel) (stride 1). The convolutions are self.convs[0], [1], ... in that order.
_ALEX = [
    [("conv", 3, 64, 11, 1, 2), ("blur", 64), ("relu",)],
    [("maxpool", 3), ("blur", 64), ("conv", 64, 192, 5, 1, 2), ("relu",)],
    [("maxpool", 3), ("blur", 192), ("conv", 192, 384, 3, 1, 1), ("relu",)],
    [("conv", 384, 256, 3, 1, 1), ("relu",)],
    [("conv", 256, 256, 3, 1, 1), ("relu",)],
]


def _vgg_stages() -> list[list[tuple]]:
    widths = [(64, 2), (128, 2), (256, 3), (512, 3), (512, 3)]
    stages, c_in = [], 3
    for b, (c, n) in enumerate(widths):
        steps: list[tuple] = [("maxpool", 2), ("blur", c_in)] if b > 0 else []
        for _ in range(n):
            steps += [("conv", c_in, c, 3, 1, 1), ("relu",)]
            c_in = c
        stages.append(steps)
    return stages


_ARCH = {"alex": _ALEX, "vgg": _vgg_stages()}

# The package's state-dict key (without ".weight"/".bias") of every convolution, in blurbench's order, and of
# the five linear layers. These are the data layout of the weight files, not code.
_FILE_CONVS = {
    "alex": ["net.slice1.0", "net.slice2.5", "net.slice3.9", "net.slice4.11", "net.slice5.13"],
    "vgg": ["net.slice1.0", "net.slice1.2", "net.slice2.6", "net.slice2.8", "net.slice3.12", "net.slice3.14",
            "net.slice3.16", "net.slice4.20", "net.slice4.22", "net.slice4.24", "net.slice5.28", "net.slice5.30",
            "net.slice5.32"],
}
_FILE_LINS = [f"lin{k}.model.1.weight" for k in range(5)]


class StlpipsUnavailable(MissingDependencyError):
    """ST-LPIPS cannot be computed: the ``stlpips-pytorch`` package (the weights' carrier) is not installed or
    its weight file is missing. The message names the package and the install command."""


def _binomial_filter() -> torch.Tensor:
    a = torch.tensor([1.0, 2.0, 1.0], dtype=torch.float64)
    k = torch.outer(a, a)
    return (k / k.sum()).to(torch.float32)  # [3, 3]


def stlpips_weights_path(net: str = "alex") -> Path:
    """The weight file of ``net`` inside the installed ``stlpips-pytorch`` distribution (found through
    ``importlib.metadata``; nothing of the package is imported). Raises :class:`StlpipsUnavailable` naming the
    package and ``pip install --no-deps stlpips-pytorch`` when it is not installed or lacks the file."""
    if net not in NETS:
        raise ValueError(f"unknown ST-LPIPS network {net!r} (expected one of {list(NETS)})")
    try:
        dist = importlib.metadata.distribution(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        raise StlpipsUnavailable(f"ST-LPIPS needs the trained weights that the Python package '{PACKAGE}' ships; "
                                 f"it is not installed: `{INSTALL_COMMAND}` (tested with {TESTED_VERSION}; "
                                 "--no-deps keeps your torch), or pass the weight file's path") from None
    path = Path(str(dist.locate_file(_WEIGHT_FILES[net])))
    if not path.is_file():
        raise StlpipsUnavailable(f"the installed '{PACKAGE}' {dist.version} has no {net} weight file at {path}: "
                                 f"reinstall it (`{INSTALL_COMMAND}`, tested with {TESTED_VERSION}) or pass the "
                                 "weight file's path")
    return path


def stlpips_status(net: str = "alex") -> tuple[bool, str]:
    """``(available, reason)``: whether ST-LPIPS (``net``) can run here offline, and a one-line explanation
    (the weight file used, or what to install)."""
    try:
        path = stlpips_weights_path(net)
    except StlpipsUnavailable as e:
        return False, f"ST-LPIPS unavailable: {e}"
    return True, f"ST-LPIPS ({net}) available, weights {path} ({PACKAGE} {importlib.metadata.version(PACKAGE)})"


class STLPIPS(torch.nn.Module):
    """The ST-LPIPS distance with the ``net`` backbone ("alex" or "vgg"), weights from ``weights`` (a path) or
    from the installed ``stlpips-pytorch`` package. Differentiable; frozen (no parameter requires grad).

    ``forward(x, y)``: ``[B, 3, H, W]`` tensors of sRGB values in [0, 1] (mapped to [-1, 1] here), both on the
    module's device, ``H, W ≥ MIN_SIZE[net]``; returns the ``[B]`` distances. ``features(x)`` gives the five
    taps of an input already in [-1, 1].
    """

    def __init__(self, net: str = "alex", weights: str | Path | None = None):
        super().__init__()
        if net not in NETS:
            raise ValueError(f"unknown ST-LPIPS network {net!r} (expected one of {list(NETS)})")
        self.net = net
        self.stages = _ARCH[net]
        self.convs = torch.nn.ModuleList()
        for stage in self.stages:
            for step in stage:
                if step[0] == "conv":
                    _, ci, co, k, s, p = step
                    self.convs.append(torch.nn.Conv2d(ci, co, k, stride=s, padding=p))
        taps = [next(st[2] for st in reversed(stage) if st[0] == "conv") for stage in self.stages]
        self.lins = torch.nn.ParameterList([torch.nn.Parameter(torch.zeros(c)) for c in taps])
        self.register_buffer("shift", torch.tensor(SHIFT, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor(SCALE, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("blur", _binomial_filter())
        self.weights_path = Path(weights) if weights is not None else stlpips_weights_path(net)
        self._load(self.weights_path)
        self.eval()
        self.requires_grad_(False)

    def _load(self, path: Path) -> None:
        if not path.is_file():
            raise FileNotFoundError(f"ST-LPIPS weight file not found: {path}")
        sd = torch.load(path, map_location="cpu", weights_only=True)
        expected = {f"{k}.{w}" for k in _FILE_CONVS[self.net] for w in ("weight", "bias")} | set(_FILE_LINS)
        missing = sorted(expected - set(sd))
        if missing:
            raise ValueError(f"{path} is not an ST-LPIPS {self.net} state dict: missing {missing[:5]}"
                             + (f" and {len(missing) - 5} more" if len(missing) > 5 else ""))
        with torch.no_grad():
            for conv, key in zip(self.convs, _FILE_CONVS[self.net]):
                w, b = sd[f"{key}.weight"], sd[f"{key}.bias"]
                if w.shape != conv.weight.shape or b.shape != conv.bias.shape:
                    raise ValueError(f"{path}: {key} has shape {tuple(w.shape)}, the {self.net} network expects "
                                     f"{tuple(conv.weight.shape)}")
                conv.weight.copy_(w)
                conv.bias.copy_(b)
            for lin, key in zip(self.lins, _FILE_LINS):
                w = sd[key].reshape(-1)
                if w.shape != lin.shape:
                    raise ValueError(f"{path}: {key} has {w.numel()} channels, expected {lin.numel()}")
                lin.copy_(w)
        # the file's fixed tensors must be the ones this definition uses (else it is another variant)
        for key, mine in (("scaling_layer.shift", self.shift), ("scaling_layer.scale", self.scale)):
            if key in sd and not torch.allclose(sd[key].reshape(-1), mine.reshape(-1), atol=1e-7):
                raise ValueError(f"{path}: {key} = {sd[key].reshape(-1).tolist()} differs from "
                                 f"{mine.reshape(-1).tolist()}")
        for key, val in sd.items():
            if key.endswith(".filt") and not torch.allclose(val[0, 0], self.blur, atol=1e-7):
                raise ValueError(f"{path}: blur-pool filter {key} is not the 3x3 binomial filter")

    def _blur_pool(self, x: torch.Tensor) -> torch.Tensor:
        c = x.shape[1]
        k = self.blur.to(x.dtype).expand(c, 1, 3, 3)
        return F.conv2d(F.pad(x, (_BLUR_PAD,) * 4, mode="reflect"), k, stride=2, groups=c)

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The five feature taps of ``x`` (``[B, 3, H, W]`` in [-1, 1], before the scaling layer)."""
        h = (x - self.shift) / self.scale
        taps, ci = [], 0
        for stage in self.stages:
            for step in stage:
                kind = step[0]
                if kind == "conv":
                    h = self.convs[ci](h)
                    ci += 1
                elif kind == "relu":
                    h = F.relu(h)
                elif kind == "blur":
                    h = self._blur_pool(h)
                else:  # maxpool, stride 1
                    h = F.max_pool2d(h, step[1], stride=1)
            taps.append(h)
        return taps

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != 3 or x.shape != y.shape:
            raise ValueError(f"ST-LPIPS needs two [B, 3, H, W] tensors of the same shape, got {tuple(x.shape)} "
                             f"and {tuple(y.shape)}")
        if min(x.shape[2:]) < MIN_SIZE[self.net]:
            raise ValueError(f"ST-LPIPS ({self.net}) needs images of at least {MIN_SIZE[self.net]} px per side, "
                             f"got {x.shape[3]}x{x.shape[2]}")
        fx, fy = self.features(2.0 * x - 1.0), self.features(2.0 * y - 1.0)
        total = x.new_zeros(x.shape[0])
        for a, b, w in zip(fx, fy, self.lins):
            a = a / (a.pow(2).sum(1, keepdim=True).sqrt() + _NORM_EPS)
            b = b / (b.pow(2).sum(1, keepdim=True).sqrt() + _NORM_EPS)
            d = F.conv2d((a - b).pow(2), w.view(1, -1, 1, 1))  # [B, 1, h, w]: the 1x1 linear layer
            total = total + d.mean(dim=(1, 2, 3))
        return total


@functools.lru_cache(maxsize=4)
def _cached(net: str, weights: str | None, device: str) -> STLPIPS:
    return STLPIPS(net, weights).to(device)


def load_stlpips(net: str = "alex", weights: str | Path | None = None,
                 device: str | torch.device = "cpu") -> STLPIPS:
    """A cached, frozen :class:`STLPIPS` on ``device`` (one per network, weight file and device)."""
    return _cached(net, None if weights is None else str(weights), str(torch.device(device)))


def _as_batch(img: Any, name: str) -> tuple[torch.Tensor, bool]:
    """``[B, 3, H, W]`` float tensor and whether the input was a single ``[H, W, 3]`` image."""
    if isinstance(img, torch.Tensor):
        t = img
    else:
        a = np.asarray(img)
        if a.dtype == np.uint8:
            raise ValueError(f"{name}: ST-LPIPS takes float sRGB values in [0, 1], got uint8 (divide by 255)")
        t = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    if t.ndim == 3 and t.shape[2] == 3:
        return t.permute(2, 0, 1).unsqueeze(0), True
    if t.ndim == 4 and t.shape[1] == 3:
        return t, False
    raise ValueError(f"{name}: expected an [H, W, 3] image or a [B, 3, H, W] tensor, got shape {tuple(t.shape)}")


def st_lpips_distance(pred: Any, gt: Any, net: str = "alex", *, weights: str | Path | None = None,
                      device: str | torch.device | None = None) -> float | torch.Tensor:
    """ST-LPIPS distance between ``pred`` and ``gt`` (sRGB values in [0, 1]; 0 = identical).

    ``pred``, ``gt``: ``[H, W, 3]`` numpy arrays or tensors (returns a ``float``), or ``[B, 3, H, W]`` tensors
    (returns the ``[B]`` distances, on the inputs' device). ``device``: where to run (default: the inputs'
    device for tensors, else CPU). Raises :class:`StlpipsUnavailable` when the weights are not installed — never
    a made-up number. No gradient (use :class:`STLPIPS` directly for a loss).
    """
    x, single = _as_batch(pred, "pred")
    y, _ = _as_batch(gt, "gt")
    if x.shape != y.shape:
        raise ValueError(f"pred and gt differ in shape: {tuple(np.shape(pred))} vs {tuple(np.shape(gt))}")
    dev = torch.device(device) if device is not None else (x.device if isinstance(pred, torch.Tensor) else
                                                           torch.device("cpu"))
    model = load_stlpips(net, weights, dev)
    with torch.no_grad():
        d = model(x.to(dev, torch.float32), y.to(dev, torch.float32))
    return float(d[0]) if single else d
