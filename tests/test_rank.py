"""``blurbench score`` and ``blurbench rank-metrics`` end to end on a synthesized pair dataset."""

from __future__ import annotations

import csv
import json

import cv2
import pytest

from blurbench.cli import main
from blurbench.datasets import open_sequence
from blurbench.errors import DataMissingError
from blurbench.metrics import REGISTRY, register_metric
from blurbench.metrics.detector import DetectorFile
from blurbench.metrics.rank import load_pairs, rank_metrics
from blurbench.metrics.scoring import score_files
from blurbench.synth import SynthConfig, synthesize

if "test_lapvar" not in REGISTRY:
    @register_metric("test_lapvar", lower_better=False, score_range=(0, None), input="grey", family="sharpness",
                     citation="variance of the Laplacian (test metric)", min_size=8)
    def _lapvar(x):
        return float(cv2.Laplacian(x, cv2.CV_64F).var())

    @register_metric("test_inverted", lower_better=True, score_range=(None, 0), input="grey", family="sharpness",
                     citation="negated variance of the Laplacian (test metric)", min_size=8)
    def _inv(x):
        return -float(cv2.Laplacian(x, cv2.CV_64F).var())

    @register_metric("test_fails_small", lower_better=False, score_range=(0, None), input="grey", family="sharpness",
                     citation="undefined below 500 px (test metric)", min_size=500)
    def _small(x):
        return float(x.mean())


@pytest.fixture(scope="module")
def pairs_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("pairs") / "demo-pairs"
    seq = open_sequence("demo", width=128, height=96, num_frames=8)
    synthesize(seq, SynthConfig(subframes=7, exposure=1.0, pairs=True, seed=1, preview=False,
                                pair_types=("motion", "mixed")), out, progress=False)
    return out


def test_rank_metrics_outputs(pairs_dir, tmp_path):
    pairs = load_pairs(pairs_dir)
    assert len(pairs) == 8 and {p.blur_type for p in pairs} <= {"motion", "mixed"}
    res = rank_metrics(pairs, tmp_path / "rank", metrics=["test_lapvar", "test_inverted", "test_fails_small"],
                       n_boot=200, cache=None, progress=False)
    out = tmp_path / "rank"
    rows = list(csv.DictReader(open(out / "ranking.csv")))
    assert [r["metric"] for r in rows][-1] == "test_fails_small"  # undefined everywhere: listed last, with the count
    lap = next(r for r in rows if r["metric"] == "test_lapvar")
    inv = next(r for r in rows if r["metric"] == "test_inverted")
    # polarity normalisation: the negated metric ranks exactly like the original
    for k in ("accuracy", "effect_size", "consistency"):
        assert float(lap[k]) == pytest.approx(float(inv[k]))
    assert float(lap["accuracy"]) >= 75
    assert float(lap["consistency_ci_low"]) <= float(lap["consistency"]) <= float(lap["consistency_ci_high"])
    scores = list(csv.DictReader(open(out / "scores.csv")))
    assert len(scores) == 8 * 3 and set(scores[0]) >= {"pair", "metric", "sharp_score", "blur_score"}
    det = json.loads((out / "detector.json").read_text())
    assert det["metric"] in ("test_lapvar", "test_inverted") and det["calibration"]["pairs"] == 8
    assert 0.5 <= det["calibration"]["balanced_accuracy"] <= 1 and 0 <= det["calibration"]["auc"] <= 1
    spec = DetectorFile.load(out / "detector.json")  # written through the format's owner: loads and re-writes as is
    assert spec.to_json() == (out / "detector.json").read_text() and spec.data == ("demo",)
    groups = {r["group"] for r in csv.DictReader(open(out / "ranking_by_group.csv"))}
    assert any(g.startswith("blur_type=") for g in groups)
    md = (out / "ranking.md").read_text()
    assert "ARNIQA-CSIQ 92.93" in md and "not measured here" in md
    for png in ("consistency.png", "distributions.png", "roc.png"):
        assert (out / png).stat().st_size > 3000
    assert res["detector"]["metric"] == det["metric"]


