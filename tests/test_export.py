"""``blurbench export colmap|g2o``: a finished SLAM run read back by pycolmap and by the module's own g2o reader."""

from __future__ import annotations

import json

import numpy as np
import pytest

from blurbench.cli import main
from blurbench.errors import DataFormatError, DataMissingError
from blurbench.geometry import invert_T, make_T, rotation_exp
from blurbench.io import read_rgb
from blurbench.slam.export import (GraphEdge, information_from_g2o, information_to_g2o, load_run_graph, read_g2o,
                                   write_g2o)
from blurbench.trajectory import read_tum_trajectory

# a tiny run: 6 demo frames at 96x72, a keyframe at nearly every frame, no renders
CFG = {"width": 96, "height": 72, "threads": 2, "final_iterations": 3, "global_iterations": 2, "global_every": 2,
       "mapping.iterations": 3, "keyframe_translation_m": 0.01, "keyframe_rotation_deg": 1.0, "heldout_every": 0,
       "write_renders": False}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from blurbench.config import build_config
    from blurbench.datasets import open_sequence
    from blurbench.slam import SlamConfig, SlamSystem

    out = tmp_path_factory.mktemp("export") / "run"
    res = SlamSystem(open_sequence("demo:96x72", num_frames=6), build_config(SlamConfig, CFG), out,
                     progress=False).run()
    assert res.keyframes >= 3
    return out


def test_run_records_posegraph_and_keyframe_images(run_dir):
    g = load_run_graph(run_dir)
    kf = read_tum_trajectory(run_dir / "keyframes.txt").T_wc
    assert len(g.ids) == len(kf) == json.loads((run_dir / "runtime.json").read_text())["keyframes"]
    assert np.allclose(g.T_wc, kf, atol=1e-6)  # keyframes.txt's rounding
    assert (g.camera.width, g.camera.height) == (96, 72) and g.camera.fx > 0
    assert [(e.i, e.j, e.kind) for e in g.edges] == [(k - 1, k, "odometry") for k in g.ids[1:]]
    for e in g.edges:
        assert np.allclose(e.information, e.information.T) and np.linalg.eigvalsh(e.information).min() >= -1e-6
    for img in g.images:
        assert read_rgb(run_dir / img).shape == (72, 96, 3)


def test_colmap_round_trip_through_pycolmap(run_dir, tmp_path, capsys):
    pycolmap = pytest.importorskip("pycolmap")
    from blurbench.slam.gaussians import read_gaussian_ply

    out = tmp_path / "colmap"
    assert main(["-q", "export", "colmap", str(run_dir), str(out)]) == 0
    assert "COLMAP text model" in capsys.readouterr().out
    g = load_run_graph(run_dir)
    rec = pycolmap.Reconstruction(str(out))
    assert len(rec.cameras) == 1
    cam = rec.cameras[1]
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (96, 72)
    c = g.camera
    assert np.allclose(cam.params, [c.fx, c.fy, c.cx, c.cy], atol=1e-12)
    assert len(rec.images) == len(g.ids)
    for k, T_wc in zip(g.ids, g.T_wc):
        im = rec.images[k + 1]
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        assert np.abs(cfw.matrix() - invert_T(T_wc)[:3]).max() <= 1e-6
        assert im.camera_id == 1 and (out / "images" / im.name).is_file()
        assert read_rgb(out / "images" / im.name).shape == (72, 96, 3)
    gauss = read_gaussian_ply(run_dir / "map.ply")
    assert rec.num_points3D() == len(gauss["means"]) > 0
    pid = min(rec.points3D)
    p = rec.points3D[pid]
    assert np.allclose(p.xyz, gauss["means"][pid - 1], atol=1e-6)
    assert np.array_equal(p.color, np.clip(np.round(np.clip(gauss["colors"][pid - 1], 0, 1) * 255), 0, 255))
    # the 3DGS layout: the same model under sparse/0/
    assert main(["-q", "export", "colmap", str(run_dir), str(tmp_path / "gs"), "--layout", "3dgs"]) == 0
    assert len(pycolmap.Reconstruction(str(tmp_path / "gs" / "sparse" / "0")).images) == len(g.ids)
    assert (tmp_path / "gs" / "images").is_dir()


def test_g2o_round_trip_of_a_run(run_dir, tmp_path, capsys):
    path = tmp_path / "graph.g2o"
    assert main(["-q", "export", "g2o", str(run_dir), str(path)]) == 0
    assert "odometry" in capsys.readouterr().out
    g, back = load_run_graph(run_dir), read_g2o(path)
    assert back.ids == g.ids and back.fixed == [0]
    assert np.abs(back.T_wc - g.T_wc).max() <= 1e-12
    assert len(back.edges) == len(g.edges)
    for a, b in zip(g.edges, back.edges):
        assert (a.i, a.j, a.kind) == (b.i, b.j, b.kind)
        assert np.abs(a.T_i_j - b.T_i_j).max() <= 1e-12
        assert np.allclose(a.information, b.information, rtol=1e-12, atol=0)


