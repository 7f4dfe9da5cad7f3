"""Configuration of ``blurbench synthesize`` (every field: unit and default in its help text)."""

from __future__ import annotations

from dataclasses import dataclass, field

from .sensor import SensorConfig


def _f(default, help: str):
    return field(default=default, metadata={"help": help})


PAIR_CONDITIONS = ("clean", "noise", "jpeg", "noise+jpeg")
"""Sensor conditions of a graded pair (``pair_conditions``), applied to its sharp and blurry image alike."""
PAIR_TARGETS = ("random", "nearest")
"""Extra pair targets (``pair_targets``): each is written to the folder of its name beside ``sharp/``."""
PAIR_JPEG_QUALITY = 75
"""JPEG quality of the ``jpeg`` conditions when ``jpeg_quality`` is unset."""


@dataclass
class SynthConfig:
    subframes: int = _f(9, "latent sharp sub-frames averaged per blurry frame (N ≥ 1; odd N puts one exactly at "
                           "mid-exposure)")
    exposure: float = _f(0.5, "exposure as a fraction of the frame interval (0 = instantaneous, 1 = the whole "
                              "interval); with a schedule, the maximum fraction")
    exposure_s: float | None = _f(None, "exposure in seconds (overrides --exposure when set; a schedule scales it by "
                                        "its per-frame fraction relative to --exposure)")
    schedule: str = _f("constant", "exposure over the sequence: constant | random (uniform in "
                                   "[exposure_min, exposure] per frame) | bursts (sharp stretches with bursts of blur)")
    exposure_min: float = _f(0.0, "schedule=random: smallest exposure fraction; schedule=bursts: the exposure "
                                  "fraction outside bursts")
    burst_every: int = _f(30, "schedule=bursts: a burst starts every this many input frames")
    burst_length: int = _f(10, "schedule=bursts: input frames per burst (exposed for --exposure; outside bursts "
                               "--exposure-min)")
    burst_phase: int | None = _f(0, "schedule=bursts: the first burst starts at this input frame (modulo "
                                    "burst_every); unset: drawn from the seed, so seeds place the bursts differently")
    defocus: bool = _f(False, "add thin-lens defocus from per-pixel depth (applied to every sub-frame)")
    defocus_schedule: str = _f("all", "defocus: which frames are out of focus: all, or bursts (the frames of "
                                      "schedule=bursts' bursts, as a lens hunting for focus; the others are in "
                                      "focus; set exposure_min = exposure for defocus bursts without motion ones)")
    focal_length_mm: float = _f(16.0, "defocus: lens focal length in millimetres")
    f_number: float = _f(1.4, "defocus: f-number N (aperture diameter = focal length / N)")
    focus_m: float = _f(1.0, "defocus: focus distance in metres")
    max_coc_radius_px: float = _f(24.0, "defocus: clip circle-of-confusion radii to this many pixels")
    noise: bool = _f(False, "add Poisson–Gaussian sensor noise in linear light")
    noise_gain: float = _f(1.0 / 4000.0, "noise: Poisson gain a (full scale / full-well electrons); Var = a·x + b²")
    noise_read: float = _f(0.002, "noise: read-noise standard deviation b (full-scale units)")
    jpeg_quality: int | None = _f(None, "re-encode outputs as JPEG at this quality (1–100); unset: lossless PNG")
    seed: int = _f(0, "random seed (schedules, noise, pair blur types); same seed -> identical output")
    pairs: bool = _f(False, "write a pair dataset for the detector study (sharp/, blur/, pairs.csv) instead of a "
                            "TUM sequence")
    pair_types: tuple[str, ...] = _f(("motion", "defocus", "mixed"), "pairs: blur types drawn per frame "
                                                                     "(motion, defocus, mixed)")
    pair_amounts: tuple[float, ...] = _f((), "pairs: graded blur amounts in pixels (e.g. 0.5,1,2,4,8,16); output frame "
                                            "k of the selection takes the k-th combination of amount x type x "
                                            "condition in turn: motion = blur-path length (the exposure is scaled "
                                            "to it), defocus = mean circle-of-confusion radius (the f-number is "
                                            "solved for it), mixed = half of each; unset: one pair per frame with "
                                            "the configured exposure and lens")
    pair_conditions: tuple[str, ...] = _f((), "pairs: sensor conditions applied to BOTH images of a pair (clean, "
                                              "noise, jpeg, noise+jpeg; noise uses --noise-gain/--noise-read, jpeg "
                                              "--jpeg-quality or 75), cycled with the amounts; unset: --noise and "
                                              "--jpeg-quality apply to the blurry image only")
    pair_targets: tuple[str, ...] = _f((), "pairs: extra targets written beside sharp/ (training targets of `blurbench "
                                           "train deblur`): random (random/: one sub-frame of the exposure, drawn "
                                           "per pair from its own seeded stream) and nearest (nearest/: the captured "
                                           "frame nearest to mid-exposure: a real frame of a re-projection source, "
                                           "the exact render at a capture instant of the demo); both in focus, "
                                           "noise-free, through the same response as sharp/")
    mid_offset: float = _f(0.0, "pairs: move each pair's mid-exposure instant off its frame's capture time by "
                                "u x mid_offset frame intervals, u uniform in [-1, 1] per pair from its own seeded "
                                "stream (0: exposures centred on the captured frames, so the nearest captured frame "
                                "is the mid-exposure latent)")
    pair_max_exposure: float = _f(16.0, "graded motion pairs: the longest exposure, in frame intervals, the search "
                                        "for a blur-path length may use (a slower camera stops short of the amount; "
                                        "pairs.csv records the length reached)")
    start: int = _f(0, "first input frame to use")
    max_frames: int | None = _f(None, "at most this many output frames (unset: all)")
    stride: int = _f(1, "use every stride-th input frame as an output frame (neighbours still feed the sub-frames)")
    source: str = _f("auto", "where sub-frames come from: auto | exact (renderable scenes: demo) | reprojection "
                             "(RGB-D + poses) | flow (plain video: optical-flow interpolation)")
    fill_holes: bool = _f(True, "re-projection: fill disocclusions from the farther neighbouring surface")
    flow_preset: str = _f("medium", "video path: OpenCV DIS optical-flow preset (ultrafast | fast | medium)")
    preview: bool = _f(True, "write preview.png: least/median/most blurred frames beside their sharp ground truth, "
                             "and the blur amount over the sequence")
    workers: int = _f(1, "worker processes, each taking runs of consecutive frames (outputs are identical for any "
                         "number; needs a sequence opened by name or path)")
    device: str = _f("cpu", "torch device for warping and rendering (cpu, cuda, cuda:0, ...)")
    sensor: SensorConfig = field(default_factory=SensorConfig, metadata={
        "help": "the camera and depth-sensor model (blurbench.synth.sensor): --sensor-preset none|kinect and one "
                "option per effect"})

    def __post_init__(self):
        if self.subframes < 1:
            raise ValueError("subframes must be ≥ 1")
        if self.exposure < 0 or (self.exposure_s is not None and self.exposure_s < 0):
            raise ValueError("exposure must be ≥ 0")
        if self.schedule not in ("constant", "random", "bursts"):
            raise ValueError(f"schedule must be constant, random or bursts, not {self.schedule!r}")
        if self.defocus_schedule not in ("all", "bursts"):
            raise ValueError(f"defocus_schedule must be all or bursts, not {self.defocus_schedule!r}")
        if self.defocus_schedule == "bursts" and self.schedule != "bursts":
            raise ValueError("defocus_schedule=bursts needs schedule=bursts (its bursts are the defocused frames)")
        if not 0 <= self.exposure_min <= max(self.exposure, 0):
            raise ValueError("exposure_min must lie in [0, exposure]")
        if self.burst_every < 1 or not 0 <= self.burst_length <= self.burst_every:
            raise ValueError("need burst_every >= 1 and 0 <= burst_length <= burst_every")
        for t in self.pair_types:
            if t not in ("motion", "defocus", "mixed"):
                raise ValueError(f"pair type {t!r} is not motion, defocus or mixed")
        if any(not (a > 0 and a < float("inf")) for a in self.pair_amounts):
            raise ValueError(f"pair_amounts must be positive pixel amounts, got {self.pair_amounts}")
        for c in self.pair_conditions:
            if c not in PAIR_CONDITIONS:
                raise ValueError(f"pair condition {c!r} is not one of {', '.join(PAIR_CONDITIONS)}")
        if (self.pair_amounts or self.pair_conditions) and not self.pairs:
            raise ValueError("pair_amounts and pair_conditions need pairs=True (--pairs)")
        for t in self.pair_targets:
            if t not in PAIR_TARGETS:
                raise ValueError(f"pair target {t!r} is not one of {', '.join(PAIR_TARGETS)}")
        if not 0 <= self.mid_offset <= 0.5:
            raise ValueError(f"mid_offset must lie in [0, 0.5] frame intervals, got {self.mid_offset}")
        if (self.pair_targets or self.mid_offset) and not self.pairs:
            raise ValueError("pair_targets and mid_offset need pairs=True (--pairs)")
        if self.pair_max_exposure <= 0:
            raise ValueError("pair_max_exposure must be > 0 (frame intervals)")
        if self.workers < 1:
            raise ValueError("workers must be ≥ 1")
        if self.stride < 1 or self.start < 0:
            raise ValueError("stride must be ≥ 1 and start ≥ 0")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise ValueError("jpeg_quality must be in 1..100")
        if self.source not in ("auto", "exact", "reprojection", "flow"):
            raise ValueError("source must be auto, exact, reprojection or flow")
        if self.flow_preset not in ("ultrafast", "fast", "medium"):
            raise ValueError("flow_preset must be ultrafast, fast or medium")