def test_score_cache_and_failures(pairs_dir, tmp_path):
    files = sorted((pairs_dir / "blur").iterdir())[:3]
    cache = tmp_path / "scores.sqlite"
    rows = score_files(files, ["test_lapvar", "test_fails_small"], cache=cache, progress=False)
    assert all(r["test_lapvar"] > 0 and r["test_fails_small"] is None for r in rows)
    assert "at least 500 px" in json.loads(rows[0]["errors"])["test_fails_small"]
    again = score_files(files, ["test_lapvar"], cache=cache, progress=False)
    assert [r["test_lapvar"] for r in again] == [r["test_lapvar"] for r in rows]
    broken = tmp_path / "broken.png"
    broken.write_bytes(files[0].read_bytes()[:100])
    r = score_files([broken], ["test_lapvar"], cache=None, progress=False)[0]
    assert r["test_lapvar"] is None and "cannot decode" in r["errors"]


def test_score_cli_and_missing_pairs(pairs_dir, tmp_path, capsys):
    out = tmp_path / "s.csv"
    assert main(["-q", "score", str(pairs_dir / "sharp"), "--metrics", "test_lapvar", "--out", str(out),
                 "--no-cache"]) == 0
    assert len(out.read_text().splitlines()) == 9
    assert main(["score", str(pairs_dir / "sharp"), "--metrics", "test_lapvr", "--out", str(out)]) == 2
    assert "did you mean" in capsys.readouterr().err
    bad = tmp_path / "bad"
    (bad / "sharp").mkdir(parents=True)
    (bad / "blur").mkdir()
    (bad / "pairs.csv").write_text("sharp,blur\nsharp/a.png,blur/a.png\n")
    with pytest.raises(DataMissingError, match="a.png"):
        load_pairs(bad)


def test_pairs_from_sequence_annotations(tmp_path):
    from blurbench.datasets.tum import export_tum

    src = export_tum(open_sequence("demo", width=48, height=36, num_frames=6), tmp_path / "seq")
    ann = tmp_path / "sharp.txt"
    ann.write_text("0\n3\n")
    pairs = load_pairs(src, annotations=ann, max_gap_s=0.1)
    assert len(pairs) == 4 and all(p.blur_type == "natural" for p in pairs)
    assert pairs[0].sharp.name == sorted((src / "rgb").iterdir())[0].name


def test_the_offline_panel_has_at_least_39_classical_metrics():
    from blurbench.metrics import list_metrics

    classical = [s for s in list_metrics() if s.family in ("nr-iqa", "sharpness", "focus")]
    names = {s.name for s in classical}
    assert len(classical) >= 39
    for required in ("brisque", "niqe", "piqe", "entropy", "cpbd", "jnb", "marziliano", "blur_effect", "s3", "lpc_si",
                     "fish", "mlv", "sharpness_index", "q_metric", "lbp_sharpness", "wavelet_blur_extent",
                     "spectral_slope", "fm_demasilamani", "teng", "tenv", "lapv", "lapm", "lapd", "bren", "grae",
                     "grat", "sfrq", "gder", "sfil", "curv", "cont", "helm", "vola", "gllv", "acmo", "dcte", "wavs",
                     "wavr", "tv"):
        assert required in names, required
    assert all(s.citation for s in classical)


def test_pairs_of_different_sizes_are_named(pairs_dir, tmp_path):
    import shutil

    from blurbench.errors import DataFormatError
    from blurbench.io import read_rgb, write_image

    bad = tmp_path / "bad"
    shutil.copytree(pairs_dir, bad)
    victim = sorted((bad / "blur").iterdir())[2]
    write_image(victim, read_rgb(victim)[:50, :60])
    with pytest.raises(DataFormatError, match="different sizes") as e:
        load_pairs(bad)
    assert victim.name in str(e.value) and "60x50" in str(e.value)


def test_score_with_workers_matches_serial(pairs_dir):
    files = sorted((pairs_dir / "sharp").iterdir())[:4]
    serial = score_files(files, ["lapv", "blur_effect"], cache=None, progress=False)
    par = score_files(files, ["lapv", "blur_effect"], workers=2, cache=None, progress=False)
    assert [(r["lapv"], r["blur_effect"]) for r in serial] == [(r["lapv"], r["blur_effect"]) for r in par]
