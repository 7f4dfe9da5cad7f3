"""``SlamConfig``: every option of ``blurbench slam`` (unit and default of each in its help text).

Top-level fields become CLI options (``--width``, ``--failed-pose``, ...); the nested sections ``frontend``,
``tracking``, ``mapping``, ``growth`` and ``loop`` are set with ``--set tracking.levels=4`` or a ``--config`` file
(``blurbench slam --list-options`` prints them all). ``frontend`` (:class:`FrontendConfig`) has one sub-section per
deblurrer, named after it, holding that deblurrer's options (``--set frontend.richardson_lucy.iterations=30``);
those of a deblurrer other than the selected one are refused, and left out of ``config.yaml``. The front end's
most used options keep their top-level names as shortcuts (:data:`SLAM_ALIASES`: ``--blur-handling``,
``--threshold``, ``--deblurrer``, ...). The sections' dataclasses live here rather than beside the code that uses
them (``frontend.py``, ``deblur.py``, ``tracking.py``, ``mapping.py``, ``gaussians.py``, ``loop.py``, which
re-export them), so that building the command line imports neither torch nor OpenCV. Each option's help is its
field's ``help`` metadata.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from ..errors import ConfigError

BLUR_HANDLING = ("detector", "off", "all")
DEBLURRED_TARGETS = ("deblurred", "blur_model")
TRACK_ON = ("observed", "deblurred")
TRACK_REFERENCES = ("last", "sharp")
FAILED_POSES = ("tracked", "predicted")
RESTORE_FRAMES = ("keyframes", "all")
SLAM_MODES = ("sequential", "parallel")
"""How the front end and the map back end share the run (:mod:`blurbench.slam.backend`)."""
KERNELS = ("huber", "student_t")
"""Robust kernels of the tracker (:func:`blurbench.slam.tracking.robust_weights`)."""
IMPLEMENTATIONS = ("auto", "torch")
"""Of a computation with a native kernel (``tracking.implementation``, ``mapping.ssim_implementation``): ``auto``
the kernel where it can run, else torch; ``torch`` the torch reference always."""
LOOP_BACKENDS = ("auto", "pycolmap", "opencv")
"""Absolute-pose back-ends of loop verification (re-exported as ``blurbench.slam.loop.BACKENDS``)."""
EXPOSURE_MODELS = ("affine", "per_scale")
"""How the mapper's exposure compensation ``exp(a)·I + b`` is shared over the colour loss's scales
(:class:`MappingConfig` ``exposure_model``)."""


def _f(default, help_text: str, choices: tuple | None = None):
    meta: dict = {"help": help_text}
    if choices is not None:
        meta["choices"] = tuple(choices)
    return field(default=default, metadata=meta)


@dataclass
class TrackingConfig:
    """Options of :func:`blurbench.slam.tracking.track` (defaults tuned on 7-Scenes redkitchen and the demo scene at
    320×240). ``ok`` below is :attr:`~blurbench.slam.tracking.TrackResult.ok`, the tracker's success test."""

    levels: int = _f(3, "pyramid levels used (1 = finest only; prepare_frame must have built at least that many)")
    iterations: tuple[int, ...] = _f((10, 15, 20), "Gauss–Newton/LM iterations per pyramid level, finest first (a "
                                                   "shorter tuple repeats its last entry for further levels)")
    photometric_weight: float = _f(1.0, "λ_I: weight of the normalised photometric cost (0 switches it off)")
    depth_weight: float = _f(1.0, "λ_D: weight of the normalised depth cost (0 switches it off)")
    kernel: str = _f("huber", "robust kernel: huber or student_t", choices=KERNELS)
    huber_k_photometric: float = _f(1.345, "Huber threshold of the photometric residuals in units of their robust "
                                           "scale σ (1.345: 95 % efficiency on Gaussian noise)")
    huber_k_depth: float = _f(1.345, "Huber threshold of the depth residuals in units of their robust scale σ")
    student_t_nu: float = _f(5.0, "degrees of freedom of the Student-t kernel")
    sigma_floor_photometric: float = _f(1e-3, "lower bound of the photometric robust scale (intensity; exact "
                                              "synthetic data would otherwise give σ → 0)")
    sigma_floor_depth_m: float = _f(1e-4, "lower bound of the depth robust scale (metres)")
    min_depth_m: float = _f(0.1, "closest depth used, for reference pixels and current-frame samples (metres)")
    max_depth_m: float = _f(8.0, "farthest depth used (metres)")
    min_gradient: float = _f(0.01, "finest-level pixel selection threshold on the intensity gradient magnitude "
                                   "(intensity per pixel; 0.01 ≈ 2.5 sRGB codes per pixel)")
    max_pixels: int = _f(6000, "the most reference pixels per level; above it, high-gradient pixels "
                               "(≥ min_gradient) fill 3/4 of the budget and a uniform subset of the others (which "
                               "still carry the depth term) the rest, both spatially uniform (strided)")
    affine_brightness: bool = _f(True, "estimate an affine brightness change (a, b) between the frames")
    depth_noise_power: float = _f(0.0, "exponent p of the depth noise model σ_D(Z') = σ_D · Z'^p (Z' in metres; "
                                       "0: constant, 2: structured light (Kinect), 1: stereo-like)")
    edge_margin_px: int = _f(1, "reference pixels within this many pixels (at their level) of a depth edge or hole "
                                "are not used: their back-projection is unreliable (mixed pixels, and on Kinect data "
                                "the colour and depth cameras are not registered)")
    lm_lambda_init: float = _f(1e-4, "initial Levenberg–Marquardt damping μ (relative to diag H)")
    lm_lambda_max: float = _f(1e4, "largest Levenberg–Marquardt damping μ (relative to diag H)")
    tol_translation_m: float = _f(1e-5, "a level converges when a step is smaller than this (metres) and than "
                                        "tol_rotation_rad")
    tol_rotation_rad: float = _f(1e-5, "see tol_translation_m (radians)")
    min_valid_pixels: int = _f(300, "fewest finest-level pixels with a valid photometric residual for ok")
    min_valid_ratio: float = _f(0.3, "smallest fraction of the selected pixels that land in the current image for "
                                     "ok (0..1)")
    min_inlier_ratio: float = _f(0.5, "smallest inlier fraction for ok (0..1)")
    inlier_photometric: float = _f(0.1, "photometric inlier bound (intensity)")
    inlier_depth_m: float = _f(0.03, "depth inlier bound inlier_depth_m + inlier_depth_rel · Z': its constant part "
                                     "(metres)")
    inlier_depth_rel: float = _f(0.02, "see inlier_depth_m: the part proportional to the depth Z'")
    max_scale_photometric: float = _f(0.05, "largest robust photometric residual scale (1.4826 · median |r|) at the "
                                            "finest level's solution for ok (intensity; a robust statistic: the raw "
                                            "RMS is dominated by occlusions and the unregistered depth edges of "
                                            "Kinect data)")
    max_scale_photometric_blurry: float = _f(0.08, "max_scale_photometric for an alignment with a frame routed "
                                                   "blurry on either side (the SLAM tracker: blur raises "
                                                   "the photometric residual of a correct alignment; measured on "
                                                   "kitchen-fast inputs the benchmark does not score, seeds 100-103, "
                                                   "correct alignments next to a burst frame reach 0.075; equal to "
                                                   "max_scale_photometric: one bound for all)")
    max_scale_depth_m: float = _f(0.05, "largest robust depth residual scale at the finest level's solution for ok "
                                        "(metres)")
    max_translation_m: float = _f(1.0, "largest plausible translation between the two frames for ok (metres)")
    max_rotation_deg: float = _f(45.0, "largest plausible rotation between the two frames for ok (degrees)")
    implementation: str = _f("auto", "auto: each iteration's warp, residuals, robust scales, cost and normal "
                                     "equations by the native kernel (blurbench/native/track.cpp) for CPU float32 "
                                     "frames when it can be had, else by torch; torch: the torch reference always "
                                     "(the same alignment to rounding, ~4x slower per alignment on CPU)",
                             choices=IMPLEMENTATIONS)

    def __post_init__(self) -> None:
        if isinstance(self.iterations, int):
            self.iterations = (self.iterations,)
        self.iterations = tuple(int(v) for v in self.iterations)
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first invalid field."""
        if self.levels < 1:
            raise ConfigError(f"TrackingConfig.levels must be >= 1, got {self.levels}")
        if not self.iterations or any(v < 0 for v in self.iterations):
            raise ConfigError(f"TrackingConfig.iterations must be non-negative counts, got {self.iterations}")
        if self.kernel not in KERNELS:
            raise ConfigError(f"TrackingConfig.kernel must be one of {', '.join(KERNELS)}, not {self.kernel!r}")
        if self.implementation not in IMPLEMENTATIONS:
            raise ConfigError(f"TrackingConfig.implementation (tracking.implementation) must be one of "
                              f"{', '.join(IMPLEMENTATIONS)}, not {self.implementation!r}")
        if self.photometric_weight < 0 or self.depth_weight < 0 or self.photometric_weight + self.depth_weight <= 0:
            raise ConfigError("TrackingConfig.photometric_weight and depth_weight must be >= 0 and not both 0, got "
                              f"{self.photometric_weight}, {self.depth_weight}")
        for name in ("huber_k_photometric", "huber_k_depth", "student_t_nu", "sigma_floor_photometric",
                     "sigma_floor_depth_m", "lm_lambda_max", "inlier_photometric", "max_scale_photometric",
                     "max_scale_photometric_blurry", "max_scale_depth_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"TrackingConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise ConfigError(f"TrackingConfig depth range must satisfy 0 < min_depth_m < max_depth_m, got "
                              f"{self.min_depth_m}, {self.max_depth_m}")
        if self.max_pixels < 16:
            raise ConfigError(f"TrackingConfig.max_pixels must be >= 16, got {self.max_pixels}")
        for name in ("min_valid_ratio", "min_inlier_ratio"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"TrackingConfig.{name} must lie in [0, 1], got {getattr(self, name)}")

    def iterations_at(self, level: int) -> int:
        """Iterations at pyramid ``level`` (0 = finest)."""
        return self.iterations[min(level, len(self.iterations) - 1)]


@dataclass
class MappingConfig:
    """Options of :class:`blurbench.slam.mapping.Mapper` (learning rates are Adam step sizes in the parameter's
    units)."""

    iterations: int = _f(30, "iterations per new keyframe (the most, with iterations_per_frame)")
    iterations_per_frame: int = _f(0, "when > 0: a new keyframe gets this many iterations per frame since the "
                                      "previous keyframe, between iterations_min and iterations (0: always "
                                      "iterations)")
    iterations_min: int = _f(5, "the fewest iterations a keyframe gets with iterations_per_frame")
    window: int = _f(10, "keyframes in the sliding window (the newest ones)")
    lambda_rgb: float = _f(0.8, "weight of the colour loss")
    lambda_depth: float = _f(0.2, "weight of the depth loss (L1 on pixels with valid observed depth)")
    ssim_weight: float = _f(0.2, "colour loss (1 − ssim_weight)·L1 + ssim_weight·(1 − SSIM)")
    ssim_implementation: str = _f("auto", "the SSIM of the colour loss (blurbench.ssim.ssim_torch): auto: the "
                                          "native kernel (blurbench/native/ssim.cpp) on CPU when it can be had, "
                                          "else banded matrix products in torch; torch: torch always (the same "
                                          "loss to rounding, slower)", choices=IMPLEMENTATIONS)
    lambda_scale: float = _f(10.0, "weight of the elongation regulariser")
    max_anisotropy: float = _f(10.0, "r_max: the largest axis ratio of a Gaussian that costs nothing")
    w_sharp: float = _f(2.0, "loss weight of keyframes the detector calls sharp")
    w_deblur: float = _f(1.0, "loss weight of deblurred keyframes")
    w_fail: float = _f(0.1, "loss weight of keyframes whose deblurring failed")
    lr_means: float = _f(2e-4, "learning rate of the Gaussian centres (metres)")
    lr_quats: float = _f(1e-3, "learning rate of the Gaussian rotations (quaternions)")
    lr_log_scales: float = _f(5e-3, "learning rate of the Gaussian log-scales")
    lr_opacity: float = _f(5e-2, "learning rate of the Gaussian opacity logits")
    lr_colors: float = _f(5e-3, "learning rate of the Gaussian colours")
    lr_exposure: float = _f(1e-2, "learning rate of the per-keyframe exposure (a, b)")
    lr_pose: float = _f(5e-4, "keyframe pose refinement (local bundle adjustment through the map): Adam step on the "
                              "se(3) increment")
    optimize_poses: bool = _f(False, "refine keyframe poses through the map (lr_pose). Off by default, measured side "
                                     "by side at 320×240: on the demo (90 frames, mixed blur, exact depth) it raised "
                                     "the ATE from 0.016 to 0.10 cm and lowered the keyframe PSNR from 29.6 to "
                                     "28.0 dB (a map still converging pulls the poses towards its own errors); on "
                                     "7-Scenes redkitchen (500 real frames) it lowered the ATE only from 4.52 to "
                                     "4.43 cm")
    densify_every: int = _f(20, "densify/prune every this many iterations (0: never)")
    densify_fraction: float = _f(0.01, "at each densification, the Gaussians with the largest mean screen-space "
                                       "positional gradient — this fraction of those seen since the last one — are "
                                       "cloned (small) or split (large). A fraction rather than an absolute gradient "
                                       "threshold, because the gradient's scale depends on the loss normalisation "
                                       "and image size")
    split_scale_m: float = _f(0.02, "Gaussians larger than this (metres, largest axis) are split, smaller ones "
                                    "cloned")
    prune_opacity: float = _f(0.005, "prune Gaussians whose opacity falls below this")
    prune_scale_m: float = _f(0.5, "prune Gaussians whose largest axis exceeds this (metres)")
    max_gaussians: int = _f(200000, "densification adds no Gaussians beyond this many")
    local_map: bool = _f(True, "optimise only the Gaussians the window's keyframes can see (their centres, grown by "
                               "3σ, inside a window view); the images are the same, the cost no longer grows with "
                               "the whole map")
    near: float = _f(0.05, "near clipping distance of the renders (metres)")
    far: float = _f(20.0, "far clipping distance of the renders (metres)")
    seed: int = _f(0, "random seed (the window keyframe drawn per iteration)")
    # the parts of the map's blur handling, each switchable for an ablation (issue 15); every default is the full
    # system, and with all of them at their defaults the mapper runs exactly as before they existed
    fallback: bool = _f(True, "failed keyframes (deblurring did not help) are mapped through n_sub virtual "
                              "sub-frames along their exposure against the observation (BRIEF §3, Algorithm 1); "
                              "false: through one render at the keyframe pose, as a sharp frame would be (the "
                              "paper's 'without fallback' ablation; the loss weight stays w_fail)")
    subframe_render: bool = _f(True, "every keyframe whose blur is modelled (failed ones with fallback, deblurred "
                                     "ones with deblurred_target=blur_model or blur_handling=all, keyframes "
                                     "re-judged blurry) is rendered as the linear-light average of n_sub virtual "
                                     "sub-frames along its exposure; false: one render at its mid-exposure pose "
                                     "against the same target")
    exposure: bool = _f(True, "exposure compensation: the render is compared as exp(a)·I + b with (a, b) learned "
                              "per keyframe and colour channel (lr_exposure); false: as it is (a = b = 0, never "
                              "optimised)")
    exposure_model: str = _f("affine", "affine: one (a, b) per keyframe shared by every scale of the colour loss; "
                                       "per_scale: one (a, b) per keyframe and per scale (loss_scales; BRIEF §4). "
                                       "The full-resolution one is applied to the written renders",
                             choices=EXPOSURE_MODELS)
    loss_scales: int = _f(1, "scales of the colour loss: the render and its target at full resolution and halved "
                             "(2×2 mean) loss_scales − 1 times, the colour terms averaged over the scales (1: full "
                             "resolution only; the coarsest scale needs 11 px per side for SSIM)")
    class_weights: bool = _f(True, "weight each keyframe's loss by its class (w_sharp, w_deblur, w_fail); false: "
                                   "every keyframe weighs 1")
    rejudge_keyframes: bool = _f(True, "keyframes routed sharp before the threshold had a history (the relative "
                                       "policy's warm-up) are re-judged at each new keyframe, and those now below "
                                       "the threshold are mapped through their blur model; false: a keyframe keeps "
                                       "the class it was made with")
    # the Blur Proposal Network (blurbench.slam.bpn; issue 15 part 1). Off by default until the benchmark decides
    bpn: bool = _f(False, "Blur Proposal Network (BRIEF §4, from BAGS): deblurred and failed keyframes (each virtual "
                          "sub-frame of a failed one) are compared through a learned per-pixel KxK blur kernel and "
                          "mask, C_out = (1 − m)·C + m·(C ⊗ h), applied in linear light; one network for the map, "
                          "an embedding per keyframe; sharp keyframes never. Only the loss sees it: renders and "
                          "held-out views stay the sharp map")
    bpn_kernel_sizes: tuple[int, ...] = _f((3, 5, 9), "BPN kernel sizes K (odd, increasing), coarse to fine; the "
                                                      "kernel is applied at the mapping resolution at every stage")
    bpn_switch_iterations: tuple[int, ...] = _f((30, 50), "BPN: a keyframe moves to the next kernel size after this "
                                                          "many mapping iterations with it in the optimised window "
                                                          "(one entry fewer than bpn_kernel_sizes; authors: 30, 50)")
    bpn_embedding_dim: int = _f(32, "BPN: length of the learned per-keyframe embedding")
    bpn_hidden: int = _f(32, "BPN: hidden channels of the network (its width)")
    bpn_downsample: int = _f(2, "BPN: the network runs at 1/n of the mapping resolution (inputs averaged over n x n "
                                "pixels), each proposed kernel serving its n x n pixels (the mask upsampled "
                                "bilinearly); the kernels are applied at the mapping resolution. 1: a kernel per "
                                "pixel (the BPN's share of a mapping step about 1.5x that of 2, at 160x120)")
    bpn_frequencies: int = _f(4, "BPN: Fourier frequencies of the pixel-coordinate positional encoding (sin and cos "
                                 "of 2^k·π·x and 2^k·π·y, k = 0 .. n − 1; 0: none)")
    bpn_lambda_sparse: float = _f(0.01, "BPN: weight of the mask sparsity loss λ_sparse·mean(m) (BRIEF §4)")
    lr_bpn: float = _f(5e-3, "BPN: learning rate of the network's weights and the keyframe embeddings")
    # virtual sub-frame trajectory optimisation (issue 15 part 3)
    subframe_poses: bool = _f(False, "keyframes mapped through virtual sub-frames also optimise their exposure start "
                                     "and end poses (an se(3) increment on each, lr_subframe_pose, regularised "
                                     "towards the tracker's estimate by lambda_subframe_prior), folded back after "
                                     "each optimisation like the keyframe pose increments; false: the exposure "
                                     "stays the tracker's")
    lr_subframe_pose: float = _f(1e-3, "learning rate of the exposure start / end pose increments (se(3): metres, "
                                       "radians)")
    lambda_subframe_prior: float = _f(0.01, "weight λ_traj of λ_traj·(‖ξ_start‖² + ‖ξ_end‖²), ξ the twist from the "
                                            "tracker's exposure start / end pose to the current one (metres, "
                                            "radians). Small, because a failed keyframe's colour loss weighs only "
                                            "w_fail: on the demo test (a quarter-length exposure, 150 iterations) "
                                            "0.01 cuts the start / end pose errors by 63 % / 85 %, 1.0 by only "
                                            "22 % / 17 %")

    def __post_init__(self) -> None:
        self.bpn_kernel_sizes = tuple(int(k) for k in self.bpn_kernel_sizes)
        self.bpn_switch_iterations = tuple(int(k) for k in self.bpn_switch_iterations)
        ks, sw = self.bpn_kernel_sizes, self.bpn_switch_iterations
        if not ks or any(k < 1 or k % 2 == 0 for k in ks) or any(b <= a for a, b in zip(ks, ks[1:])):
            raise ConfigError(f"MappingConfig.bpn_kernel_sizes (mapping.bpn_kernel_sizes) must be odd, increasing "
                              f"sizes >= 1, got {ks}")
        if len(sw) != len(ks) - 1 or any(s < 0 for s in sw) or any(b < a for a, b in zip(sw, sw[1:])):
            raise ConfigError(f"MappingConfig.bpn_switch_iterations (mapping.bpn_switch_iterations) must be "
                              f"{len(ks) - 1} non-decreasing counts >= 0 (one fewer than bpn_kernel_sizes {ks}), "
                              f"got {sw}")
        for name in ("bpn_embedding_dim", "bpn_hidden", "bpn_downsample"):
            if getattr(self, name) < 1:
                raise ConfigError(f"MappingConfig.{name} (mapping.{name}) must be >= 1, got {getattr(self, name)}")
        for name in ("bpn_frequencies", "bpn_lambda_sparse", "lambda_subframe_prior"):
            if getattr(self, name) < 0:
                raise ConfigError(f"MappingConfig.{name} (mapping.{name}) must be >= 0, got {getattr(self, name)}")
        for name in ("lr_bpn", "lr_subframe_pose"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"MappingConfig.{name} (mapping.{name}) must be > 0, got {getattr(self, name)}")
        if self.ssim_implementation not in IMPLEMENTATIONS:
            raise ConfigError(f"MappingConfig.ssim_implementation (mapping.ssim_implementation) must be one of "
                              f"{', '.join(IMPLEMENTATIONS)}, not {self.ssim_implementation!r}")
        if self.exposure_model not in EXPOSURE_MODELS:
            raise ConfigError(f"MappingConfig.exposure_model (mapping.exposure_model) must be one of "
                              f"{', '.join(EXPOSURE_MODELS)}, not {self.exposure_model!r}")
        if self.loss_scales < 1:
            raise ConfigError(f"MappingConfig.loss_scales (mapping.loss_scales) must be >= 1, got {self.loss_scales}")


@dataclass
class GrowthConfig:
    """How new Gaussians are seeded from an RGB-D frame (:meth:`blurbench.slam.gaussians.GaussianMap.seed_mask`)."""

    stride: int = _f(2, "seed one Gaussian per stride x stride pixel block (at the mapping resolution). 2 by "
                        "default: on the views the map was not trained on (held-out frames of the kitchen suite, "
                        "`blurbench bench slam`) it renders at least as well as a Gaussian per pixel and maps twice "
                        "as fast; stride 1 fits the training views themselves closer (one sharp 320x240 demo view: "
                        "34.8 dB in 100 iterations against 28.1 dB from stride 2)")
    init_opacity: float = _f(0.7, "initial opacity of a new Gaussian (sigmoid of its logit)")
    scale_factor: float = _f(0.6, "initial isotropic scale = scale_factor · stride · depth / f (metres), a fraction "
                                  "of the seeding block's footprint (on one sharp demo view, 100 iterations from "
                                  "stride 1: 37.6 dB with 0.6 against 34.8 dB with 1.0, and 20 % less time per "
                                  "iteration: less overlap per pixel)")
    alpha_below: float = _f(0.6, "seed only where the map's rendered alpha is below this (holes) ... (demo, 90 "
                                 "frames: 0.6 gives 261k Gaussians, 0.52 frames/s, 27.98 dB; 0.95 gives 332k, 0.40 "
                                 "frames/s, 28.23 dB)")
    depth_error_m: float = _f(0.05, "... or where the observed depth is closer than the rendered one by more than "
                                    "this plus 2 % of the depth (something new in front of the map; metres)")


@dataclass
class LoopConfig:
    """Options of loop detection and verification (unit and default in each help text)."""

    min_time_gap_s: float = _f(10.0, "a candidate must be at least this many seconds away from the query in time")
    min_keyframe_gap: int = _f(0, "... and at least this many keyframes away in insertion order (0: no rule)")
    max_candidates: int = _f(5, "candidates returned by candidates() (best first) and verified by detect()")
    min_score: float = _f(0.0, "candidates need a bag-of-words similarity (DBoW2 L1 score, 0..1) above this")
    orb_features: int = _f(2000, "ORB features per keyframe")
    orb_scale_factor: float = _f(1.2, "ORB pyramid scale step")
    orb_levels: int = _f(8, "ORB pyramid levels")
    orb_fast_threshold: int = _f(12, "FAST corner threshold (grey levels); lower finds corners on blurrier images")
    vocabulary_size: int = _f(512, "words of the online binary vocabulary")
    vocabulary_iterations: int = _f(10, "k-majority iterations per vocabulary build")
    vocabulary_sample: int = _f(20000, "descriptors sampled (at most) to build the vocabulary")
    vocabulary_regrowth: float = _f(2.0, "rebuild the vocabulary when the descriptor count has grown by this factor")
    ratio: float = _f(0.8, "Lowe's ratio test: best Hamming distance < ratio × second best (both directions)")
    cross_check: bool = _f(True, "keep only mutual best matches")
    max_hamming: int = _f(80, "matches with a larger Hamming distance (bits of 256) are dropped")
    depth_min_m: float = _f(0.1, "lift keypoints with depth in [depth_min_m, depth_max_m] only (metres)")
    depth_max_m: float = _f(10.0, "see depth_min_m")
    depth_edge_window: int = _f(5, "depth-discontinuity test window (depth pixels, odd; 0 or 1: off)")
    depth_edge_rel: float = _f(0.1, "drop a keypoint when the depth in its window spans more than this fraction "
                                     "of its depth")
    ransac_max_error_px: float = _f(4.0, "RANSAC inlier threshold on the reprojection error (pixels)")
    ransac_confidence: float = _f(0.9999, "RANSAC confidence")
    min_matches: int = _f(20, "fewer descriptor matches (with valid depth) than this: rejected before RANSAC")
    min_inliers: int = _f(20, "accept a loop with at least this many inliers ...")
    min_inlier_ratio: float = _f(0.5, "... and at least this inlier fraction of the lifted matches")
    sigma_px_floor: float = _f(1.0, "information: smallest reprojection noise assumed (pixels)")
    sigma_t_floor_m: float = _f(0.02, "information: model-error floor on the translation std (metres)")
    sigma_r_floor_rad: float = _f(0.02, "information: model-error floor on the rotation std (radians)")
    backend: str = _f("auto", "absolute pose: auto (pycolmap when importable, else OpenCV) | pycolmap | opencv",
                      choices=LOOP_BACKENDS)
    seed: int = _f(0, "random seed (vocabulary sampling, RANSAC)")

    def __post_init__(self) -> None:
        if self.backend not in LOOP_BACKENDS:
            raise ConfigError(f"LoopConfig.backend: {self.backend!r} is not one of {LOOP_BACKENDS}")
        if self.backend == "pycolmap":
            from . import loop  # only for this choice: loop.py imports OpenCV and tries pycolmap

            if loop.pycolmap is None:
                raise ConfigError(f"LoopConfig.backend='pycolmap' but pycolmap cannot be imported "
                                  f"({loop._PYCOLMAP_ERROR}); install pycolmap or use backend='auto' / 'opencv'")
        checks = [("min_time_gap_s", self.min_time_gap_s >= 0), ("min_keyframe_gap", self.min_keyframe_gap >= 0),
                  ("max_candidates", self.max_candidates >= 1), ("orb_features", self.orb_features >= 10),
                  ("orb_levels", self.orb_levels >= 1), ("orb_scale_factor", self.orb_scale_factor > 1.0),
                  ("vocabulary_size", self.vocabulary_size >= 2),
                  ("vocabulary_iterations", self.vocabulary_iterations >= 1),
                  ("vocabulary_regrowth", self.vocabulary_regrowth > 1.0), ("ratio", 0 < self.ratio <= 1),
                  ("depth_min_m", 0 <= self.depth_min_m < self.depth_max_m),
                  ("depth_edge_window", self.depth_edge_window >= 0), ("depth_edge_rel", self.depth_edge_rel > 0),
                  ("ransac_max_error_px", self.ransac_max_error_px > 0),
                  ("ransac_confidence", 0 < self.ransac_confidence < 1), ("min_matches", self.min_matches >= 4),
                  ("min_inliers", self.min_inliers >= 4), ("min_inlier_ratio", 0 <= self.min_inlier_ratio <= 1),
                  ("sigma_px_floor", self.sigma_px_floor > 0), ("sigma_t_floor_m", self.sigma_t_floor_m >= 0),
                  ("sigma_r_floor_rad", self.sigma_r_floor_rad >= 0)]
        bad = [name for name, ok in checks if not ok]
        if bad:
            raise ConfigError(f"LoopConfig: invalid value for {', '.join(bad)} "
                              f"({', '.join(f'{b}={getattr(self, b)!r}' for b in bad)})")


# ----------------------------------------------------------------------------------------------------------------
# the front end (blurbench.slam.frontend) and the options of each deblurrer (blurbench.slam.deblur)

THRESHOLD_POLICIES = ("fixed", "relative")
"""Blurry-threshold policies (:func:`blurbench.slam.frontend.create_threshold_policy`)."""
SUCCESS_TESTS = ("robust", "paper")
ARNIQA_BLURRY_THRESHOLD = 0.81
"""The authors' "blurry" level on the ARNIQA-CSIQ scale (BRIEF §3)."""
ARNIQA_FAIL_SCORE = 0.45
"""The authors' "severely blurry" level of the deblurring failure test, ARNIQA-CSIQ scale."""
DEFAULT_THRESHOLD_POLICY = "relative"
"""The threshold policy when neither the options nor the detector file name one."""
DEFAULT_RELATIVE_RATIO = 0.8
"""The relative policy's ratio when neither the options nor the detector file give one."""
DEFAULT_RELATIVE_PERCENTILE = 90.0
"""The relative policy's percentile when neither the options nor the detector file give one."""
DEFAULT_FAIL_FRACTION = ARNIQA_FAIL_SCORE / ARNIQA_BLURRY_THRESHOLD
"""0.45 / 0.81: the severe level as a fraction of the blurry threshold, carried over to other detectors."""
MAX_LAPLACIAN_RATIO = 0.99
"""Deblurring failed when ``Var(∇²I_in) / Var(∇²I_deblurred)`` is above this (and the frame is severely
blurry)."""
WIENER_REGULARISERS = ("identity", "laplacian")
ONNX_COLOURS = ("srgb", "linear")


