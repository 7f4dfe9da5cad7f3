"""A finished SLAM run in formats other tools read (``blurbench export colmap|g2o``).

Both read only the run folder: ``posegraph.json`` + ``keyframe_images/`` (written by
:func:`blurbench.slam.outputs.write_posegraph`) and, for COLMAP, ``map.ply``.

**COLMAP text model** (:func:`export_colmap`, COLMAP's documented text format):

- ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]``: one ``PINHOLE`` camera, ``fx fy cx cy`` at the
  processing resolution (the frames SLAM ran on are resized and undistorted, so the pinhole model is exact);
- ``images.txt``: per keyframe ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``, the world-to-camera pose
  ``T_cw = T_wc⁻¹`` (COLMAP's convention; OpenCV camera axes, as blurbench), then an empty ``POINTS2D[]`` line;
  image ids are keyframe id + 1, ``NAME`` is ``<kf id>.png`` under ``images/``;
- ``points3D.txt``: ``POINT3D_ID X Y Z R G B ERROR TRACK[]`` per Gaussian centre of ``map.ply`` (colour: the SH DC
  term, ``0.5 + C0·f_dc``, clipped and rounded to 8 bits), ``ERROR`` 0 (no reprojection error is measured), an
  empty track (Gaussians are not tied to 2-D observations);
- ``images/<kf>.png``: the keyframes' input frames at the processing size, so that a 3DGS trainer opens the model
  directly (``layout="3dgs"`` puts the three text files under ``sparse/0/`` as the reference trainer expects).

**g2o pose graph** (:func:`export_g2o`, :func:`write_g2o`, :func:`read_g2o`):
``VERTEX_SE3:QUAT id x y z qx qy qz qw`` per keyframe (its ``T_wc``, as g2o's ``VertexSE3``: world from vertex),
``FIX 0`` (the gauge blurbench's optimiser fixes), ``EDGE_SE3:QUAT i j x y z qx qy qz qw Ω₁₁ Ω₁₂ … Ω₆₆`` per edge
(the measurement ``T_i_j = T_wc_i⁻¹ T_wc_j``, as g2o's ``EdgeSE3``, then the 21 upper-triangular entries of the
information matrix, row by row).

Information convention: blurbench's ``Ω`` is over the twist ``(ρ, ω)`` (translation in metres, then the rotation
vector in radians). g2o's ``EdgeSE3`` error is ``(t, q_xyz)`` of ``Z⁻¹ T_i⁻¹ T_j``: the same order, translation first,
but its rotation part is the quaternion's vector part, ``q_xyz ≈ ω / 2`` for small errors. With
``S = diag(1, 1, 1, 2, 2, 2)`` (``(ρ, ω) ≈ S (t, q_xyz)``) the file holds ``Ω_g2o = S Ω S`` (rotation block × 4,
translation–rotation blocks × 2), so g2o minimises the same cost to first order; :func:`read_g2o` converts back.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataFormatError, DataMissingError
from ..geometry import check_rigid, invert_T, make_T, quat_to_rotmat, rotmat_to_quat
from ..datasets.base import Intrinsics
from ..io import atomic_path, write_text_atomic
from .posegraph import Edge

POSEGRAPH_FILE = "posegraph.json"
POSEGRAPH_SCHEMA = "blurbench.slam.posegraph.v1"
G2O_INFO_SCALE = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
"""``S``: blurbench's ``(ρ, ω)`` ≈ ``S · (t, q_xyz)``, g2o's ``EdgeSE3`` error; ``Ω_g2o = S Ω S``."""
_UPPER = np.triu_indices(6)  # row by row: (0,0) (0,1) … (0,5) (1,1) … (5,5), g2o's order


GraphEdge = Edge
"""An edge of a run's pose graph: :class:`blurbench.slam.posegraph.Edge` (the graph's own edge type)."""


@dataclass
class RunGraph:
    """What ``posegraph.json`` holds: camera, keyframe ids, poses ``T_wc [N, 4, 4]``, image paths (relative to the
    run folder; None where the run kept none), names, timestamps, and the edges."""

    camera: Intrinsics | None  # pinhole, no distortion (the processing-size frames are undistorted)
    ids: list[int]
    T_wc: np.ndarray
    images: list[str | None] = field(default_factory=list)
    names: list[str | None] = field(default_factory=list)
    timestamps_s: list[float] = field(default_factory=list)
    edges: list[GraphEdge] = field(default_factory=list)


def _need(run: Path, name: str, what: str) -> Path:
    p = run / name
    if not p.exists():
        raise DataMissingError(f"{run} is not a finished blurbench slam run folder: {p} is missing ({what})",
                               hint="run `blurbench slam ... --out DIR` to the end (a run made before posegraph.json "
                                    "existed has to be rerun)")
    return p


def load_run_graph(run_dir: str | Path) -> RunGraph:
    """Read ``RUN_DIR/posegraph.json`` (errors name the missing or malformed file and field)."""
    run = Path(run_dir)
    if not run.is_dir():
        raise DataMissingError(f"run folder {run} does not exist")
    p = _need(run, POSEGRAPH_FILE, "keyframes, camera and pose-graph edges")
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise DataFormatError(p, f"not valid JSON ({e.msg})", line=e.lineno) from None
    if not isinstance(d, dict) or d.get("schema") != POSEGRAPH_SCHEMA:
        raise DataFormatError(p, f"unknown schema {d.get('schema') if isinstance(d, dict) else None!r}",
                              expected=POSEGRAPH_SCHEMA)
    try:
        c = d["camera"]
        cam = Intrinsics(int(c["width"]), int(c["height"]), float(c["fx"]), float(c["fy"]), float(c["cx"]),
                        float(c["cy"])) if c is not None else None
        nodes = d["nodes"]
        ids = [int(n["id"]) for n in nodes]
        T = np.array([np.asarray(n["T_wc"], dtype=np.float64).reshape(4, 4) for n in nodes]).reshape(-1, 4, 4)
        edges = [GraphEdge(int(e["i"]), int(e["j"]), np.asarray(e["T_i_j"], dtype=np.float64).reshape(4, 4),
                           np.asarray(e["information"], dtype=np.float64).reshape(6, 6), str(e["kind"]))
                 for e in d["edges"]]
    except (KeyError, TypeError, ValueError) as e:
        raise DataFormatError(p, f"malformed content ({type(e).__name__}: {e})",
                              expected="camera {width height fx fy cx cy}, nodes [{id T_wc}], edges "
                                       "[{i j kind T_i_j information}]") from None
    known = set(ids)
    for e in edges:
        if e.i not in known or e.j not in known:
            raise DataFormatError(p, f"edge ({e.i}, {e.j}) names a keyframe that is not a node")
    for k, Tk in zip(ids, T):
        check_rigid(Tk, f"{p}: node {k} T_wc")
    return RunGraph(cam, ids, T, [n.get("image") for n in nodes], [n.get("name") for n in nodes],
                    [float(n.get("timestamp_s", float("nan"))) for n in nodes], edges)


# ---------------------------------------------------------------------------------------------------------------------
# COLMAP


def _fmt(x: float) -> str:
    return repr(float(x))


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    q = rotmat_to_quat(R)  # (x, y, z, w)
    q = np.array([q[3], q[0], q[1], q[2]])
    return -q if q[0] < 0 else q


def export_colmap(run_dir: str | Path, out_dir: str | Path, layout: str = "flat") -> dict[str, object]:
    """Write the run ``run_dir`` as a COLMAP text model into ``out_dir`` (see the module docstring); ``layout``
    ``"flat"`` (``cameras.txt``, ``images.txt``, ``points3D.txt`` beside ``images/``) or ``"3dgs"`` (the text files
    under ``sparse/0/``). Returns counts and paths. The images are written first and ``cameras.txt`` last, each file
    atomically."""
    from .gaussians import SH_C0, read_gaussian_ply

    if layout not in ("flat", "3dgs"):
        raise ValueError(f"layout must be 'flat' or '3dgs', got {layout!r}")
    run, out = Path(run_dir), Path(out_dir)
    g = load_run_graph(run)
    ply = _need(run, "map.ply", "the Gaussian map, for points3D.txt")
    if g.camera is None:
        raise DataFormatError(run / POSEGRAPH_FILE, "no camera recorded")
    if not g.ids:
        raise DataFormatError(run / POSEGRAPH_FILE, "no keyframes")
    srcs = []
    for k, img in zip(g.ids, g.images):
        if img is None:
            raise DataFormatError(run / POSEGRAPH_FILE, f"keyframe {k} has no image recorded")
        srcs.append(_need(run, img, f"the input image of keyframe {k}"))
    gauss = read_gaussian_ply(ply)
    model = out if layout == "flat" else out / "sparse" / "0"
    names = []
    for k, src in zip(g.ids, srcs):
        name = f"{k:05d}{src.suffix}"
        with atomic_path(out / "images" / name) as tmp:
            shutil.copyfile(src, tmp)
        names.append(name)

    xyz = gauss["means"].astype(np.float64)
    rgb = np.clip(np.round(np.clip(gauss["colors"].astype(np.float64), 0, 1) * 255), 0, 255).astype(int)
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(xyz)}, mean track length: 0",
             f"# blurbench: Gaussian centres of map.ply, colour 0.5 + {SH_C0}*f_dc; error 0 = not measured"]
    lines += [f"{n + 1} {_fmt(p[0])} {_fmt(p[1])} {_fmt(p[2])} {c[0]} {c[1]} {c[2]} 0"
              for n, (p, c) in enumerate(zip(xyz, rgb))]
    write_text_atomic(model / "points3D.txt", "\n".join(lines) + "\n")

    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(g.ids)}, mean observations per image: 0"]
    for k, T_wc, name in zip(g.ids, g.T_wc, names):
        T_cw = invert_T(T_wc)
        q, t = _quat_wxyz(T_cw[:3, :3]), T_cw[:3, 3]
        lines.append(" ".join([str(k + 1), *map(_fmt, q), *map(_fmt, t), "1", name]))
        lines.append("")
    write_text_atomic(model / "images.txt", "\n".join(lines) + "\n")

    c = g.camera
    write_text_atomic(model / "cameras.txt", "\n".join([
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        "# Number of cameras: 1",
        f"1 PINHOLE {c.width} {c.height} {_fmt(c.fx)} {_fmt(c.fy)} {_fmt(c.cx)} {_fmt(c.cy)}"]) + "\n")
    return {"model": model, "images": len(names), "points": int(len(xyz)), "camera": c}


# ---------------------------------------------------------------------------------------------------------------------
# g2o


def information_to_g2o(information: np.ndarray) -> np.ndarray:
    """blurbench's ``Ω`` over ``(ρ, ω)`` → g2o's ``EdgeSE3`` information over ``(t, q_xyz)``: ``S Ω S``."""
    return G2O_INFO_SCALE[:, None] * np.asarray(information, dtype=np.float64) * G2O_INFO_SCALE[None, :]


def information_from_g2o(information: np.ndarray) -> np.ndarray:
    """Inverse of :func:`information_to_g2o`."""
    return np.asarray(information, dtype=np.float64) / (G2O_INFO_SCALE[:, None] * G2O_INFO_SCALE[None, :])


def _pose_fields(T: np.ndarray) -> list[str]:
    q = rotmat_to_quat(T[:3, :3])  # (qx, qy, qz, qw), g2o's order too
    if q[3] < 0:
        q = -q
    return [*map(_fmt, T[:3, 3]), *map(_fmt, q)]


def write_g2o(path: str | Path, ids: list[int], T_wc: np.ndarray, edges: list[GraphEdge],
              fixed: tuple[int, ...] = (0,)) -> None:
    """A g2o file (atomically): ``VERTEX_SE3:QUAT`` per node, ``FIX`` for ``fixed`` (those that are nodes),
    ``EDGE_SE3:QUAT`` per edge with the information converted by :func:`information_to_g2o`."""
    lines = [" ".join(["VERTEX_SE3:QUAT", str(int(k)), *_pose_fields(T)]) for k, T in zip(ids, T_wc)]
    fix = [int(k) for k in fixed if int(k) in set(int(i) for i in ids)]
    if fix:
        lines.append("FIX " + " ".join(map(str, fix)))
    for e in edges:
        info = information_to_g2o(e.information)[_UPPER]
        lines.append(" ".join(["EDGE_SE3:QUAT", str(e.i), str(e.j), *_pose_fields(e.T_i_j), *map(_fmt, info)]))
    write_text_atomic(path, "\n".join(lines) + "\n")


@dataclass
class G2oGraph:
    """What :func:`read_g2o` reads: vertex ids, poses ``[N, 4, 4]``, fixed ids, edges (information over ``(ρ, ω)``;
    the kind is not in the format: ``"loop"`` when ``j ≠ i + 1``, else ``"odometry"``)."""

    ids: list[int]
    T_wc: np.ndarray
    fixed: list[int]
    edges: list[GraphEdge]


def _pose_from_fields(vals: list[float]) -> np.ndarray:
    t, q = np.array(vals[:3]), np.array(vals[3:7])
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("zero or non-finite quaternion")
    return make_T(quat_to_rotmat(q / n), t)


def read_g2o(path: str | Path) -> G2oGraph:
    """Read ``VERTEX_SE3:QUAT``, ``EDGE_SE3:QUAT`` and ``FIX`` lines of a g2o file (other tags are refused, naming
    the line)."""
    p = Path(path)
    if not p.is_file():
        raise DataMissingError(f"g2o file {p} does not exist")
    ids, poses, fixed, edges = [], [], [], []
    for n, raw in enumerate(p.read_text().splitlines(), 1):
        tok = raw.split()
        if not tok or tok[0].startswith("#"):
            continue
        try:
            if tok[0] == "VERTEX_SE3:QUAT":
                if len(tok) != 9:
                    raise ValueError(f"{len(tok) - 1} fields")
                ids.append(int(tok[1]))
                poses.append(_pose_from_fields([float(x) for x in tok[2:9]]))
            elif tok[0] == "EDGE_SE3:QUAT":
                if len(tok) != 31:
                    raise ValueError(f"{len(tok) - 1} fields")
                i, j = int(tok[1]), int(tok[2])
                vals = [float(x) for x in tok[3:]]
                up = np.zeros((6, 6))
                up[_UPPER] = vals[7:]
                info = up + np.triu(up, 1).T
                edges.append(GraphEdge(i, j, _pose_from_fields(vals[:7]), information_from_g2o(info),
                                       "odometry" if j == i + 1 else "loop"))
            elif tok[0] == "FIX":
                fixed += [int(x) for x in tok[1:]]
            else:
                raise ValueError(f"unsupported tag {tok[0]}")
        except ValueError as e:
            raise DataFormatError(p, str(e), line=n,
                                  expected="VERTEX_SE3:QUAT id x y z qx qy qz qw | EDGE_SE3:QUAT i j x y z qx qy qz "
                                           "qw + 21 information entries | FIX id...") from None
    return G2oGraph(ids, np.array(poses).reshape(-1, 4, 4), fixed, edges)


def export_g2o(run_dir: str | Path, out_path: str | Path) -> dict[str, object]:
    """Write the pose graph of the run ``run_dir`` (its final keyframe poses and every odometry and loop edge) as
    g2o into ``out_path``; returns counts."""
    g = load_run_graph(run_dir)
    write_g2o(out_path, g.ids, g.T_wc, g.edges)
    return {"path": Path(out_path), "vertices": len(g.ids),
            "odometry_edges": sum(e.kind == "odometry" for e in g.edges),
            "loop_edges": sum(e.kind == "loop" for e in g.edges)}
