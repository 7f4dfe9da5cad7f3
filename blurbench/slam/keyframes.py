"""Stage 4 of the per-frame pipeline, the keyframe policy, and the one place a keyframe is built.

- :class:`KeyframePolicy` — ``decide(fr, k, T_kf_cur, frame_class, last_kf_frame_index)``: is frame ``fr``
  (processed frame ``k``, at ``T_kf_cur`` from the last keyframe) a keyframe? Motion, overlap and gap make one due;
  held-out frames never are; with the detector on a due keyframe waits for a sharp frame (``state_dict`` for
  checkpoints: since when one is due);
- :class:`KeyframeInput` — what a keyframe is made from besides its frame and pose (the route decision's class and
  deblurred image, the exposure poses), kept per keyframe so that a resumed run rebuilds it the same way;
- :func:`build_keyframe` — the :class:`~blurbench.slam.mapping.Keyframe` (target image, frame model) and the
  frame's tracking image; used by the live loop and by a resumed run alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..geometry import rotation_angle_deg
from .config import SlamConfig
from .frames import SlamFrame
from .mapping import Keyframe, SharpFrameModel, SubframeModel
from .tracker import tracking_image


@dataclass
class KeyframeInput:
    """What a keyframe is made from besides its frame and pose."""

    frame_class: str
    """The route decision's class (``sharp`` | ``deblurred`` | ``failed``) when the keyframe was made."""
    deblurred: np.ndarray | None
    """The route decision's deblurred sRGB ``[H, W, 3]`` uint8 (None when not deblurred)."""
    T_mid_start: np.ndarray
    """``[4, 4]`` exposure start pose relative to mid-exposure (``T_c_mid_c_start``)."""
    T_mid_end: np.ndarray
    first: bool = False
    """The run's first frame (routed without a motion estimate)."""


def keyframe_input(decision, T_mid_start: np.ndarray, T_mid_end: np.ndarray, first: bool = False) -> KeyframeInput:
    """The :class:`KeyframeInput` of a frame routed as ``decision`` (a :class:`~blurbench.slam.frontend.RouteDecision`);
    the deblurred image is kept only where a deblurred keyframe can use it."""
    cls = decision.frame_class
    return KeyframeInput(frame_class=cls, deblurred=decision.deblurred if cls == "deblurred" else None,
                         T_mid_start=np.asarray(T_mid_start), T_mid_end=np.asarray(T_mid_end), first=first)


def build_keyframe(kf_id: int, fr: SlamFrame, T_wc: np.ndarray, inp: KeyframeInput, cfg: SlamConfig,
                   device) -> Keyframe:
    """Keyframe ``kf_id`` from frame ``fr`` at ``T_wc``; sets the frame's tracking image (:func:`tracking_image`)
    and drops its pyramid.

    Failed frames (and, for ``--blur-handling all``, every frame) are mapped through their blur model against the
    observation (failed ones only with ``mapping.fallback``, else through one render); deblurred frames against the
    deblurred image (or through the blur model with ``deblurred_target=blur_model``); sharp frames against the
    observation. The blur model is :func:`blur_frame_model`. The Blur Proposal Network (``mapping.bpn``) is not
    part of the frame model: the mapper puts every keyframe that is not sharp through it
    (:meth:`~blurbench.slam.mapping.Mapper.uses_bpn`), so a keyframe re-judged blurry gets it too."""
    cls = inp.frame_class
    if cls == "failed":
        blur_model = bool(cfg.mapping.fallback)
    else:
        blur_model = cls != "sharp" and (cfg.blur_handling == "all" or cfg.deblurred_target == "blur_model")
    target = inp.deblurred if (cls == "deblurred" and inp.deblurred is not None and not blur_model) else fr.rgb
    model = blur_frame_model(inp.T_mid_start, inp.T_mid_end, cfg) if blur_model else SharpFrameModel()
    kf = Keyframe(kf_id=kf_id, frame_index=fr.index, timestamp_s=fr.timestamp_s, T_wc=np.asarray(T_wc).copy(),
                  target_rgb=tensor_rgb(target, device), depth_m=torch.as_tensor(fr.depth_m, device=device),
                  frame_class=cls, model=model, exposure=torch.zeros(2, 3, device=device))
    fr.track_image = tracking_image(cfg.track_on, fr.rgb, cls, inp.deblurred, first=inp.first)
    fr.pyramid = None
    return kf


