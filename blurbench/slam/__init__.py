"""``blurbench.slam``: the blur-aware RGB-D SLAM backend behind ``blurbench slam`` (see ``system.py``).

Modules, in the order data flows through them: ``config`` (every option), ``inputs`` (the sequence, demo blur on
the fly), ``frames`` (processing resolution), ``prior`` (the motion prior, on ``blurbench.motion``), ``frontend``
(detector, thresholds, routing), ``deblur`` (motion-blur fields, Richardson–Lucy / Wiener / ONNX deblurrers),
``tracker`` and ``tracking`` (the tracking stage; dense RGB-D odometry), ``exposure`` (blur-aware tracking),
``keyframes`` (policy and the keyframe builder), ``backend`` (the map back end: ``gaussians``, ``mapping``, ``loop``,
``posegraph``), ``outputs``, ``checkpoint``, ``records``, ``system`` (the orchestrator), ``baseline`` (OpenCV
odometry for comparison), ``bench`` (``blurbench bench slam``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import lazy_exports

_EXPORTS = {"SlamConfig": "config", "DemoInput": "inputs", "open_slam_input": "inputs", "SlamResult": "system",
            "SlamSystem": "system", "run_slam": "system"}
"""Public name -> the submodule defining it, imported on first access (PEP 562): ``from blurbench.slam import
SlamConfig`` loads only the torch-free ``config``, so building the command line stays fast."""

__all__ = list(_EXPORTS)

if TYPE_CHECKING:
    from .config import SlamConfig
    from .inputs import DemoInput, open_slam_input
    from .system import SlamResult, SlamSystem, run_slam


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
