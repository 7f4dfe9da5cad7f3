"""What ``blurbench slam --seq NAME`` runs on: any dataset sequence, or the demo scene with blur made on the fly.

``demo`` (optionally ``demo:WxH``) is the embedded scene along the whole TUM fr1_desk path (23 s; it revisits the
desk, so loops close) at 10 Hz by default. Its frames are first passed through :func:`blurbench.synth.synthesize`:
motion blur (sub-frames re-projected from the exact renders through their exact depth, averaged in linear light),
Poisson–Gaussian noise and, by default, the Kinect-like sensor model of :mod:`blurbench.synth.sensor` (depth noise,
quantisation, range, shadows and dropouts, depth integrated over the exposure, vignetting, a gamma response,
auto-exposure), with the sharp middle sub-frames as ground truth and the mid-exposure poses as ground-truth poses.
That folder is what SLAM reads. It is kept in the cache (``<cache>/slam-demo/<size>-...-<hash of DemoInput>``) and
reused by later runs; an interrupted synthesis resumes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

DEMO_BLUR = ("mixed", "motion", "none")


@dataclass
class DemoInput:
    """How the demo input is made (``--demo-*`` options of ``blurbench slam``)."""

    frames: int | None = None
    """Demo frames along the TUM fr1_desk path (None: the whole 23 s path, which revisits the desk)."""
    fps: float = 10.0
    """Frame rate of the demo camera in Hz (10: the whole path in about five minutes of SLAM on a 2-core CPU)."""
    blur: str = "mixed"
    """``mixed``: the exposure of each frame drawn uniformly in [0, ``exposure_s``], so sharp, mildly and strongly
    blurred frames mix (the detector has something to route); ``motion``: every frame exposed for ``exposure_s``;
    ``none``: no motion blur (the sensor model still applies)."""
    exposure_s: float = 1.0 / 30.0
    """The longest exposure in seconds (a 30 Hz sensor's whole frame interval)."""
    sensor: str = "kinect"
    """Sensor preset of :mod:`blurbench.synth.sensor` (``kinect``: depth noise, quantisation, range, shadows and
    dropouts, vignetting, a gamma response, auto-exposure; ``none``: ideal)."""
    subframes: int = 9
    seed: int = 0


def demo_synth_config(d: DemoInput):
    """The synthesis of the demo input (blur, sensor noise and the sensor model)."""
    from ..synth import SynthConfig
    from ..synth.sensor import SensorConfig

    if d.blur not in DEMO_BLUR:
        from ..errors import ConfigError

        raise ConfigError(f"demo blur must be one of {', '.join(DEMO_BLUR)}, got {d.blur!r}")
    sched = {"mixed": "random", "motion": "constant", "none": "constant"}[d.blur]
    # exact renders of every sub-frame would cost `subframes` renders per frame; re-projection of the neighbouring
    # exact renders through their exact depth costs one, and differs only at disocclusions
    return SynthConfig(subframes=d.subframes if d.blur != "none" else 1, exposure=1.0,
                       exposure_s=d.exposure_s if d.blur != "none" else 0.0, exposure_min=0.0, schedule=sched,
                       noise=True, seed=d.seed, preview=False, source="reprojection", sensor=SensorConfig(preset=d.sensor),
                       workers=2 if d.frames is None or d.frames > 40 else 1)  # same frames, half the wait


def demo_sequence_options(d: DemoInput) -> dict:
    """Options of the demo scene itself (:class:`blurbench.datasets.demo.DemoConfig`): the whole path from its
    start, at ``fps``."""
    return {"num_frames": d.frames, "fps": d.fps, "start_s": 0.0}


def demo_input_dir(width: int, height: int, d: DemoInput) -> Path:
    """Where the synthesized demo input is kept: one folder per size and :class:`DemoInput` (a hash of it)."""
    import dataclasses
    import hashlib
    import json

    from ..paths import cache_dir

    key = hashlib.sha256(json.dumps(dataclasses.asdict(d), sort_keys=True).encode()).hexdigest()[:10]
    frames = "all" if d.frames is None else f"{d.frames}f"
    return cache_dir() / "slam-demo" / f"{width}x{height}-{frames}-{d.fps:g}hz-{d.blur}-{d.sensor}-s{d.seed}-{key}"


def open_slam_input(spec: str, out_dir: str | Path, width: int, height: int, demo: DemoInput | None = None,
                    data_root: str | None = None, progress: bool = True, **reader_options):
    """The sequence ``blurbench slam`` runs on (see the module docstring)."""
    from ..datasets import open_sequence

    demo = demo or DemoInput()
    name = str(spec)
    if name == "demo" or name.startswith("demo:"):
        if name == "demo":
            name = f"demo:{width}x{height}"
        seq = open_sequence(name, **{**demo_sequence_options(demo), **reader_options})
        from ..synth import synthesize

        dst = demo_input_dir(seq.intrinsics.width, seq.intrinsics.height, demo)
        if not (dst / "manifest.json").is_file():  # written last: the synthesis finished
            log.info("synthesizing %s blur and a %s sensor on the demo scene into %s (once; later runs reuse it)",
                     demo.blur, demo.sensor, dst)
            synthesize(seq, demo_synth_config(demo), dst, resume=dst.exists(), progress=progress)
        return open_sequence(str(dst))
    return open_sequence(name, data_root=data_root, **reader_options)
