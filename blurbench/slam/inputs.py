"""What ``blurbench slam --seq NAME`` runs on: any dataset sequence, or the demo scene with blur made on the fly.

``demo`` (optionally ``demo:WxH[@FPS]``) is the embedded scene (exact depth and poses, no download); unless
``blur="none"`` its frames are first blurred by :func:`blurbench.synth.synthesize` (sub-frames re-projected
from the exact renders through their exact depth, averaged in linear light, Poisson–Gaussian noise) with the sharp
middle sub-frames as ground truth and the mid-exposure poses as ground-truth poses, and that folder is what SLAM
reads. It is kept in the cache (``<cache>/slam-demo/<size>-<frames>f-<blur>-s<seed>``) and reused by later runs;
an interrupted synthesis resumes.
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

    frames: int = 90
    """Demo frames (30 Hz along the TUM fr1_desk path)."""
    blur: str = "mixed"
    """``mixed``: the exposure of each frame drawn uniformly in [0, 1] of the frame interval, so sharp, mildly and
    strongly blurred frames mix (the detector has something to route); ``motion``: every frame exposed for the whole
    frame interval; ``none``: the sharp renders."""
    subframes: int = 9
    seed: int = 0


def demo_synth_config(d: DemoInput):
    from ..synth import SynthConfig

    if d.blur not in DEMO_BLUR:
        from ..errors import ConfigError

        raise ConfigError(f"demo blur must be one of {', '.join(DEMO_BLUR)}, got {d.blur!r}")
    sched = {"mixed": "random", "motion": "constant"}[d.blur]
    # re-projection of the exact renders: one render per frame instead of one per sub-frame (the scene is static
    # and its depth exact, so the warped sub-frames differ from exact renders only at disocclusions)
    return SynthConfig(subframes=d.subframes, exposure=1.0, exposure_min=0.0, schedule=sched, noise=True,
                       seed=d.seed, preview=False, source="reprojection")


def demo_input_dir(width: int, height: int, d: DemoInput) -> Path:
    from ..paths import cache_dir

    return cache_dir() / "slam-demo" / f"{width}x{height}-{d.frames}f-{d.blur}-s{d.seed}-n{d.subframes}"


def open_slam_input(spec: str, out_dir: str | Path, width: int, height: int, demo: DemoInput | None = None,
                    data_root: str | None = None, progress: bool = True, **reader_options):
    """The sequence ``blurbench slam`` runs on (see the module docstring)."""
    from ..datasets import open_sequence

    demo = demo or DemoInput()
    name = str(spec)
    if name == "demo" or name.startswith("demo:"):
        if name == "demo":
            name = f"demo:{width}x{height}"
        seq = open_sequence(name, num_frames=demo.frames, **reader_options)
        if demo.blur == "none":
            return seq
        from ..synth import synthesize

        dst = demo_input_dir(seq.intrinsics.width, seq.intrinsics.height, demo)
        if not (dst / "manifest.json").is_file():  # written last: the synthesis finished
            log.info("synthesizing %s blur on the demo scene into %s (once; later runs reuse it)", demo.blur, dst)
            synthesize(seq, demo_synth_config(demo), dst, resume=dst.exists(), progress=progress)
        return open_sequence(str(dst))
    return open_sequence(name, data_root=data_root, **reader_options)