@dataclass
class RichardsonLucyOptions:
    """Options of the ``richardson_lucy`` deblurrer (:class:`blurbench.slam.deblur.RichardsonLucyDeblurrer`)."""

    iterations: int = _f(20, "Richardson–Lucy–TV iterations (a fixed count, no stopping rule: the cost is "
                             "predictable)")
    tv_weight: float = _f(0.002, "total-variation weight λ (0: plain Richardson–Lucy)")

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ConfigError(f"iterations must be >= 0, got {self.iterations}")
        if self.tv_weight < 0:
            raise ConfigError(f"tv_weight must be >= 0, got {self.tv_weight}")


@dataclass
class WienerOptions:
    """Options of the ``wiener`` deblurrer (:class:`blurbench.slam.deblur.WienerDeblurrer`: FFT deconvolution with
    the median motion of the blur field as one uniform kernel)."""

    balance: float = _f(1e-2, "noise-to-signal balance of the regulariser (> 0; larger: smoother, less ringing)")
    regulariser: str = _f("identity", "identity (constant noise-to-signal ratio) or laplacian (5-point Laplacian "
                                      "penalty)", choices=WIENER_REGULARISERS)

    def __post_init__(self) -> None:
        if not self.balance > 0:
            raise ConfigError(f"balance must be > 0, got {self.balance}")
        if self.regulariser not in WIENER_REGULARISERS:
            raise ConfigError(f"regulariser must be one of {', '.join(WIENER_REGULARISERS)}, "
                              f"not {self.regulariser!r}")


