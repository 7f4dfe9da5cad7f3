"""``blurbench.slam``: the blur-aware RGB-D SLAM backend behind ``blurbench slam`` (see ``system.py``).

Modules, in the order data flows through them: ``inputs`` (the sequence, demo blur on the fly), ``frames``
(processing resolution), ``frontend`` (detector, thresholds, routing, constant velocity), ``deblur`` (motion-blur
fields, Richardson–Lucy / Wiener / ONNX deblurrers), ``tracking`` (dense RGB-D odometry), ``gaussians`` (the map),
``mapping`` (window optimisation, frame models), ``loop`` and ``posegraph`` (global consistency), ``system`` (the
loop and outputs), ``baseline`` (OpenCV odometry for comparison), ``bench`` (``blurbench bench slam``).
"""

from .config import SlamConfig
from .inputs import DemoInput, open_slam_input
from .system import SlamResult, SlamSystem, run_slam

__all__ = ["SlamConfig", "DemoInput", "open_slam_input", "SlamResult", "SlamSystem", "run_slam"]