def test_g2o_format_and_information_convention(tmp_path):
    rng = np.random.default_rng(3)
    T = [make_T(rotation_exp(rng.normal(size=3) * 0.5), rng.normal(size=3)) for _ in range(4)]
    A = rng.normal(size=(6, 6))
    info = A @ A.T + 6 * np.eye(6)
    edges = [GraphEdge(0, 1, invert_T(T[0]) @ T[1], info, "odometry"),
             GraphEdge(1, 2, invert_T(T[1]) @ T[2], np.eye(6), "odometry"),
             GraphEdge(0, 3, invert_T(T[0]) @ T[3], 2 * info, "loop")]
    path = tmp_path / "g.g2o"
    write_g2o(path, [0, 1, 2, 3], np.stack(T), edges)
    lines = path.read_text().splitlines()
    v = lines[0].split()
    assert v[0] == "VERTEX_SE3:QUAT" and len(v) == 9 and v[1] == "0"
    assert np.allclose([float(x) for x in v[2:5]], T[0][:3, 3])  # x y z, then qx qy qz qw (unit)
    assert abs(np.linalg.norm([float(x) for x in v[5:9]]) - 1) < 1e-12
    assert "FIX 0" in lines
    e = next(ln for ln in lines if ln.startswith("EDGE_SE3:QUAT 0 1 ")).split()
    assert len(e) == 3 + 7 + 21
    up = [float(x) for x in e[10:]]
    g2o_info = information_to_g2o(info)
    # 21 entries, row by row over the upper triangle: (0,0) (0,1) .. (0,5) (1,1) .. (5,5)
    assert up[:6] == pytest.approx(g2o_info[0]) and up[6:11] == pytest.approx(g2o_info[1, 1:])
    assert up[-1] == pytest.approx(g2o_info[5, 5])
    # the rotation part is over the quaternion's vector part (≈ ω/2): rotation block × 4, cross blocks × 2
    assert g2o_info[3:, 3:] == pytest.approx(4 * info[3:, 3:]) and g2o_info[:3, 3:] == pytest.approx(2 * info[:3, 3:])
    assert g2o_info[:3, :3] == pytest.approx(info[:3, :3])
    assert np.allclose(information_from_g2o(g2o_info), info, rtol=1e-14)
    back = read_g2o(path)
    assert back.ids == [0, 1, 2, 3] and np.abs(back.T_wc - np.stack(T)).max() < 1e-12
    assert [(x.i, x.j, x.kind) for x in back.edges] == [(0, 1, "odometry"), (1, 2, "odometry"), (0, 3, "loop")]
    for a, b in zip(edges, back.edges):
        assert np.abs(a.T_i_j - b.T_i_j).max() < 1e-12 and np.allclose(a.information, b.information, rtol=1e-12)
    # the first-order meaning: a small error twist has (about) the same cost in both parametrisations
    from blurbench.geometry import rotmat_to_quat

    xi = np.concatenate([rng.normal(size=3) * 1e-4, rng.normal(size=3) * 1e-4])
    E = make_T(rotation_exp(xi[3:]), xi[:3])
    q = rotmat_to_quat(E[:3, :3])
    r_g2o = np.concatenate([E[:3, 3], q[:3] * np.sign(q[3])])
    assert r_g2o @ g2o_info @ r_g2o == pytest.approx(xi @ info @ xi, rel=1e-3)


def test_malformed_or_missing_run_folder_names_the_file(run_dir, tmp_path, capsys):
    with pytest.raises(DataMissingError, match="does not exist"):
        load_run_graph(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataMissingError, match="posegraph.json is missing"):
        load_run_graph(empty)
    assert main(["export", "g2o", str(empty), str(tmp_path / "x.g2o")]) == 2
    assert "posegraph.json" in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "posegraph.json").write_text('{"schema": "blurbench.slam.posegraph.v1", "camera": null, "nodes": [{}]}')
    with pytest.raises(DataFormatError, match="posegraph.json"):
        load_run_graph(bad)
    # a run folder without its map: colmap names map.ply
    part = tmp_path / "part"
    part.mkdir()
    (part / "posegraph.json").write_text((run_dir / "posegraph.json").read_text())
    assert main(["export", "colmap", str(part), str(tmp_path / "c")]) == 2
    assert "map.ply" in capsys.readouterr().err
    (part / "map.ply").write_bytes((run_dir / "map.ply").read_bytes())
    assert main(["export", "colmap", str(part), str(tmp_path / "c")]) == 2
    assert "keyframe_images/00000.png" in capsys.readouterr().err
    bad_g2o = tmp_path / "bad.g2o"
    bad_g2o.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 1 0 0 0\n")
    with pytest.raises(DataFormatError, match="line 2"):
        read_g2o(bad_g2o)