@dataclass
class OnnxOptions:
    """Options of the ``onnx`` deblurrer (:class:`blurbench.slam.deblur.OnnxDeblurrer`, a trained network through
    onnxruntime)."""

    path: str | None = _f(None, "the network: a .onnx file, or a bare name looked up as <weights>/deblur/NAME.onnx "
                                "(required with deblurrer=onnx)")
    colour: str = _f("srgb", "colour encoding of the network's input and output: srgb or linear",
                     choices=ONNX_COLOURS)
    multiple_of: int = _f(1, "reflect-pad height and width up to a multiple of this (many U-Nets need 8 or 16) and "
                             "crop the output back")
    input_name: str | None = _f(None, "the model input to feed (unset: its first)")
    output_name: str | None = _f(None, "the model output to read (unset: its first)")
    providers: tuple[str, ...] | None = _f(None, "onnxruntime execution providers, in order (unset: "
                                                 "CPUExecutionProvider)")

    def __post_init__(self) -> None:
        if self.colour not in ONNX_COLOURS:
            raise ConfigError(f"colour must be one of {', '.join(ONNX_COLOURS)}, not {self.colour!r}")
        if self.multiple_of < 1:
            raise ConfigError(f"multiple_of must be >= 1, got {self.multiple_of}")
        if self.providers is not None:
            self.providers = tuple(self.providers)


