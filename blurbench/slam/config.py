"""``SlamConfig``: every option of ``blurbench slam`` (units and defaults in the help texts).

Top-level fields become CLI options (``--width``, ``--blur-handling``, ...); the nested sections ``tracking``,
``mapping``, ``growth`` and ``loop`` are set with ``--set tracking.levels=4`` or a ``--config`` file.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .gaussians import GrowthConfig
from .loop import LoopConfig
from .mapping import MappingConfig
from .tracking import TrackingConfig

BLUR_HANDLING = ("detector", "off", "all")


def _f(default, help_text: str):
    return field(default=default, metadata={"help": help_text})


@dataclass
class SlamConfig:
    """Options of ``blurbench slam``."""

    width: int = _f(320, "processing width in pixels (frames and intrinsics are resized to it)")
    height: int = _f(240, "processing height in pixels")
    start: int = _f(0, "first frame of the sequence to use")
    max_frames: int | None = _f(None, "at most this many frames (unset: all)")
    stride: int = _f(1, "use every stride-th frame")
    device: str = _f("cpu", "torch device (cpu, cuda, cuda:0, ...)")
    threads: int | None = _f(None, "torch CPU threads (unset: torch's default)")
    seed: int = _f(0, "random seed (mapping frame sampling, densification)")
    blur_handling: str = _f("detector", "detector: route frames by the blur detector (sharp / deblurred / failed); "
                                        "off: every frame is sharp (ablation); all: every frame is treated as "
                                        "blurry, deblurred and mapped with its blur model (ablation, like peers that "
                                        "assume all frames are blurry)")
    detector: str | None = _f(None, "detector.json from `blurbench rank-metrics` (unset: the committed "
                                    "reports/study/detector.json)")
    threshold: str = _f("relative", "blur threshold policy: relative (blurry below threshold_ratio x the 90th "
                                    "percentile of the recent frames' sharpness; default, because a threshold "
                                    "calibrated on other images misfires on a new scene: see `blurbench bench slam`) "
                                    "or fixed (the detector's calibrated threshold, as in the paper)")
    threshold_ratio: float = _f(0.8, "threshold=relative: blurry when sharpness < ratio x the running statistic")
    threshold_window: int = _f(30, "threshold=relative: frames in the running statistic")
    deblurrer: str = _f("richardson_lucy", "deblurrer for blurry frames: richardson_lucy (RL-TV with the per-pixel "
                                           "motion kernel from the tracker's velocity and depth), wiener, onnx, none")
    deblur_model: str | None = _f(None, "deblurrer=onnx: path of the ONNX network")
    success_test: str = _f("robust", "deblurring success test: robust (the Laplacian ratio after a Gaussian of 2 px, "
                                     "failed above 0.9: amplified pixel noise does not count as sharpening) or paper "
                                     "(the authors' ratio on the raw images, failed above 0.99); either needs the "
                                     "frame severely blurry too")
    deblur_iterations: int = _f(20, "richardson_lucy: iterations")
    exposure_fraction: float | None = _f(None, "exposure as a fraction of the frame interval for blur kernels and "
                                               "virtual sub-frames (unset: 0.5)")
    deblurred_target: str = _f("deblurred", "what deblurred keyframes are mapped against: deblurred (the deblurred "
                                            "image, sharp render; the paper's routing) or blur_model (the "
                                            "observation, through n_sub virtual sub-frames along the exposure)")
    n_sub: int = _f(3, "virtual sub-frames rendered per modelled-blur frame (paper: 3; authors: 5 TUM, 7 Replica)")
    refine_with_map: bool = _f(False, "refine every tracked pose against a render of the map (frame-to-model); "
                                      "off by default: measured, it raised the ATE (demo, 30 frames: 0.16 vs "
                                      "0.07 cm; redkitchen, 150 frames: 1.85 vs 1.46 cm), because the map's "
                                      "renders carry its own errors into every frame")
    track_previous: bool = _f(True, "track each frame against the previous frame first and start the alignment "
                                    "to the last keyframe from that pose (a short baseline keeps the first "
                                    "guess in the basin of convergence)")
    track_on: str = _f("observed", "image deblurred frames are tracked with, and tracked against as keyframes: "
                                   "observed (the blurry frame itself; default: measured on the demo, ATE "
                                   "0.0029 vs 0.0102 cm, because the classical deblurrer's ringing misleads the "
                                   "photometric term more than the blur does; see `blurbench bench slam`) or "
                                   "deblurred (the deblurrer's output, as in the paper; mapping uses it either way)")
    blur_aware_tracking: bool = _f(True, "blurry frames: after the plain alignment, re-blur the keyframe with the "
                                         "camera motion of each exposure in exposure_candidates and align to it; the "
                                         "best fit is the frame's exposure estimate (for the deblurring kernel and "
                                         "the virtual sub-frames) and its pose replaces the plain one when better "
                                         "(see the bench slam row 'no blur-aware tracking')")
    exposure_candidates: tuple[float, ...] = _f((0.25, 0.5, 0.75, 1.0), "blur_aware_tracking: exposures tried, as "
                                                                         "fractions of the frame interval (0, the "
                                                                         "plain alignment, always competes)")
    failed_pose: str = _f("tracked", "pose of a frame whose deblurring failed: tracked (the alignment of the "
                                     "observation, when the tracker reports success) or predicted (constant "
                                     "velocity, the paper's Algorithm 1)")
    keyframe_translation_m: float = _f(0.12, "new keyframe after this much translation from the last one (m; "
                                             "with 12 degrees rather than 0.06 m and 6 degrees: fewer keyframes, "
                                             "so less mapping time on the demo path; the bench slam row 'dense "
                                             "keyframes' measures what it costs)")
    keyframe_rotation_deg: float = _f(12.0, "... or this much rotation (degrees)")
    keyframe_overlap: float = _f(0.7, "... or when less than this fraction of the frame's valid pixels re-project "
                                      "into the last keyframe")
    keyframe_max_gap: int = _f(20, "... or after this many frames")
    keyframe_patience: int = _f(0, "a due keyframe waits up to this many frames for a frame the detector calls "
                                   "sharp (detector mode only; 0: never wait — measured, waiting cost held-out-view "
                                   "PSNR: fewer keyframes cover less; see the bench slam row 'keyframes wait for "
                                   "sharp frames')")
    keyframe_min_overlap: float = _f(0.5, "... but not once the overlap with the last keyframe drops below this")
    global_every: int = _f(20, "global adjustment (pose graph + map over all keyframes) every this many keyframes "
                               "(0: only at loops and the end)")
    global_iterations: int = _f(60, "mapping iterations of each global adjustment")
    global_min_gap: int = _f(10, "a loop closure optimises the pose graph (and moves the Gaussians) at once, but "
                                 "runs the mapping iterations over all keyframes only when the last such adjustment "
                                 "is at least this many keyframes old (a revisit closes loops at nearly every "
                                 "keyframe)")
    final_iterations: int = _f(200, "final refinement pass: mapping iterations over all keyframes (measured on "
                                    "the demo: 120 instead cost 0.01 dB of keyframe PSNR with blur handling but "
                                    "0.95 dB with --blur-handling off, whose blurry map needs longer, for 9 % "
                                    "more frames/s)")
    loop_closure: bool = _f(True, "detect and close loops (descriptor + geometric verification + pose graph)")
    depth_prior: str | None = _f(None, "ONNX monocular depth network for sequences without depth (metric depth, "
                                       "metres; see blurbench.slam.depth_prior)")
    checkpoint_every: int = _f(10, "write a checkpoint every this many keyframes (--resume continues from it)")
    write_renders: bool = _f(True, "write keyframe renders (renders/) and evaluate them against the sharp ground "
                                   "truth when it exists")
    heldout_every: int = _f(10, "hold one frame in this many out of mapping (frame k with k mod N = N/2 never "
                                "becomes a keyframe): the map is rendered at its estimated pose at the end and scored "
                                "against its sharp ground truth when the sequence has one (renders_heldout/; novel "
                                "views, the same frames for every configuration); 0: none")
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    growth: GrowthConfig = field(default_factory=GrowthConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)

    def __post_init__(self):
        from ..errors import ConfigError

        if self.blur_handling not in BLUR_HANDLING:
            raise ConfigError(f"blur_handling must be one of {', '.join(BLUR_HANDLING)}, got {self.blur_handling!r}")
        if self.width < 32 or self.height < 24:
            raise ConfigError(f"processing size {self.width}x{self.height} is too small (at least 32x24)")
        if self.deblurred_target not in ("deblurred", "blur_model"):
            raise ConfigError(f"deblurred_target must be deblurred or blur_model, got {self.deblurred_target!r}")
        if self.track_on not in ("deblurred", "observed"):
            raise ConfigError(f"track_on must be deblurred or observed, got {self.track_on!r}")
        if self.stride < 1:
            raise ConfigError("stride must be >= 1")
        if self.failed_pose not in ("tracked", "predicted"):
            raise ConfigError(f"failed_pose must be tracked or predicted, got {self.failed_pose!r}")
        if any(not 0 < f <= 2 for f in self.exposure_candidates):
            raise ConfigError(f"exposure_candidates must lie in (0, 2], got {self.exposure_candidates}")
        if self.exposure_fraction is not None and not 0 <= self.exposure_fraction <= 1:
            raise ConfigError("exposure_fraction must be in [0, 1]")
        if self.heldout_every < 0 or self.heldout_every == 1:
            raise ConfigError("heldout_every must be 0 (none) or at least 2")
