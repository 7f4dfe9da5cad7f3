"""Stage 3 of the per-frame pipeline, the tracker: a frame's pose against the last keyframe
(:mod:`blurbench.slam.tracking` for the alignment itself, :mod:`blurbench.slam.exposure` for blurry frames).

- :func:`tracking_image` — the one rule for the image a frame is tracked with and, as a keyframe, tracked against
  (the live loop and a resumed run both take it from here);
- :class:`Tracker` — ``track(fr, image, T_pred, kf, kf_frame, frame_no, last, two_stage, blurry)`` → ``(T_wc,
  result, ok, pyramid)`` (previous frame, then keyframe, then optionally a render of the map; an alignment with a
  frame routed blurry on either side has a looser photometric success bound) and ``track_blur_aware``; it
  remembers the last tracked frame for the two-stage alignment (``state_dict`` / ``load_state_dict`` for
  checkpoints);
- :func:`photometric_rms` — the finest-level photometric RMS of a result (``frames.csv``'s ``track_residual``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import numpy as np

from ..geometry import invert_T
from ..motion import velocity
from . import tracking
from .config import SlamConfig
from .frames import SlamFrame


def photometric_rms(res) -> float:
    """Finest-level photometric RMS of a tracking result (intensity units; inf when there is none)."""
    v = res.residual_rms.get("photometric", [math.inf])[0]
    return float(v) if v is not None and math.isfinite(v) else math.inf


def tracking_image(track_on: str, rgb: np.ndarray, frame_class: str, deblurred: np.ndarray | None,
                   first: bool = False) -> np.ndarray:
    """The image a frame is tracked with (and, as a keyframe, tracked against): the deblurred one for deblurred
    frames when ``track_on`` is ``deblurred``, else the observation ``rgb``. The first frame of a run (routed without
    a motion estimate) is always tracked against with its observation."""
    if not first and track_on == "deblurred" and frame_class == "deblurred" and deblurred is not None:
        return deblurred
    return rgb


class Tracker:
    """Dense RGB-D tracking of one frame against the last keyframe.

    render: ``T_wc -> raster output`` of the current map; map_size: ``() -> int`` (Gaussians in the map); both for
    ``refine_with_map``."""

    def __init__(self, cfg: SlamConfig, K: np.ndarray, device, render: Callable[[np.ndarray], Any],
                 map_size: Callable[[], int]):
        self.cfg = cfg
        self.K = K
        self.device = device
        self.render = render
        self.map_size = map_size
        self._prev: tuple[int, Any, np.ndarray, np.ndarray] | None = None
        """(frame number, pyramid, image, depth) of the last tracked frame."""

    def _pyramid(self, image: np.ndarray, depth_m: np.ndarray):
        return tracking.prepare_frame(image, depth_m, self.K, self.cfg.tracking.levels, self.device)

    def keyframe_pyramid(self, kfr: SlamFrame):
        """The keyframe's tracking pyramid (built on first use from its tracking image)."""
        if kfr.pyramid is None:
            kfr.pyramid = self._pyramid(kfr.track_image, kfr.depth_m)
        return kfr.pyramid

    def track(self, fr: SlamFrame, image: np.ndarray, T_pred: np.ndarray, kf, kfr: SlamFrame, frame_no: int,
              last: Callable[[], tuple[np.ndarray, bool]], two_stage: bool = True, blurry: bool = False
              ) -> tuple[np.ndarray, Any, bool, Any]:
        """Pose estimate ``T_wc``, the last tracking result, whether tracking succeeded, and the frame's pyramid.

        kf, kfr: the reference keyframe and its frame; frame_no: this frame's position among the processed frames;
        last: ``() -> (T_wc, was a keyframe, was routed blurry)`` of the previous frame; blurry: this frame was
        routed blurry. An alignment whose two images include a frame routed blurry (this frame, the previous frame
        of the frame-to-frame stage, the keyframe — ``kf.frame_class`` not ``sharp``) bounds its photometric
        residual scale by ``max_scale_photometric_blurry`` instead of ``max_scale_photometric``
        (:meth:`tracking_config`); the alignment to a render of the map judges this frame's class only.

        Two stages when ``track_previous`` is on and the previous frame was tracked: the frame is first aligned
        to the previous frame (a short baseline, so the constant-velocity guess lies well inside the basin of
        convergence), and that pose initialises the alignment to the last keyframe (fewer chained steps, less
        drift). Against the keyframe alone, a guess a fraction of a millimetre off can settle in a neighbouring
        minimum along a weakly constrained direction (a planar scene constrains only three degrees of freedom
        geometrically); measured on the demo, `blurbench bench slam`."""
        tc = self.tracking_config(blurry or kf.frame_class != "sharp")
        ref = self.keyframe_pyramid(kfr)
        cur = self._pyramid(image, fr.depth_m)
        T_init, f2f_ok = T_pred, False
        prev = self._prev
        if two_stage and self.cfg.track_previous and prev is not None and prev[0] == frame_no - 1:
            T_prev, was_kf, prev_blurry = last()
            if not was_kf:
                tc_prev = self.tracking_config(blurry or prev_blurry)
                r0 = tracking.track(prev[1], cur, invert_T(T_prev) @ T_pred, tc_prev)
                if r0.ok:
                    T_init, f2f_ok = T_prev @ r0.T_ref_cur, True
        self._prev = None
        res = tracking.track(ref, cur, invert_T(kf.T_wc) @ T_init, tc)
        if not res.ok and not f2f_ok:  # retry from the keyframe pose (no motion prior) before giving up
            res2 = tracking.track(ref, cur, np.eye(4), tc)
            if res2.ok or photometric_rms(res2) < photometric_rms(res):
                res = res2
        ok = bool(res.ok) or f2f_ok
        T_wc = kf.T_wc @ res.T_ref_cur if res.ok else T_init
        if ok:
            self._prev = (frame_no, cur, image, fr.depth_m)
        if ok and self.cfg.refine_with_map and self.map_size():
            out = self.render(T_wc)
            rd = out.depth_normalised.cpu().numpy().astype(np.float32)
            rd[out.alpha.cpu().numpy() < 0.5] = 0
            rgb = (out.rgb.clamp(0, 1) * 255).round().byte().cpu().numpy()
            r2 = tracking.track(self._pyramid(rgb, rd), cur, np.eye(4), self.tracking_config(blurry))
            if r2.ok:
                T_wc = T_wc @ r2.T_ref_cur
                res = r2
        return T_wc, res, ok, cur

    def tracking_config(self, blurry: bool):
        """The tracking options of an alignment: ``cfg.tracking``, with the photometric success bound of blurry
        frames (``max_scale_photometric_blurry``) when ``blurry``."""
        tc = self.cfg.tracking
        if not blurry or tc.max_scale_photometric_blurry == tc.max_scale_photometric:
            return tc
        return dataclasses.replace(tc, max_scale_photometric=tc.max_scale_photometric_blurry)

    def track_blur_aware(self, cur, T_wc: np.ndarray, res, T_prev: np.ndarray, dt_s: float, kf, kfr: SlamFrame,
                         frame_period_s: float):
        """:func:`blurbench.slam.exposure.track_blur_aware` against the keyframe ``kf`` (frame ``kfr``), with the
        velocity from the previous pose (``dt_s`` seconds earlier) to the tracked one, as a twist per frame period
        (the unit of the exposure candidates); the frame is blurry, so its success test is the blurry frames' one.
        Returns ``(T_wc, result, exposure_fraction)``."""
        from .exposure import track_blur_aware

        ref = self.keyframe_pyramid(kfr)
        T_ref_cur, r, f = track_blur_aware(ref, kfr.track_image, kfr.depth_m, cur, self.K,
                                           invert_T(kf.T_wc) @ T_wc, res,
                                           velocity(T_prev, T_wc, dt_s) * frame_period_s,
                                           self.cfg.exposure_candidates, self.tracking_config(True))
        return kf.T_wc @ T_ref_cur, r, f

    # ---------------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any] | None:
        """The last tracked frame (its number, image and depth; the pyramid is rebuilt from them)."""
        if self._prev is None:
            return None
        return {"frame_no": self._prev[0], "image": self._prev[2], "depth_m": self._prev[3]}

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        self._prev = None
        if state is not None:
            self._prev = (int(state["frame_no"]), self._pyramid(state["image"], state["depth_m"]), state["image"],
                          state["depth_m"])