@dataclass
class LearnedOptions:
    """Options of the ``learned`` deblurrer (:class:`blurbench.slam.deblur.LearnedDeblurrer`: the network trained
    here by `blurbench train deblur`, through onnxruntime)."""

    model: str | None = _f(None, "the network: a .onnx file (e.g. your own EVSSM export; checked against the SHA-256 "
                                 "of a sidecar <model>.json when one lies beside it) (unset: the shipped "
                                 "blurbench/data/models/deblur_mid.onnx)")
    colour: str = _f("auto", "colour encoding of the network's input and output: auto (the sidecar's, else srgb), "
                             "srgb or linear", choices=("auto", *ONNX_COLOURS))
    multiple_of: int | None = _f(None, "reflect-pad height and width up to a multiple of this and crop back (unset: "
                                       "the sidecar's, else 1)")
    providers: tuple[str, ...] | None = _f(None, "onnxruntime execution providers, in order (unset: "
                                                 "CPUExecutionProvider)")

    def __post_init__(self) -> None:
        if self.colour not in ("auto", *ONNX_COLOURS):
            raise ConfigError(f"colour must be one of auto, {', '.join(ONNX_COLOURS)}, not {self.colour!r}")
        if self.multiple_of is not None and self.multiple_of < 1:
            raise ConfigError(f"multiple_of must be >= 1, got {self.multiple_of}")
        if self.providers is not None:
            self.providers = tuple(self.providers)


