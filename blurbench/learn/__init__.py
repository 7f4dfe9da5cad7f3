"""``blurbench.learn``: the networks trained here: the learned blur detector (``blurbench train detector``) and the
learned deblurrer (``blurbench train deblur``).

Floor 3 (ARCHITECTURE.md, Layers): it stands on ``synth/`` (the training pairs), ``metrics/`` (the statistics, the
registered ONNX metric ``learned_cnn``) and ``datasets/``; nothing below imports it. Modules: ``data`` (training
sets from the training sources only, the manifest, the held-out rule), ``model`` (the CNN), ``train`` (loss,
loop, validation, checkpoints), ``export`` (ONNX, sidecar, timing, shipping), ``evaluate`` (held-out sources),
``detector`` (all of it behind one call); for the deblurrer ``deblur_data`` (training pairs with the mid / random /
nearest targets, the held-out rule), ``deblur_model`` (the NAFNet-style U-Net), ``deblur_train`` (loss, loop,
validation PSNR, export, shipping, all behind ``train_deblur``); shared by both: ``loop`` (device, schedule, the
training loop with checkpoints and exact resume, curves, ONNX export, timing). Public names are imported on first
access, so the command line builds without torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import lazy_exports

_EXPORTS = {"TrainData": "data", "TrainConfig": "train", "train_detector": "detector",
            "evaluate_detector": "evaluate", "SharpnessNet": "model", "export_model": "export", "ship_model": "export",
            "train_on_pairs": "train", "DeblurData": "deblur_data", "DeblurTrainConfig": "deblur_train",
            "train_deblur": "deblur_train", "DeblurNet": "deblur_model"}

__all__ = list(_EXPORTS)

if TYPE_CHECKING:
    from .data import TrainData
    from .deblur_data import DeblurData
    from .deblur_model import DeblurNet
    from .deblur_train import DeblurTrainConfig, train_deblur
    from .detector import train_detector
    from .evaluate import evaluate_detector
    from .export import export_model, ship_model
    from .model import SharpnessNet
    from .train import TrainConfig, train_on_pairs


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
