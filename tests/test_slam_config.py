"""The SLAM config tree (issue 16): one ``frontend`` section, shortcuts, per-deblurrer options, config.yaml round
trip, and the Router that SlamSystem builds from it."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from blurbench.config import build_config, config_to_dict, iter_options, load_mapping, parse_set_pairs, write_config
from blurbench.errors import ConfigError
from blurbench.slam.config import SLAM_ALIASES, FrontendConfig, SlamConfig


def _leaf_value(cfg, key):
    v = cfg
    for part in key.split("."):
        v = getattr(v, part)
    return v


def _changed(o):
    """A valid non-default value of option ``o`` (``--set`` spelling)."""
    if o.choices:
        return next(c for c in o.choices if c != o.default)
    if o.type is bool:
        return "false" if o.default else "true"
    if "tuple" in str(o.type):
        return "a,b"
    if o.type in (int, int | None):
        return str((o.default or 0) + 2)
    if o.type in (float, float | None):
        return "0.5" if o.default != 0.5 else "0.25"
    return "something"


def test_frontend_is_one_section_defined_once():
    from blurbench.slam import frontend

    assert frontend.FrontendConfig is FrontendConfig
    hints = {f.name: f.type for f in dataclasses.fields(SlamConfig)}
    assert "frontend" in hints
    for old in SLAM_ALIASES:  # the front end's options are no longer top-level fields
        assert old not in hints


def test_round_trip_through_config_yaml(tmp_path):
    for layer in ({}, {"blur_handling": "off"}, {"deblurrer": "wiener", "frontend.wiener.balance": 0.05},
                  {"deblurrer": "onnx", "deblur_model": "x.onnx", "frontend.onnx.providers": "A,B"},
                  {"frontend.threshold_policy": "fixed", "frontend.richardson_lucy.iterations": 7,
                   "tracking.levels": 2, "exposure_candidates": "0.5,1.0"}):
        cfg = build_config(SlamConfig, layer)
        write_config(tmp_path / "config.yaml", cfg, extra={"sequence": "demo"})
        data = load_mapping(tmp_path / "config.yaml")
        data.pop("sequence")
        assert build_config(SlamConfig, data) == cfg, layer


def test_config_yaml_holds_only_the_selected_deblurrers_options():
    fe = config_to_dict(SlamConfig())["frontend"]
    assert fe["richardson_lucy"] == {"iterations": 20, "tv_weight": 0.002}
    assert "wiener" not in fe and "onnx" not in fe
    fe = config_to_dict(build_config(SlamConfig, {"deblurrer": "wiener"}))["frontend"]
    assert "wiener" in fe and "richardson_lucy" not in fe
    assert "richardson_lucy" not in config_to_dict(build_config(SlamConfig, {"deblurrer": "none"}))["frontend"]


def test_every_frontend_option_is_listed_and_reachable_by_set():
    opts = [o for o in iter_options(SlamConfig) if o.key.startswith("frontend.")]
    keys = {o.key for o in opts}
    expected = {"frontend." + f.name for f in dataclasses.fields(FrontendConfig)
                if not dataclasses.is_dataclass(f.type if isinstance(f.type, type) else None)
                and f.name not in ("richardson_lucy", "wiener", "onnx", "learned")}
    for sec in ("richardson_lucy", "wiener", "onnx", "learned"):
        expected |= {f"frontend.{sec}.{f.name}" for f in dataclasses.fields(FrontendConfig.deblurrer_section_types()[sec])}
    assert keys == expected
    for name in ("relative_percentile", "relative_warmup", "fail_fraction", "fail_score", "max_laplacian_ratio",
                 "success_sigma_px", "robust_max_ratio", "blur_samples", "max_blur_samples",
                 "richardson_lucy.tv_weight", "richardson_lucy.iterations", "wiener.balance", "onnx.path"):
        assert f"frontend.{name}" in keys
    for o in opts:
        assert o.help, o.key
        section = o.key.split(".")[1]
        base = {"deblurrer": section} if section in ("wiener", "onnx", "learned") else {}
        if section == "onnx" and o.key != "frontend.onnx.path":
            base["frontend.onnx.path"] = "m.onnx"
        value = _changed(o)
        cfg = build_config(SlamConfig, base, parse_set_pairs([f"{o.key}={value}"]))
        assert _leaf_value(cfg, o.key) != o.default, o.key


def test_list_options_shows_frontend_and_shortcuts(capsys):
    from blurbench.cli import main

    with pytest.raises(SystemExit) as e:
        main(["slam", "--list-options"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for o in iter_options(SlamConfig):
        assert f"\n{o.key}  (" in text or text.startswith(f"{o.key}  (") or f"{o.key}  (" in text
    assert "[frontend.deblurrer=wiener only]" in text
    for alias, target in SLAM_ALIASES.items():
        assert f"{alias}  ->  {target}" in text


@pytest.mark.parametrize("alias,value,coerced", [
    ("blur_handling", "off", "off"), ("detector", "d.json", "d.json"), ("threshold", "fixed", "fixed"),
    ("threshold_ratio", "0.7", 0.7), ("threshold_window", "12", 12), ("success_test", "paper", "paper"),
    ("deblurrer", "none", "none"), ("deblur_iterations", "9", 9)])
def test_shortcuts_set_the_nested_option(alias, value, coerced):
    target = SLAM_ALIASES[alias]
    for layer in ({alias: value}, {alias.replace("_", "-"): value}):
        cfg = build_config(SlamConfig, layer)
        assert _leaf_value(cfg, target) == coerced
        assert getattr(cfg, alias) == coerced  # read-only view under the old name
    # a later layer wins, whichever spelling it uses
    assert _leaf_value(build_config(SlamConfig, {alias: value}, {target: _leaf_value(SlamConfig(), target)}),
                       target) == _leaf_value(SlamConfig(), target)
    with pytest.raises(AttributeError, match="shortcut"):
        setattr(SlamConfig(), alias, coerced)


def test_deblur_model_shortcut_and_onnx_needs_a_path():
    cfg = build_config(SlamConfig, {"deblurrer": "onnx", "deblur_model": "net.onnx"})
    assert cfg.frontend.onnx.path == "net.onnx" and cfg.deblur_model == "net.onnx"
    with pytest.raises(ConfigError, match=r"frontend\.deblurrer=onnx needs onnx\.path"):
        build_config(SlamConfig, {"deblurrer": "onnx"})


def test_cli_shortcut_flags_map_onto_the_section():
    from blurbench.cli import _build, build_parser

    args = build_parser().parse_args(["slam", "--blur-handling", "all", "--threshold", "fixed", "--threshold-ratio",
                                      "0.6", "--deblur-iterations", "4", "--success-test", "paper",
                                      "--set", "frontend.relative_warmup=3"])
    cfg = _build(SlamConfig, args)
    fe = cfg.frontend
    assert (fe.blur_handling, fe.threshold_policy, fe.relative_ratio, fe.richardson_lucy.iterations,
            fe.success_test, fe.relative_warmup) == ("all", "fixed", 0.6, 4, "paper", 3)
    # --set beats the flag
    args = build_parser().parse_args(["slam", "--deblurrer", "wiener", "--set", "frontend.deblurrer=none"])
    assert _build(SlamConfig, args).frontend.deblurrer == "none"


def test_foreign_deblurrer_option_is_refused():
    with pytest.raises(ConfigError, match=r"frontend\.richardson_lucy\.iterations=5: an option of the "
                                          r"richardson_lucy deblurrer, but deblurrer is 'wiener'"):
        build_config(SlamConfig, {"deblurrer": "wiener"}, parse_set_pairs(["frontend.richardson_lucy.iterations=5"]))
    with pytest.raises(ConfigError, match="wiener.balance.*deblurrer is 'none'.*takes no options"):
        build_config(SlamConfig, {"frontend": {"deblurrer": "none", "wiener": {"balance": 0.1}}})
    with pytest.raises(ConfigError, match="did you mean 'balance'"):
        build_config(SlamConfig, {"deblurrer": "wiener", "frontend.wiener.balanc": 0.1})
    with pytest.raises(ConfigError, match="did you mean 'blur_handling'"):
        build_config(SlamConfig, {"blur_handlin": "off"})
    with pytest.raises(ConfigError, match="did you mean 'relative'"):
        build_config(SlamConfig, {"threshold": "relativ"})


def test_registered_deblurrers_declare_the_sections_options():
    from blurbench.slam import deblur as D

    sections = FrontendConfig.deblurrer_section_types()
    for spec in D.list_deblurrers():
        if spec.options is None:
            assert spec.name not in sections
        else:
            assert sections[spec.name] is spec.options
            # the options are the factory's keywords
            if spec.name != "onnx":
                D.create_deblurrer(spec.name, **dataclasses.asdict(spec.options()))
    assert set(sections) == {"richardson_lucy", "wiener", "onnx", "learned"}


def test_repository_configs_still_build():
    """reports/suite.yaml slam jobs and the bench rows' options use only known keys."""
    from pathlib import Path

    from blurbench.slam.bench import DEMO_ROWS, KITCHEN_ROWS

    for r in (*KITCHEN_ROWS, *DEMO_ROWS):
        if r.kind == "ours":
            build_config(SlamConfig, r.options)
    suite = yaml.safe_load((Path(__file__).resolve().parents[1] / "reports" / "suite.yaml").read_text())
    jobs = [j for j in suite.get("jobs", suite if isinstance(suite, list) else []) if isinstance(j, dict)
            and j.get("kind") == "slam"]
    for j in jobs:
        build_config(SlamConfig, {k: v for k, v in j.items() if k not in ("name", "kind", "seq", "demo")})