def blur_frame_model(T_mid_start: np.ndarray, T_mid_end: np.ndarray, cfg: SlamConfig):
    """The frame model of a keyframe whose blur is modelled: ``n_sub`` virtual sub-frames along the exposure
    (:class:`~blurbench.slam.mapping.SubframeModel`; ``T_mid_start``, ``T_mid_end``: ``[4, 4]`` the exposure's
    start / end cameras in the mid-exposure camera frame), or, with ``mapping.subframe_render`` off, one render at the
    mid-exposure pose (:class:`~blurbench.slam.mapping.SharpFrameModel`)."""
    if not cfg.mapping.subframe_render:
        return SharpFrameModel()
    return SubframeModel(T_mid_start, T_mid_end, cfg.n_sub)


def tensor_rgb(rgb_u8: np.ndarray, device) -> torch.Tensor:
    """sRGB uint8 ``[H, W, 3]`` → float ``[0, 1]`` tensor on ``device``."""
    return torch.as_tensor(rgb_u8, device=device).float() / 255.0


def is_heldout(k: int, every: int) -> bool:
    """Processed frame ``k`` is held out of mapping (``heldout_every``: ``k mod every = every // 2``)."""
    return bool(every) and k % every == every // 2


class KeyframePolicy:
    """Whether a frame becomes a keyframe (``cfg``'s ``keyframe_*`` options, ``heldout_every``)."""

    def __init__(self, cfg: SlamConfig, K: np.ndarray):
        self.cfg = cfg
        self.K = K
        self._due_since: int | None = None

    def decide(self, fr: SlamFrame, k: int, T_kf_cur: np.ndarray, frame_class: str, last_kf_frame_index: int
               ) -> bool:
        """Frame ``fr`` (processed frame ``k``, pose ``T_kf_cur`` relative to the last keyframe, which is frame
        ``last_kf_frame_index``) becomes a keyframe."""
        overlap = self.overlap(fr, T_kf_cur)
        is_kf = self.needs_keyframe(fr, T_kf_cur, overlap, last_kf_frame_index) and not is_heldout(
            k, self.cfg.heldout_every)
        if is_kf and self.postpone(fr, overlap, frame_class):
            is_kf = False
        return is_kf

    def needs_keyframe(self, fr: SlamFrame, T_kf_cur: np.ndarray, overlap: float, last_kf_frame_index: int) -> bool:
        """Motion (translation, rotation) from the last keyframe, frame gap, or overlap below the threshold."""
        c = self.cfg
        if np.linalg.norm(T_kf_cur[:3, 3]) > c.keyframe_translation_m:
            return True
        if rotation_angle_deg(T_kf_cur[:3, :3]) > c.keyframe_rotation_deg:
            return True
        if fr.index - last_kf_frame_index >= c.keyframe_max_gap:
            return True
        return overlap < c.keyframe_overlap

    def postpone(self, fr: SlamFrame, overlap: float, frame_class: str) -> bool:
        """Sharpness-aware keyframes: with the detector on, a due keyframe waits (at most ``keyframe_patience``
        frames, and while the overlap with the last keyframe stays above ``keyframe_min_overlap``) for a frame
        the detector calls sharp, so the map is built from, and judged on, sharp views."""
        c = self.cfg
        if c.blur_handling != "detector" or frame_class == "sharp" or c.keyframe_patience <= 0:
            self._due_since = None
            return False
        if self._due_since is None:
            self._due_since = fr.index
        if fr.index - self._due_since >= c.keyframe_patience or overlap < c.keyframe_min_overlap:
            self._due_since = None
            return False
        return True

    def overlap(self, fr: SlamFrame, T_kf_cur: np.ndarray) -> float:
        """Fraction of the frame's valid-depth pixels (sampled every 4th) that land inside the keyframe image."""
        d = fr.depth_m[::4, ::4]
        v, u = np.nonzero(d > 0)
        if u.size == 0:
            return 0.0
        z = d[v, u]
        u, v = u * 4.0, v * 4.0
        K = self.K
        p = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        q = p @ T_kf_cur[:3, :3].T + T_kf_cur[:3, 3]
        ok = q[:, 2] > 1e-3
        uu = K[0, 0] * q[ok, 0] / q[ok, 2] + K[0, 2]
        vv = K[1, 1] * q[ok, 1] / q[ok, 2] + K[1, 2]
        inside = (uu >= 0) & (uu <= self.cfg.width - 1) & (vv >= 0) & (vv <= self.cfg.height - 1)
        return float(inside.sum()) / float(u.size)

    def state_dict(self) -> dict:
        return {"due_since": self._due_since}

    def load_state_dict(self, state: dict | None) -> None:
        self._due_since = None if not state else state.get("due_since")
