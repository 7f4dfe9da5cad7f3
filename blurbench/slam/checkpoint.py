"""Checkpoints of a SLAM run (``checkpoint.pt`` in the output folder; ``blurbench slam --resume``).

A checkpoint holds everything the rest of the run depends on, so that a resumed run writes what an uninterrupted
one would have: the frame records, the keyframes (pose, class, frame model, exposure and the
:class:`~blurbench.slam.keyframes.KeyframeInput` they are rebuilt from with
:func:`~blurbench.slam.keyframes.build_keyframe`, as in the live loop), the Gaussian map, the pose-graph edges, the
loops, the router's threshold history, the tracker's last frame, the keyframe policy's wait, the loop detector's
vocabulary, the mapper's and torch's random states, the stage timings, the final refinement's finished stages
(a checkpoint written between them), and with ``mapping.bpn`` the Blur Proposal
Network's weights and each keyframe's embedding and schedule position (with ``mapping.subframe_poses`` the refined
exposure start / end poses travel in the frame model's state, beside the tracker's).

- :func:`save_checkpoint` (``system``: a :class:`~blurbench.slam.system.SlamSystem`) — written atomically;
- :func:`load_checkpoint` — refuses a checkpoint of another sequence, configuration or format.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..config import config_to_dict
from ..errors import BlurbenchError, ConfigError
from .gaussians import GaussianMap
from .keyframes import KeyframeInput, build_keyframe
from .mapping import SharpFrameModel, SubframeModel
from .records import FrameRecord

CHECKPOINT = "checkpoint.pt"
CHECKPOINT_SCHEMA = "blurbench.slam.checkpoint.v2"
"""v2: keyframes rebuilt from their inputs; tracker, keyframe policy, loop vocabulary and random states kept."""


def checkpoint_path(out: Path) -> Path:
    return Path(out) / CHECKPOINT


def _input_state(inp: KeyframeInput) -> dict:
    return {"frame_class": inp.frame_class, "deblurred": inp.deblurred, "T_mid_start": inp.T_mid_start,
            "T_mid_end": inp.T_mid_end, "first": inp.first}


def save_checkpoint(system) -> None:
    """Write ``system``'s state to ``<out>/checkpoint.pt``."""
    from ..io import atomic_path

    b = system.backend
    ld = b.loop_detector
    state = {
        "schema": CHECKPOINT_SCHEMA, "config": config_to_dict(system.cfg), "sequence": system.seq.name,
        "next": system.next, "wall_s": system.wall_s, "gmap": b.gmap.state_dict(),
        "keyframes": [{"kf_id": kf.kf_id, "frame_index": kf.frame_index, "T_wc": kf.T_wc,
                       "frame_class": kf.frame_class, "exposure": kf.exposure.detach().cpu(),
                       "exposure_scales": kf.exposure_scales.detach().cpu(),
                       "subframes": None if not isinstance(kf.model, SubframeModel) else kf.model.state(),
                       "bpn_embedding": None if kf.bpn_embedding is None else kf.bpn_embedding.detach().cpu(),
                       "bpn_iterations": kf.bpn_iterations,
                       "input": _input_state(b.kf_inputs[kf.kf_id])}
                      for kf in b.keyframes],
        "records": [dict(r.__dict__) for r in system.records], "loops": b.loops,
        "edges": [(e.i, e.j, e.T_i_j, e.information, e.kind) for e in b.graph.edges],
        "stage_s": system.sw.totals, "mapping_iterations": b.mapper.iterations_done,
        "mapper_rng": b.mapper.rng.getstate(),
        "mapper_torch_rng": b.mapper.torch_gen.get_state(),
        "bpn": None if b.mapper.bpn is None else {k: v.detach().cpu() for k, v in b.mapper.bpn.state_dict().items()},
        "torch_rng": torch.get_rng_state(),
        "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "router": system.router.state_dict() if hasattr(system.router, "state_dict") else None,
        "tracker": system.tracker.state_dict(),
        "keyframe_policy": system.policy.state_dict(),
        "loop_vocabulary": None if ld is None else (getattr(ld, "_vocab", None), getattr(ld, "_vocab_built_at", 0)),
        "last_global_map_kf": b.last_global_map_kf,
        "final_stages_done": getattr(system, "final_stages_done", 0),
    }
    with atomic_path(checkpoint_path(system.out)) as tmp:
        torch.save(state, tmp)


