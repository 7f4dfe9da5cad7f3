"""Blur-aware tracking: align a blurry frame to a reference blurred like it, and learn its exposure from the fit.

A camera's exposure time is rarely known to SLAM (and on hand-held footage it changes with the light), yet it
sets the length of every motion-blur kernel: the blur of a frame is the camera's velocity over the exposure,
projected through depth. Given the frame's tracked pose and the velocity from the previous estimate, the one
unknown is the exposure fraction ``f`` (exposure / the camera's frame period): the exposure runs over
``T_wc · exp(±f/2 · ξ)`` with ``ξ`` the body twist per frame period — the velocity from the real time between the
processed frames times the frame period, whatever the stride (the motion model, :mod:`blurbench.motion`:
:func:`~blurbench.motion.exposure_poses`, :func:`~blurbench.motion.exposure_relative_poses`).

:func:`reblur_reference` blurs the (sharp) reference keyframe with that camera motion, in linear light, through the
keyframe's depth (:func:`blurbench.slam.deblur.motion_blur_field`): what the keyframe would have looked like had it
been exposed like the current frame. :func:`track_blur_aware` aligns the blurry frame to the re-blurred reference
for each candidate ``f``, on the *same* reference pixels (selected on the sharp keyframe's gradients, so the
residuals are comparable), from the plain alignment's pose; the candidate whose re-blurred reference explains the
frame best — the smallest robust photometric residual scale ``1.4826 · median |r_I|`` — is the exposure estimate,
and its alignment replaces the plain one when it fits better. The photometric residual then compares like with like
(blur against blur) instead of pulling the blurry frame towards a sharp reference.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ..color import srgb8_to_linear
from ..motion import exposure_instants, exposure_relative_poses
from .deblur import blur_with_field, motion_blur_field


def reblur_reference(ref_rgb: np.ndarray, ref_depth: np.ndarray, K: np.ndarray, T_c_start_c_mid: np.ndarray,
                     T_c_end_c_mid: np.ndarray, max_samples: int = 25) -> np.ndarray:
    """The reference ``uint8 [H, W, 3]`` sRGB image blurred (in linear light) as if exposed while the camera moved
    from ``T_c_start_c_mid`` to ``T_c_end_c_mid`` (the current frame's exposure, applied at the reference camera:
    exact for rotation and for translation at the reference's depth); returns linear-light float32 ``[H, W, 3]``."""
    field = motion_blur_field(ref_depth, K, T_c_start_c_mid, T_c_end_c_mid, n_samples=None, max_samples=max_samples)
    return blur_with_field(srgb8_to_linear(ref_rgb), field).numpy().astype(np.float32)


def reblur_candidates(ref_rgb: np.ndarray, ref_depth: np.ndarray, K: np.ndarray, twist_per_frame: np.ndarray,
                      fractions: tuple[float, ...], max_samples: int = 41) -> list[np.ndarray]:
    """:func:`reblur_reference` for several exposure fractions at the cost of one: the sub-camera images of the
    longest exposure are sampled once, and a shorter exposure ``f`` is the mean of the central ``f / f_max`` of
    them (for a constant twist the exposure of ``f`` is exactly the middle part of the longer one's path). Returns
    one linear-light ``[H, W, 3]`` float32 image per fraction (in order)."""
    import torch
    import torch.nn.functional as F

    from .deblur import auto_samples, pixel_grid

    fr = [float(f) for f in fractions]
    f_max = max(fr)
    Ts, Te = exposure_relative_poses(twist_per_frame, f_max)
    ends = motion_blur_field(ref_depth, K, Ts, Te, n_samples=2)  # the two path ends (u = 1/4, 3/4)
    grid = pixel_grid(*np.asarray(ref_depth).shape)
    length = 2.0 * float(((ends - grid[None]) ** 2).sum(-1).sqrt().sum(0).max())
    n = auto_samples(length, max_samples)
    n = max(n, int(math.ceil(3 * f_max / max(min(f for f in fr if f > 0), 1e-6))) | 1)  # >= 3 for the shortest
    n = min(n if n % 2 else n + 1, max_samples if max_samples % 2 else max_samples - 1)
    field = motion_blur_field(ref_depth, K, Ts, Te, n_samples=n)  # [S, H, W, 2]
    x = torch.as_tensor(srgb8_to_linear(ref_rgb)).permute(2, 0, 1).float()
    H, W = x.shape[1:]
    g = torch.stack([2 * field[..., 0] / max(W - 1, 1) - 1, 2 * field[..., 1] / max(H - 1, 1) - 1], -1)
    subs = F.grid_sample(x[None].expand(n, -1, -1, -1), g, mode="bilinear", padding_mode="border",
                         align_corners=True)  # [S, 3, H, W]
    u = exposure_instants(n, "midpoint") - 0.5  # the field's instants on the longest path
    out = []
    for f in fr:
        sel = np.abs(u) <= 0.5 * f / f_max + 1e-9
        if not sel.any():
            sel = np.abs(u) == np.abs(u).min()
        out.append(subs[torch.as_tensor(sel)].mean(0).permute(1, 2, 0).contiguous().numpy())
    return out


def track_blur_aware(ref, ref_image: np.ndarray, ref_depth: np.ndarray, cur, K: np.ndarray, T_ref_cur: np.ndarray,
                     plain: Any, twist_per_frame: np.ndarray, candidates: tuple[float, ...], cfg,
                     device=None) -> tuple[np.ndarray, Any, float]:
    """Blur-aware alignment (module docstring).

    ref: the reference's :class:`~blurbench.slam.tracking.TrackFrame` (of ``ref_image`` sRGB ``uint8 [H, W, 3]`` with
    ``ref_depth [H, W]`` m); cur: the blurry frame's TrackFrame; K: ``[3, 3]``; T_ref_cur: the plain alignment's
    pose and ``plain`` its :class:`~blurbench.slam.tracking.TrackResult`; twist_per_frame: ``[6]`` body twist (ρ, ω)
    per frame period (the velocity per second × the frame period, :func:`blurbench.motion.velocity`; not the motion
    since the previous processed frame, which spans ``stride`` periods or more); candidates: exposure fractions of
    the frame period to try; cfg: the
    :class:`~blurbench.slam.tracking.TrackingConfig` (the candidates run half its iterations, from a good start).
    Returns ``(T_ref_cur, result, fraction)``: ``fraction`` 0 when no re-blurred reference fits better than the
    sharp one.
    """
    from .tracking import intensity_pyramid, track, with_intensities

    best_scale = plain.residual_scale.get("photometric", math.inf)
    best = (np.asarray(T_ref_cur), plain, 0.0)
    fast = dataclasses.replace(cfg, iterations=tuple(max(3, v // 2) for v in cfg.iterations))
    dev = device if device is not None else ref.device
    images = reblur_candidates(ref_image, ref_depth, K, twist_per_frame, tuple(candidates))
    for f, lin in zip(candidates, images):
        # the same reference pixels (chosen on the sharp reference's depth and gradients), blurred intensities
        gray = intensity_pyramid(lin, ref.levels, dev, ref.dtype, ref.encoding)
        r = track(with_intensities(ref, gray), cur, T_ref_cur, fast)
        sc = r.residual_scale.get("photometric", math.inf)
        if r.ok and math.isfinite(sc) and sc < best_scale:
            best_scale, best = sc, (r.T_ref_cur, r, float(f))
    return best

