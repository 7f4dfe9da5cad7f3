"""Depth-prior plug-in: metric depth for sequences without a depth sensor, from an ONNX network.

The extension point is any callable ``rgb uint8 [H, W, 3] -> depth float32 [H, W]`` in metres (0 = invalid);
:class:`OnnxDepthPrior` runs a user-supplied network through onnxruntime. Expected model layout: one input
``NCHW float32`` sRGB in [0, 1] (``N = 1``; the model's fixed input size, if any, is honoured by resizing), one
output ``[1, 1, h, w]``, ``[1, h, w]`` or ``[h, w]`` of **metric** depth in metres (relative-depth networks need a
scale from elsewhere and are not suitable as they are). The output is resized back to the frame (bilinear).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import DataFormatError, DataMissingError, MissingDependencyError


class OnnxDepthPrior:
    """``OnnxDepthPrior(path)(rgb_u8) -> depth_m``; see the module docstring for the model contract."""

    def __init__(self, path: str | Path, provider: str | None = None):
        self.path = Path(path)
        if not self.path.is_file():
            raise DataMissingError(f"depth-prior model not found: {self.path}",
                                   hint="export a metric monocular depth network to ONNX (input NCHW float32 sRGB "
                                        "in [0, 1], output depth in metres) and pass its path with --depth-prior")
        try:
            import onnxruntime as ort
        except ImportError:
            raise MissingDependencyError("the depth prior runs its ONNX model with onnxruntime: "
                                         "pip install 'blurbench[onnx]' (or onnxruntime)") from None
        try:
            self.session = ort.InferenceSession(str(self.path), providers=[provider or "CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for corrupt files
            raise DataFormatError(self.path, f"onnxruntime cannot load the model ({type(e).__name__}: {e})",
                                  expected="an ONNX model file") from None
        inp = self.session.get_inputs()
        if len(inp) != 1 or len(inp[0].shape) != 4:
            raise DataFormatError(self.path, f"expected one NCHW input, got {[(i.name, i.shape) for i in inp]}")
        self.input_name = inp[0].name
        h, w = inp[0].shape[2], inp[0].shape[3]
        self.size = (int(w), int(h)) if isinstance(h, int) and isinstance(w, int) else None

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        H, W = rgb.shape[:2]
        x = rgb if self.size is None else cv2.resize(rgb, self.size, interpolation=cv2.INTER_AREA)
        x = (x.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
        y = np.asarray(self.session.run(None, {self.input_name: x})[0], dtype=np.float32)
        y = np.squeeze(y)
        if y.ndim != 2:
            raise DataFormatError(self.path, f"depth output has shape {y.shape}", expected="[1,1,h,w], [1,h,w] or [h,w]")
        if y.shape != (H, W):
            y = cv2.resize(y, (W, H), interpolation=cv2.INTER_LINEAR)
        return np.where(np.isfinite(y) & (y > 0), y, 0).astype(np.float32)