def _deblurrer_options(cls: type, name: str):
    """A section of :class:`FrontendConfig` holding the options of deblurrer ``name`` (written to config.yaml, and
    accepted with other than default values, only when ``deblurrer`` is ``name``)."""
    return field(default_factory=cls, metadata={"help": f"options of the {name} deblurrer (deblurrer={name} only)",
                                                "when": ("deblurrer", name)})


@dataclass
class FrontendConfig:
    """Options of the blur-aware front end (:class:`blurbench.slam.frontend.Router`): detector, threshold policy,
    deblurring and its success test. One section (``frontend``) of :class:`SlamConfig`; each deblurrer's own
    options are a sub-section named after it (``frontend.richardson_lucy.iterations``)."""

    blur_handling: str = _f("detector", "detector: route frames by the blur detector (sharp / blurry, a blurry one "
                                        "deblurred or failed); off: every frame is sharp (ablation); all: every "
                                        "frame is treated as blurry (deblurred as restore_frames says) and mapped "
                                        "with its blur model (ablation, like peers that assume all frames are "
                                        "blurry)", choices=BLUR_HANDLING)
    detector: str | None = _f(None, "detector.json from `blurbench rank-metrics` (unset: the committed "
                                    "reports/study/detector.json)")
    threshold_policy: str | None = _f(None, "blur threshold policy (unset: the detector file's threshold_policy, "
                                            "which the study chose by its rule: relative for the committed detector; "
                                            f"{DEFAULT_THRESHOLD_POLICY} for a file without one): relative (blurry "
                                            "below relative_ratio x the relative_percentile-th percentile of the "
                                            "recent frames' sharpness; a threshold calibrated on other images "
                                            "misfires on a new scene: reports/study/ranking.md) or fixed (the "
                                            "detector's calibrated threshold, as in the paper)",
                                      choices=THRESHOLD_POLICIES)
    relative_ratio: float | None = _f(None, "threshold_policy=relative: blurry when sharpness < ratio x the running "
                                            "statistic (unset: the detector file's calibrated ratio; "
                                            f"{DEFAULT_RELATIVE_RATIO} for a file without one)")
    relative_window: int = _f(30, "threshold_policy=relative: frames in the running statistic")
    relative_percentile: float | None = _f(None, "threshold_policy=relative: percentile of the window taken as the "
                                                 "sharp level (unset: the detector file's; "
                                                 f"{DEFAULT_RELATIVE_PERCENTILE:g} for a file without one)")
    relative_warmup: int = _f(5, "threshold_policy=relative: frames scored before it replaces the detector's fixed "
                                 "threshold")
    fail_fraction: float = _f(DEFAULT_FAIL_FRACTION, "failure test: the 'severely blurry' level as a fraction of "
                                                     "the blurry threshold (authors: 0.45/0.81 on ARNIQA)")
    fail_score: float | None = _f(None, "failure test: the 'severely blurry' level in the detector's own units "
                                        "(overrides fail_fraction)")
    success_test: str = _f("robust", "deblurring success test: robust (the Laplacian ratio after a Gaussian of "
                                     "success_sigma_px, failed above robust_max_ratio: amplified pixel noise does not "
                                     "count as sharpening) or paper (the authors' ratio on the raw images, failed "
                                     "above max_laplacian_ratio); either needs the frame severely blurry too",
                           choices=SUCCESS_TESTS)
    max_laplacian_ratio: float = _f(MAX_LAPLACIAN_RATIO, "success_test=paper: deblurring failed above this "
                                                         "Var(∇²I_in)/Var(∇²I_deblurred)")
    success_sigma_px: float = _f(2.0, "success_test=robust: Gaussian σ in pixels before the Laplacian")
    robust_max_ratio: float = _f(0.9, "success_test=robust: deblurring failed above this ratio (it must raise the "
                                      "edge energy at the σ scale by at least 1/0.9 ≈ 11 %)")
    deblurrer: str = _f("richardson_lucy", "deblurrer for blurry frames: richardson_lucy (RL-TV with the per-pixel "
                                           "motion kernel from the tracker's velocity and depth), wiener, onnx, learned "
                                           "(the network trained here, blurbench train deblur), none "
                                           "(its options: the section of the same name)")
    blur_samples: int | None = _f(None, "sub-instants S of the per-pixel blur field over the exposure (unset: about "
                                        "one per pixel of the longest blur path, 3 to max_blur_samples)")
    max_blur_samples: int = _f(25, "cap on the automatic number of blur sub-instants")
    device: str | None = _f(None, "torch device of the blur fields and the deblurrer (unset: the SLAM device, "
                                  "top-level device; cpu for a Router on its own)")
    richardson_lucy: RichardsonLucyOptions = _deblurrer_options(RichardsonLucyOptions, "richardson_lucy")
    wiener: WienerOptions = _deblurrer_options(WienerOptions, "wiener")
    onnx: OnnxOptions = _deblurrer_options(OnnxOptions, "onnx")
    learned: LearnedOptions = _deblurrer_options(LearnedOptions, "learned")

    def __post_init__(self) -> None:
        self.deblurrer = self.deblurrer.strip().lower()
        if self.blur_handling not in BLUR_HANDLING:
            raise ConfigError(f"blur_handling must be one of {', '.join(BLUR_HANDLING)}, not {self.blur_handling!r}")
        if self.threshold_policy is not None and self.threshold_policy.strip().lower() not in THRESHOLD_POLICIES:
            import difflib

            close = difflib.get_close_matches(self.threshold_policy.strip().lower(), THRESHOLD_POLICIES, n=1)
            raise ConfigError(f"threshold_policy: unknown threshold policy {self.threshold_policy!r}"
                              + (f"; did you mean {close[0]!r}?" if close else "")
                              + f" (known: {', '.join(THRESHOLD_POLICIES)})")
        if not 0 < self.fail_fraction <= 1:
            raise ConfigError(f"fail_fraction must be in (0, 1], got {self.fail_fraction}")
        if self.success_test not in SUCCESS_TESTS:
            raise ConfigError(f"success_test must be one of {', '.join(SUCCESS_TESTS)}, not {self.success_test!r}")
        if not self.success_sigma_px > 0:
            raise ConfigError(f"success_sigma_px must be > 0, got {self.success_sigma_px}")
        if not 0 < self.robust_max_ratio <= 1:
            raise ConfigError(f"robust_max_ratio must lie in (0, 1], got {self.robust_max_ratio}")
        if self.blur_samples is not None and self.blur_samples < 1:
            raise ConfigError(f"blur_samples must be ≥ 1, got {self.blur_samples}")
        if self.max_blur_samples < 1:
            raise ConfigError(f"max_blur_samples must be ≥ 1, got {self.max_blur_samples}")
        for name, section in self.deblurrer_sections().items():  # options of a deblurrer that does not run
            if name == self.deblurrer_key:
                continue
            default = type(section)()
            given = [f"{name}.{f.name}={getattr(section, f.name)!r}" for f in dataclasses.fields(section)
                     if getattr(section, f.name) != getattr(default, f.name)]
            if given:
                own = self.deblurrer_sections().get(self.deblurrer_key)
                mine = (f"its options: {', '.join(f'{self.deblurrer_key}.{f.name}' for f in dataclasses.fields(own))}"
                        if own is not None else "it takes no options")
                raise ConfigError(f"{', '.join(given)}: an option of the {name} deblurrer, but deblurrer is "
                                  f"{self.deblurrer!r} ({mine}); set deblurrer={name} or drop it")
        if self.deblurrer_key == "onnx" and not self.onnx.path:
            raise ConfigError("deblurrer=onnx needs onnx.path (--deblur-model PATH: a .onnx file or a name in "
                              "<weights>/deblur)")

    @property
    def deblurrer_key(self) -> str:
        return self.deblurrer

    @classmethod
    def deblurrer_section_types(cls) -> dict[str, type]:
        """``{deblurrer name: its options dataclass}`` for the deblurrers with a section here."""
        import typing

        hints = typing.get_type_hints(cls)
        return {f.metadata["when"][1]: hints[f.name] for f in dataclasses.fields(cls)
                if f.metadata.get("when", (None,))[0] == "deblurrer"}

    def deblurrer_sections(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.deblurrer_section_types()}

    def deblurrer_options(self) -> dict[str, Any]:
        """The selected deblurrer's options as keyword arguments (``device`` added for those that take one)."""
        section = self.deblurrer_sections().get(self.deblurrer_key)
        return {} if section is None else {f.name: getattr(section, f.name) for f in dataclasses.fields(section)}

    def policy_options(self, detector: Any = None) -> dict[str, Any]:
        """The threshold policy these options describe for ``detector`` (a
        :class:`blurbench.slam.frontend.Detector` or None): ``{"name", ...its options}``. Unset options come from
        the detector file's ``threshold_policy`` (what its study found to hold on unseen sources), then the
        defaults ``DEFAULT_THRESHOLD_POLICY``, ``DEFAULT_RELATIVE_RATIO``, ``DEFAULT_RELATIVE_PERCENTILE``."""
        rec = (getattr(detector, "recommended_policy", None) if detector is not None else None) or {}
        name = (self.threshold_policy or rec.get("name") or DEFAULT_THRESHOLD_POLICY).strip().lower()
        if name != "relative":
            return {"name": name}
        same = rec.get("name") == "relative"

        def pick(mine, key, default):
            return mine if mine is not None else (rec.get(key) if same and rec.get(key) is not None else default)

        return {"name": "relative", "ratio": float(pick(self.relative_ratio, "ratio", DEFAULT_RELATIVE_RATIO)),
                "window": self.relative_window,
                "percentile": float(pick(self.relative_percentile, "percentile", DEFAULT_RELATIVE_PERCENTILE)),
                "warmup": self.relative_warmup}

    def make_policy(self, detector: Any = None):
        """The :class:`blurbench.slam.frontend.ThresholdPolicy` of :meth:`policy_options`."""
        from .frontend import create_threshold_policy

        opts = self.policy_options(detector)
        return create_threshold_policy(opts.pop("name"), **opts)

    def make_deblurrer(self):
        """The deblurrer these options select (:func:`blurbench.slam.deblur.create_deblurrer`) with its options."""
        from .deblur import create_deblurrer, deblurrer_takes_device

        opts = self.deblurrer_options()
        if deblurrer_takes_device(self.deblurrer_key):
            opts["device"] = self.device or "cpu"
        if opts.get("providers") is not None:
            opts["providers"] = list(opts["providers"])
        return create_deblurrer(self.deblurrer_key, **opts)