# the values the Router got from SlamSystem before the front end became a section of SlamConfig (captured from the
# code as it was: FrontendConfig filled field by field in SlamSystem.__init__; its exposure_fraction, 0.5, was never
# read by the Router and is gone)
_BEFORE = dict(threshold_policy=None, relative_ratio=None, relative_window=30, relative_percentile=None,
               relative_warmup=5, fail_fraction=0.45 / 0.81, fail_score=None, max_laplacian_ratio=0.99,
               success_test="robust", success_sigma_px=2.0, robust_max_ratio=0.9, deblurrer="richardson_lucy",
               blur_samples=None, max_blur_samples=25, device="cpu")
_BEFORE_RL = {"iterations": 20, "tv_weight": 0.002, "device": "cpu"}
_BEFORE_POLICY = {"name": "relative", "ratio": 0.8, "window": 30, "percentile": 90.0, "warmup": 5}


@pytest.mark.parametrize("layer,mode", [({}, "detector"), ({"blur_handling": "off"}, "off"),
                                        ({"blur_handling": "all"}, "all")])
def test_slam_system_builds_the_router_as_before(layer, mode, tmp_path):
    from blurbench.datasets import open_sequence
    from blurbench.slam import deblur as D
    from blurbench.slam.system import SlamSystem

    system = SlamSystem(open_sequence("demo", width=64, height=48, num_frames=3), build_config(SlamConfig, layer),
                        tmp_path, progress=False)
    r = system.router
    fe = r.config
    assert fe.blur_handling == mode
    for k, v in _BEFORE.items():
        assert getattr(fe, k) == pytest.approx(v) if isinstance(v, float) else getattr(fe, k) == v, k
    assert (fe.richardson_lucy.iterations, fe.richardson_lucy.tv_weight, fe.onnx.path) == (20, 0.002, None)
    # the policy: without a detector the documented defaults; with one, its file's (the study's choice)
    want = dict(_BEFORE_POLICY)
    if mode == "detector" and (r.detector.recommended_policy or {}).get("name") == "relative":
        want.update(ratio=r.detector.recommended_policy["ratio"], percentile=r.detector.recommended_policy["percentile"])
    assert {k: getattr(r.policy, k) for k in want} == want
    if mode == "off":
        assert r.deblurrer is None and r.detector is None
    else:
        assert isinstance(r.deblurrer, D.RichardsonLucyDeblurrer)
        assert {k: getattr(r.deblurrer, k) for k in _BEFORE_RL} == _BEFORE_RL
        assert (r.detector is not None) == (mode == "detector")
    if mode == "detector":  # the committed detector, as before
        from blurbench.slam.frontend import Detector

        default = Detector.default()
        assert (r.detector.metric, r.detector.threshold) == (default.metric, default.threshold)


def test_yaml_off_is_the_choice_not_a_boolean():
    """YAML 1.1 reads ``off`` as False: a choice field takes it back as the choice ``off``."""
    for layer in (yaml.safe_load("blur_handling: off"), yaml.safe_load("frontend: {blur_handling: off}"),
                  parse_set_pairs(["frontend.blur_handling=off"])):
        assert build_config(SlamConfig, layer).frontend.blur_handling == "off"


def test_one_value_for_a_tuple_option_is_a_one_element_tuple():
    # ``--set tracking.iterations=10`` reads as the number 10; it is one element, not a TypeError
    cfg = build_config(SlamConfig, parse_set_pairs(["tracking.iterations=10", "mapping.bpn_kernel_sizes=3,5",
                                                        "mapping.bpn_switch_iterations=40"]))
    assert cfg.tracking.iterations == (10,) and cfg.mapping.bpn_kernel_sizes == (3, 5)
    assert cfg.mapping.bpn_switch_iterations == (40,)
    with pytest.raises(ConfigError, match="tracking.iterations"):
        build_config(SlamConfig, parse_set_pairs(["tracking.iterations=many"]))
