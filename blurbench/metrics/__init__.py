"""``blurbench.metrics``: no-reference image-quality and blur metrics (the detector study).

``create_metric(name)`` builds any registered metric; ``list_metrics()`` is the table of specs. Each family
lives in its own module and registers itself on import.
"""

from .registry import (REGISTRY, Metric, MetricSpec, MetricUnavailable, MetricUndefined, create_metric,
                       list_metrics, prepare, register_metric, resolve)

from . import focus  # noqa: E402,F401  (Pertuz et al. 2013 focus operators)
from . import nriqa  # noqa: E402,F401  (BRISQUE, NIQE, PIQE, entropy)
from . import sharpness_edges  # noqa: E402,F401  (CPBD, JNB, Marziliano, Crete-Roffet, S3, spectral)
from . import sharpness_local  # noqa: E402,F401  (LPC-SI, FISH, MLV, SI, Q-metric, LBP, wavelet)
from . import deep  # noqa: E402,F401  (optional: pyiqa and user ONNX models)
from . import learned  # noqa: E402,F401  (the shipped learned detector, learned_cnn, via onnxruntime)

__all__ = ["REGISTRY", "Metric", "MetricSpec", "MetricUnavailable", "MetricUndefined", "create_metric",
           "list_metrics", "prepare", "register_metric", "resolve"]