SLAM_ALIASES: dict[str, str] = {
    "blur_handling": "frontend.blur_handling",
    "detector": "frontend.detector",
    "threshold": "frontend.threshold_policy",
    "threshold_ratio": "frontend.relative_ratio",
    "threshold_window": "frontend.relative_window",
    "success_test": "frontend.success_test",
    "deblurrer": "frontend.deblurrer",
    "deblur_iterations": "frontend.richardson_lucy.iterations",
    "deblur_model": "frontend.onnx.path",
}
"""The shortcuts: top-level names of :class:`SlamConfig` (the ones the front end had before it became the
``frontend`` section) and the nested option each one sets. They are CLI flags (``--blur-handling off``), and accepted
as keys of ``--set`` and config files (``blur_handling: off`` is ``frontend: {blur_handling: off}``); reading
``cfg.blur_handling`` gives the nested value. A later layer wins, whichever of the two spellings it uses."""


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
    mode: str = _f("sequential", "sequential: a frame waits for the mapping its keyframe sets off (one loop); "
                                 "parallel: the map back end (keyframe insertion, window mapping, loops, global "
                                 "adjustment) runs in its own worker thread fed by a queue of keyframes while the "
                                 "front end tracks at frame rate (see blurbench.slam.backend)", choices=SLAM_MODES)
    parallel_threads: int | None = _f(None, "mode=parallel: torch CPU threads of each side (the front end and the "
                                            "back end worker each get this many; torch's OpenMP thread count is "
                                            "per thread); unset: threads for both")
    parallel_lag: int = _f(1, "mode=parallel: the front end sees the back end as it was once it had mapped every "
                              "keyframe but the newest parallel_lag (waiting for it when the back end is further "
                              "behind), so a parallel run's result depends on its input alone, never on timing; 0 "
                              "waits for every keyframe's mapping (the sequential result, nothing overlapped)")
    seed: int = _f(0, "random seed (mapping frame sampling, densification)")
    exposure_fraction: float | None = _f(None, "exposure as a fraction of the camera's frame interval (the median "
                                               "timestamp step, whatever the stride) for blur kernels and virtual "
                                               "sub-frames (unset: 0.5)")
    deblurred_target: str = _f("deblurred", "what deblurred keyframes are mapped against: deblurred (the deblurred "
                                            "image, sharp render; the paper's routing) or blur_model (the "
                                            "observation, through n_sub virtual sub-frames along the exposure)",
                                choices=DEBLURRED_TARGETS)
    n_sub: int = _f(3, "virtual sub-frames rendered per modelled-blur frame (paper: 3; authors: 5 TUM, 7 Replica)")
    refine_with_map: bool = _f(False, "refine every tracked pose against a render of the map (frame-to-model); "
                                      "off by default: measured, it raised the ATE (demo, 30 frames: 0.16 vs "
                                      "0.07 cm; redkitchen, 150 frames: 1.85 vs 1.46 cm), because the map's "
                                      "renders carry its own errors into every frame")
    track_previous: bool = _f(True, "track each frame against the previous frame first and start the alignment "
                                    "to the last keyframe from that pose (a short baseline keeps the first "
                                    "guess in the basin of convergence)")
    track_on: str = _f("observed", "image deblurred frames are tracked with, and tracked against as keyframes: "
                                   "observed (the blurry frame itself; default: on bench slam's kitchen-fast suite, "
                                   "3 seeds, tracking on RL-TV's output raised the ATE on every seed, +0.1 to "
                                   "+1.2 cm, and on the learned deblurrer's it was mixed, -1.4 to +0.5 cm, both "
                                   "rendering held-out views 0.6-1.8 dB worse: reports/bench/slam-kitchen-fast-s3.json) "
                                   "or deblurred (the deblurrer's output, as in the paper; mapping uses it either way)",
                           choices=TRACK_ON)
    track_reference: str = _f("last", "the keyframe a frame is tracked against: last (the last keyframe) or sharp "
                                      "(the most recent keyframe classed sharp among the last "
                                      "track_reference_keyframes, while the frame's predicted view overlaps it by "
                                      "track_reference_min_overlap; else the last keyframe): a blurry keyframe is a "
                                      "biased photometric reference, for sharp frames and for the re-blurred "
                                      "reference of blur-aware tracking alike. last is the default: on bench "
                                      "slam's kitchen-fast suite (6 seeds) sharp changed the ATE by +0.04 +- "
                                      "0.24 cm and held-out PSNR by +0.53 +- 0.60 dB, inside the paired spread "
                                      "(reports/bench/slam-kitchen-fast.json)", choices=TRACK_REFERENCES)
    track_reference_keyframes: int = _f(3, "track_reference=sharp: how many of the most recent keyframes may be "
                                           "the reference (1: the last one only)")
    track_reference_min_overlap: float = _f(0.5, "track_reference=sharp: an older sharp keyframe is the reference "
                                                 "only while at least this fraction of the frame's valid pixels, "
                                                 "at its predicted pose, re-project into it (0..1)")
    blur_aware_tracking: bool = _f(True, "blurry frames: after the plain alignment, re-blur the keyframe with the "
                                         "camera motion of each exposure in exposure_candidates and align to it; the "
                                         "best fit is the frame's exposure estimate (for the deblurring kernel and "
                                         "the virtual sub-frames) and its pose replaces the plain one when better "
                                         "(see the bench slam row 'no blur-aware tracking')")
    exposure_candidates: tuple[float, ...] = _f((0.25, 0.5, 0.75, 1.0), "blur_aware_tracking: exposures tried, as "
                                                                         "fractions of the frame interval (0, the "
                                                                         "plain alignment, always competes)")
    restore_frames: str = _f("keyframes", "which blurry frames are deblurred (and classed deblurred or failed): "
                                          "keyframes - those made keyframes, and every one when its pose depends "
                                          "on it (failed_pose=predicted, track_on=deblurred); the others keep the "
                                          "class blurry, with the trajectory of 'all' (the bench slam row 'restore "
                                          "every blurry frame' measures the time saved) - or all",
                             choices=RESTORE_FRAMES)
    failed_pose: str = _f("tracked", "pose of a frame whose deblurring failed: tracked (the alignment of the "
                                     "observation, when the tracker reports success) or predicted (constant "
                                     "velocity, the paper's Algorithm 1)", choices=FAILED_POSES)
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
    final_scales: int = _f(1, "final refinement pass, coarse to fine: S stages, the first at 1/2^(S-1) of the "
                              "mapping resolution (intrinsics scaled; targets in linear light and depth, valid "
                              "pixels only, downsampled by area means), each next one at twice the size, the last "
                              "at the mapping resolution (3: 1/4, 1/2, 1); 1: one stage at the mapping resolution "
                              "(the pass as it was before this option)")
    final_scale_fractions: tuple[float, ...] | None = _f(None, "final_scales > 1: the share of final_iterations "
                                                               "each stage gets, coarsest first (final_scales "
                                                               "positive numbers, normalised to sum 1); stage s "
                                                               "runs floor(final_iterations x share_s) iterations "
                                                               "and the finest stage also the remainder, so the "
                                                               "total is final_iterations; unset: equal shares")
    final_refine_failed_poses: bool = _f(False, "final refinement pass: the poses of keyframes classed failed "
                                                "(extrapolated or weakly tracked) are optimised through the map "
                                                "(Adam step final_lr_pose), with their exposure (a, b) and, with "
                                                "mapping.subframe_poses, their exposure start / end poses; every "
                                                "other keyframe's pose stays fixed. Off: the poses as in every "
                                                "global adjustment (fixed unless mapping.optimize_poses; as before "
                                                "this option)")
    final_lr_pose: float = _f(2e-3, "final_refine_failed_poses: Adam step of the failed keyframes' pose increments "
                                    "(se(3): about metres / radians per iteration). Larger than mapping.lr_pose "
                                    "(5e-4) because a keyframe is drawn only in a few of the pass's iterations: "
                                    "on the test scene (demo 64x48, 5 keyframes, 120 iterations, final_scales=3) a "
                                    "failed keyframe 3.7 cm / 1.5 deg off ends 2.6 cm / 1.6 deg off at 5e-4, "
                                    "0.8 cm / 0.6 deg at 2e-3")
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
    frontend: FrontendConfig = field(default_factory=FrontendConfig, metadata={
        "help": "blur detector, threshold policy, deblurring and its success test (blurbench.slam.frontend)"})
    tracking: TrackingConfig = field(default_factory=TrackingConfig, metadata={
        "help": "dense RGB-D odometry (blurbench.slam.tracking)"})
    mapping: MappingConfig = field(default_factory=MappingConfig, metadata={
        "help": "window optimisation of the Gaussian map (blurbench.slam.mapping)"})
    growth: GrowthConfig = field(default_factory=GrowthConfig, metadata={
        "help": "seeding new Gaussians from RGB-D keyframes (blurbench.slam.gaussians)"})
    loop: LoopConfig = field(default_factory=LoopConfig, metadata={
        "help": "loop detection and verification (blurbench.slam.loop)"})

    CONFIG_ALIASES: ClassVar[dict[str, str]] = SLAM_ALIASES  # read by blurbench.config.build_config

    def __getattr__(self, name: str) -> Any:  # only for names that are not fields: the shortcuts, read-only
        target = SLAM_ALIASES.get(name)
        if target is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        value: Any = self
        for part in target.split("."):
            value = getattr(value, part)
        return value

    def __setattr__(self, name: str, value: Any) -> None:
        if name in SLAM_ALIASES:
            raise AttributeError(f"SlamConfig.{name} is a shortcut of {SLAM_ALIASES[name]}: set that")
        super().__setattr__(name, value)

    def __post_init__(self):
        if self.width < 32 or self.height < 24:
            raise ConfigError(f"processing size {self.width}x{self.height} is too small (at least 32x24)")
        if self.deblurred_target not in DEBLURRED_TARGETS:
            raise ConfigError(f"deblurred_target must be deblurred or blur_model, got {self.deblurred_target!r}")
        if self.track_on not in TRACK_ON:
            raise ConfigError(f"track_on must be deblurred or observed, got {self.track_on!r}")
        if self.track_reference not in TRACK_REFERENCES:
            raise ConfigError(f"track_reference must be last or sharp, got {self.track_reference!r}")
        if self.track_reference_keyframes < 1:
            raise ConfigError(f"track_reference_keyframes must be >= 1, got {self.track_reference_keyframes}")
        if not 0 <= self.track_reference_min_overlap <= 1:
            raise ConfigError("track_reference_min_overlap must lie in [0, 1], got "
                              f"{self.track_reference_min_overlap}")
        if self.mode not in SLAM_MODES:
            raise ConfigError(f"mode must be sequential or parallel, got {self.mode!r}")
        if self.parallel_threads is not None and self.parallel_threads < 1:
            raise ConfigError("parallel_threads must be at least 1")
        if self.parallel_lag < 0:
            raise ConfigError(f"parallel_lag must be 0 or more keyframes, got {self.parallel_lag}")
        if self.stride < 1:
            raise ConfigError("stride must be >= 1")
        if self.restore_frames not in RESTORE_FRAMES:
            raise ConfigError(f"restore_frames must be one of {', '.join(RESTORE_FRAMES)}, got {self.restore_frames!r}")
        if self.failed_pose not in FAILED_POSES:
            raise ConfigError(f"failed_pose must be tracked or predicted, got {self.failed_pose!r}")
        if any(not 0 < f <= 2 for f in self.exposure_candidates):
            raise ConfigError(f"exposure_candidates must lie in (0, 2], got {self.exposure_candidates}")
        if self.exposure_fraction is not None and not 0 <= self.exposure_fraction <= 1:
            raise ConfigError("exposure_fraction must be in [0, 1]")
        if self.heldout_every < 0 or self.heldout_every == 1:
            raise ConfigError("heldout_every must be 0 (none) or at least 2")
        self._check_final_pass()

    def _check_final_pass(self) -> None:
        """The final refinement options (``final_scales``, ``final_scale_fractions``, ``final_lr_pose``)."""
        if self.final_scales < 1:
            raise ConfigError(f"SlamConfig.final_scales (--final-scales) must be >= 1, got {self.final_scales}")
        coarsest = min(self.width, self.height) // 2 ** (self.final_scales - 1) // 2 ** (self.mapping.loss_scales - 1)
        if self.final_scales > 1 and coarsest < 11:  # ssim.SSIM_MIN_SIZE (not imported here: ssim imports torch)
            raise ConfigError(f"SlamConfig.final_scales (--final-scales) = {self.final_scales} at {self.width}x"
                              f"{self.height} with mapping.loss_scales={self.mapping.loss_scales}: the coarsest "
                              f"stage's smallest loss scale would be {coarsest} px on its short side, SSIM needs at "
                              "least 11; use fewer final scales")
        fr = self.final_scale_fractions
        if fr is not None:
            self.final_scale_fractions = fr = tuple(float(x) for x in fr)
            if len(fr) != self.final_scales or any(not (x > 0) or x == float("inf") for x in fr):
                raise ConfigError(f"SlamConfig.final_scale_fractions (--final-scale-fractions) must be "
                                  f"{self.final_scales} positive finite numbers (one per final_scales stage, "
                                  f"coarsest first), got {fr}")
        if not self.final_lr_pose > 0:
            raise ConfigError(f"SlamConfig.final_lr_pose (--final-lr-pose) must be > 0, got {self.final_lr_pose}")