def load_checkpoint(system) -> None:
    """Restore ``system``'s state from ``<out>/checkpoint.pt``."""
    path = checkpoint_path(system.out)
    state = torch.load(path, map_location="cpu", weights_only=False)
    schema = state.get("schema") if isinstance(state, dict) else None
    if schema != CHECKPOINT_SCHEMA:
        if isinstance(schema, str) and schema.startswith("blurbench.slam.checkpoint."):
            raise BlurbenchError(f"{path}: a checkpoint of an older blurbench ({schema}); this version cannot resume "
                                 "it: rerun without --resume into another --out")
        raise BlurbenchError(f"{path}: not a blurbench SLAM checkpoint")
    if state["sequence"] != system.seq.name or state["config"] != config_to_dict(system.cfg):
        raise ConfigError(f"{path} was written for another sequence or configuration; "
                          "resume with the same options, or choose another --out")
    cfg, device = system.cfg, system.device
    b = system.backend
    system.next = int(state["next"])
    system.wall_s = float(state["wall_s"])
    system.records = [FrameRecord(**r) for r in state["records"]]
    system.sw.totals = dict(state["stage_s"])
    b.gmap = GaussianMap.from_state_dict(state["gmap"], device)
    b.loops = state["loops"]
    b.mapper.iterations_done = int(state["mapping_iterations"])
    b.mapper.rng.setstate(state["mapper_rng"])
    b.mapper.torch_gen.set_state(state["mapper_torch_rng"])
    if state.get("bpn") is not None:  # the map's Blur Proposal Network (mapping.bpn)
        b.mapper.bpn_network(device).load_state_dict(state["bpn"])
    b.last_global_map_kf = int(state["last_global_map_kf"])
    system.final_stages_done = int(state.get("final_stages_done", 0))  # stages of the final refinement finished
    if state.get("router") is not None and hasattr(system.router, "load_state_dict"):
        system.router.load_state_dict(state["router"])
    system.policy.load_state_dict(state["keyframe_policy"])
    b.keyframes, b.kf_frames, b.kf_inputs = [], {}, {}
    b.reset_global()
    if b.loop_detector is not None and state["loop_vocabulary"] is not None:
        vocab, built_at = state["loop_vocabulary"]
        b.loop_detector._vocab = None if vocab is None else np.asarray(vocab)
        b.loop_detector._vocab_built_at = int(built_at)
    for d in state["keyframes"]:
        fr = system.loader.load(system.seq[d["frame_index"]], d["frame_index"])
        inp = KeyframeInput(**d["input"])
        kf = build_keyframe(d["kf_id"], fr, np.asarray(d["T_wc"]), inp, cfg, device)
        # what mapping, re-judging and global adjustment changed since it was built (a re-judged keyframe keeps the
        # observation as its target, which is what a sharp one was built with)
        kf.frame_class = d["frame_class"]
        kf.model = SubframeModel(*d["subframes"]) if d["subframes"] is not None else SharpFrameModel()
        kf.exposure = d["exposure"].to(device)
        kf.exposure_scales = d.get("exposure_scales", torch.zeros(0, 2, 3)).to(device)
        emb = d.get("bpn_embedding")
        kf.bpn_embedding = None if emb is None else emb.to(device)
        kf.bpn_iterations = int(d.get("bpn_iterations", 0))
        b.restore_keyframe(kf, fr, inp)
    for (i, j, T, info, kind) in state["edges"]:
        b.graph.add_edge(i, j, T, information=info, kind=kind)
    system.tracker.load_state_dict(state["tracker"])
    torch.set_rng_state(state["torch_rng"])
    if state.get("cuda_rng") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda_rng"])
