"""The differentiable SSIM used by mapping losses equals the evaluation SSIM map's mean and has gradients."""

from __future__ import annotations

import numpy as np
import skimage.data
import torch

from blurbench.evaluation.images import ssim_map, ssim_torch


def test_ssim_torch_equals_the_evaluation_definition_and_backpropagates():
    a = skimage.data.astronaut()[100:160, 120:200].astype(np.float64) / 255
    b = np.clip(a + np.random.default_rng(0).normal(0, 0.05, a.shape), 0, 1)
    x = torch.tensor(a, requires_grad=True)
    v = ssim_torch(x, torch.tensor(b))
    assert abs(v.item() - ssim_map(a, b).mean()) < 1e-12
    (1 - v).backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert ssim_torch(torch.tensor(a), torch.tensor(a)).item() == 1.0


def test_ssim_lives_on_the_floor_and_the_evaluation_re_exports_it():
    import subprocess
    import sys

    import blurbench.evaluation.images as ev
    import blurbench.ssim as S

    assert (ev.ssim, ev.ssim_map, ev.ssim_torch, ev.SSIM_MIN_SIZE) == (S.ssim, S.ssim_map, S.ssim_torch,
                                                                      S.SSIM_MIN_SIZE)
    # the rasteriser's benchmark and the mapping loss import SSIM without the evaluation harness
    code = ("import sys, blurbench.ssim, blurbench.raster.bench; "
            "assert not [m for m in sys.modules if m.startswith('blurbench.evaluation')], sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True)
