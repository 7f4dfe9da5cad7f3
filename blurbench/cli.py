"""The ``blurbench`` command line: a thin layer over the library (every command is a library call).

Commands: ``synthesize``, ``eval``, ``report``, ``datasets list|info|download|verify|export``, ``bench synth``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import typing
from pathlib import Path
from typing import Any

from . import __version__
from .config import build_config, field_help, load_mapping, parse_set_pairs
from .errors import BlurbenchError
from .progress import setup_logging

log = logging.getLogger("blurbench")


def _add_common(p: argparse.ArgumentParser, top: bool = False) -> None:
    # sub-commands accept -v/-q too; SUPPRESS keeps them from resetting what was given before the command
    dflt = (lambda v: v) if top else (lambda v: argparse.SUPPRESS)
    g = p.add_mutually_exclusive_group()
    g.add_argument("-v", "--verbose", action="count", default=dflt(0), help="more log output (-vv: debug)")
    g.add_argument("-q", "--quiet", action="store_true", default=dflt(False),
                   help="only warnings and errors; no progress bars")


def _add_seq_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seq", "--input", dest="seq", default="demo", metavar="NAME|PATH",
                   help="sequence name (demo, fr1_desk, fr3_office, ...; see `blurbench datasets list`) or a folder/"
                        "file in any supported layout (default: demo, the embedded scene)")
    p.add_argument("--format", dest="fmt", default=None, metavar="FMT",
                   help="force a reader instead of detecting the layout (tum, 7scenes, replica, replica_blurry, "
                        "scannet, llff, images, video, raw, demo)")
    p.add_argument("--data-root", default=None, metavar="DIR",
                   help="where named sequences live (default: $BLURBENCH_DATA, else ~/.cache/blurbench)")
    p.add_argument("--max-diff", type=float, default=None, metavar="S",
                   help="TUM: maximum colour/depth timestamp difference for association, seconds (default: 0.02)")
    p.add_argument("--width", type=int, default=None, help="demo: image width in pixels (default: 320)")
    p.add_argument("--height", type=int, default=None, help="demo: image height in pixels (default: 240)")
    p.add_argument("--fps", type=float, default=None, help="demo: frame rate in Hz (default: 30); images: timestamps")
    p.add_argument("--num-frames", type=int, default=None,
                   help="demo: number of frames rendered along the path (default: 90)")


def _add_executor_options(p: argparse.ArgumentParser, what: str = "tasks") -> None:
    """``--executor``, ``--workers``, ``--scheduler`` (blurbench.executor), the same on every command that runs many
    independent tasks."""
    from .executor import EXECUTORS

    g = p.add_argument_group("executor options")
    g.add_argument("--executor", default=None, choices=tuple(EXECUTORS),
                   help=f"where the {what} run: " + "; ".join(f"{k}: {v}" for k, v in EXECUTORS.items()) +
                        " (default: processes with --workers > 1, dask with --scheduler, else local)")
    g.add_argument("--workers", type=int, default=1, metavar="N",
                   help=f"{what} run at once: worker processes of processes / the dask LocalCluster, one thread "
                        "each (default: 1)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing dask cluster's scheduler, e.g. tcp://HOST:8786 (implies --executor dask; "
                        "needs blurbench[cluster])")


def _executor_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    return {"executor": args.executor, "workers": args.workers, "scheduler": args.scheduler}


def _reader_options(args: argparse.Namespace) -> dict[str, Any]:
    opts: dict[str, Any] = {}
    if args.max_diff is not None:
        opts["max_diff_s"] = args.max_diff
    is_demo = str(args.seq).startswith("demo")
    for k in ("width", "height", "num_frames"):
        v = getattr(args, k)
        if v is not None:
            if not is_demo:
                raise BlurbenchError(f"--{k.replace('_', '-')} applies to the demo scene only")
            opts[k] = v
    if args.fps is not None:
        opts["fps"] = args.fps
    return opts


def _add_dataclass_options(p: argparse.ArgumentParser, cls: type, group_title: str, prefix: str = "",
                           flag_sections: tuple[str, ...] = ()) -> None:
    """One option per dataclass field: ``--field-name``, typed, with the field's help and default. Nested sections
    are set with ``--set section.option=value`` or a config file; those named in ``flag_sections`` get flags too,
    ``--section-field-name`` in a group of their own."""
    g = p.add_argument_group(group_title)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            if f.name in flag_sections:
                _add_dataclass_options(p, hints[f.name], f"{f.name} options ({field_help(cls, f.name)})",
                                       prefix=f"{prefix}{f.name}.")
            continue
        flag = "--" + (prefix + f.name).replace(".", "-").replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        if default is None and prefix:
            shown = "from the preset"
        text = f"{field_help(cls, f.name)} (default: {shown})".replace("%", "%%")
        tp = hints[f.name]
        dest = f"cfg_{prefix}{f.name}"
        if tp is bool or tp == (bool | None):
            g.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            g.add_argument(flag, dest=dest, default=None, metavar=f.name.upper(), help=text)
    if prefix:
        return
    from .config import format_value, iter_options

    leaves = {o.key: o for o in iter_options(cls)}
    for alias, target in (getattr(cls, "CONFIG_ALIASES", None) or {}).items():  # shortcut flags of nested options
        o = leaves[target]
        text = f"{o.help} (shortcut of --set {target}=...; default: {format_value(o.default)})".replace("%", "%%")
        flag = "--" + alias.replace("_", "-")
        if o.type is bool:
            g.add_argument(flag, dest=f"cfg_{alias}", action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            g.add_argument(flag, dest=f"cfg_{alias}", default=None, metavar=alias.upper(), help=text)


def format_options(cls: type) -> str:
    """Every leaf option of config dataclass ``cls`` (nested sections as ``section.option``): one line
    ``KEY  (TYPE[, one of: A|B], default: VALUE)`` each, the help text indented below it. Defaults are written the
    way ``--set KEY=VALUE`` reads them back."""
    import textwrap

    from .config import format_value, iter_options, type_name

    lines = []
    for o in iter_options(cls):
        allowed = f", one of: {'|'.join(map(format_value, o.choices))}" if o.choices else ""
        lines.append(f"{o.key}  ({type_name(o.type)}{allowed}, default: {format_value(o.default)})")
        lines += textwrap.wrap(o.help or "(no help text)", 112, initial_indent="    ", subsequent_indent="    ",
                               break_long_words=False, break_on_hyphens=False)
    aliases = getattr(cls, "CONFIG_ALIASES", None) or {}
    if aliases:
        lines += ["", "Shortcuts (also --flags; KEY=VALUE sets the nested option):"]
        lines += [f"{a}  ->  {t}" for a, t in aliases.items()]
    return "\n".join(lines)


class _ListOptionsAction(argparse.Action):
    """``--list-options``: print :func:`format_options` of ``config_cls`` and exit 0 (like ``--help``)."""

    def __init__(self, option_strings, dest, config_cls: type, help: str | None = None):
        super().__init__(option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, nargs=0, help=help)
        self.config_cls = config_cls

    def __call__(self, parser, namespace, values, option_string=None):
        try:
            print(f"Options of `{parser.prog}` (--set KEY=VALUE, or KEY: VALUE in a --config file; the top-level "
                  f"ones also as --flags):\n")
            print(format_options(self.config_cls), flush=True)
        except BrokenPipeError:  # piped into `head` and the like
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        parser.exit(0)


def _explicit_fields(args: argparse.Namespace) -> dict[str, Any]:
    return {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg_") and v is not None}


def _build(cls, args) -> Any:
    file_layer = load_mapping(args.config) if getattr(args, "config", None) else {}
    return build_config(cls, file_layer, _explicit_fields(args), parse_set_pairs(getattr(args, "set", None)))


# ----------------------------------------------------------------------------------------------------------


def cmd_synthesize(args: argparse.Namespace) -> int:
    from .datasets import open_sequence
    from .synth import SynthConfig, synthesize

    cfg = _build(SynthConfig, args)
    seq = open_sequence(args.seq, data_root=args.data_root, fmt=args.fmt, **_reader_options(args))
    out = Path(args.out) if args.out else Path("out") / f"{seq.name}-{'pairs' if cfg.pairs else 'blurry'}"
    log.info("synthesizing %d frames of %s (%s) into %s", len(seq), seq.name, seq.format, out)
    res = synthesize(seq, cfg, out, resume=args.resume, progress=not args.quiet)
    print(res.summary())
    return 0


def cmd_slam(args: argparse.Namespace) -> int:
    from .slam import DemoInput, SlamConfig, open_slam_input, run_slam

    cfg = _build(SlamConfig, args)
    from .slam.viewer import viewer_from_options

    viewer = viewer_from_options(args.viewer, rerun_save=args.rerun_save, rerun_connect=args.rerun_connect,
                                 image_scale=args.viewer_image_scale, map_every=args.viewer_map_every,
                                 map_points=args.viewer_map_points)  # before the input: a missing package fails fast
    opts: dict[str, Any] = {}
    if args.max_diff is not None:
        opts["max_diff_s"] = args.max_diff
    if args.fmt:
        opts["fmt"] = args.fmt
    name = str(args.seq)
    out = Path(args.out) if args.out else Path("out") / f"slam-{Path(name).name.replace(':', '_')}"
    demo = DemoInput(frames=args.demo_frames, fps=args.demo_fps, blur=args.demo_blur, exposure_s=args.demo_exposure_s,
                     sensor=args.demo_sensor, seed=cfg.seed)
    seq = open_slam_input(name, out, cfg.width, cfg.height, demo, data_root=args.data_root,
                          progress=not args.quiet, **opts)
    log.info("SLAM on %s (%d frames, %s) -> %s", seq.name, len(seq), seq.format, out)
    res = run_slam(seq, cfg, out, resume=args.resume, progress=not args.quiet, viewer=viewer)
    print(res.summary())
    return 130 if res.interrupted else 0


def cmd_datasets_list(args: argparse.Namespace) -> int:
    from .datasets import CATALOG, resolve_data_root, sequence_dir

    root = resolve_data_root(args.data_root)
    rows = [("demo", "embedded", "yes", "procedural textured RGB-D room on the TUM fr1_desk path (no download)")]
    for e in CATALOG:
        present = "yes" if sequence_dir(e, args.data_root).exists() else "no"
        rows.append((e.name, e.dataset, present, e.description + ("" if e.url else "  [manual download]")))
    if args.json:
        print(json.dumps([dict(zip(("name", "dataset", "present", "description"), r)) for r in rows], indent=2))
        return 0
    print(f"data root: {root}")
    w = max(len(r[0]) for r in rows)
    print(f"{'name':<{w}}  {'dataset':<10}  {'here':<4}  description")
    for r in rows:
        print(f"{r[0]:<{w}}  {r[1]:<10}  {r[2]:<4}  {r[3]}")
    return 0


def cmd_datasets_info(args: argparse.Namespace) -> int:
    from .datasets import open_sequence

    seq = open_sequence(args.name, data_root=args.data_root, fmt=args.fmt)
    print(json.dumps(seq.info(), indent=2, default=str))
    return 0


def _entry(name: str):
    from .datasets import find_named
    from .errors import DataMissingError

    e = find_named(name)
    if e is None:
        raise DataMissingError(f"no named sequence {name!r}", hint="see `blurbench datasets list`")
    return e


def cmd_datasets_download(args: argparse.Namespace) -> int:
    from .datasets.download import download_sequence

    path = download_sequence(_entry(args.name), data_root=args.data_root, progress=not args.quiet,
                             keep_archive=args.keep_archive)
    print(f"{args.name}: {path}")
    return 0


def cmd_datasets_verify(args: argparse.Namespace) -> int:
    from .datasets.download import verify_sequence

    rep = verify_sequence(_entry(args.name), data_root=args.data_root)
    print(rep.summary())
    return 0 if rep.ok else 1


EVO_FORMATS = ("tum", "kitti", "euroc")


def _evo_positional_form(args: argparse.Namespace) -> None:
    """``blurbench eval FORMAT REF EST [-a] [-s]`` as evo_ape users type it, mapped onto --gt/--est/--align and the
    formats: evo aligns nothing without -a (alignment none), -a is SE(3), -a -s Sim(3); -s alone (evo's scale-only
    correction) has no blurbench equivalent and is refused. euroc: the reference is EuRoC's csv, the estimate is
    detected (evo expects TUM)."""
    pos = list(args.evo or [])
    if not pos:
        if args.evo_scale:
            args.cfg_alignment = _with_scale(args.cfg_alignment or "se3")
        return
    if len(pos) != 3 or pos[0] not in EVO_FORMATS:
        raise BlurbenchError(f"eval takes FORMAT REF EST ({'|'.join(EVO_FORMATS)}) or --est/--gt, got "
                             f"{' '.join(pos)}")
    if args.est or args.gt:
        raise BlurbenchError("give the trajectories either as FORMAT REF EST or with --est/--gt, not both")
    fmt, args.gt, args.est = pos
    args.cfg_gt_format = args.cfg_gt_format or fmt
    if fmt != "euroc":
        args.cfg_est_format = args.cfg_est_format or fmt
    align = args.cfg_alignment or ("se3" if args.evo_align else "none")
    args.cfg_alignment = _with_scale(align) if args.evo_scale else align


def _with_scale(align: str) -> str:
    if align == "none":
        raise BlurbenchError("-s/--correct_scale without -a (evo's scale-only correction) is not supported: use -a -s "
                             "(Sim(3) alignment) or --align sim3")
    return "sim3"


def cmd_eval(args: argparse.Namespace) -> int:
    from .evaluation.run import EvalConfig, evaluate, format_table, run_eval

    _evo_positional_form(args)
    cfg = _build(EvalConfig, args)
    inputs = dict(renders=args.renders, gt_images=args.gt_images, keyframes=args.keyframes)
    if args.out:  # the library writes metrics.json, the plots and config.yaml
        result, written = run_eval(args.est, args.gt, args.out, cfg, **inputs)
    else:
        result, written = evaluate(args.est, args.gt, cfg, **inputs), []
    print(format_table(result))
    if written:
        print(f"\nwrote {', '.join(p.name for p in written)} to {args.out}")
    return 0


def cmd_export_colmap(args: argparse.Namespace) -> int:
    from .slam.export import export_colmap

    r = export_colmap(args.run_dir, args.out_dir, layout=args.layout)
    print(f"wrote a COLMAP text model ({r['images']} images, {r['points']} points) to {r['model']}")
    return 0


def cmd_export_g2o(args: argparse.Namespace) -> int:
    from .slam.export import export_g2o

    r = export_g2o(args.run_dir, args.out)
    print(f"wrote {r['vertices']} vertices, {r['odometry_edges']} odometry and {r['loop_edges']} loop edges to "
          f"{r['path']}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from . import suite
    from .evaluation import report as rep
    from .io import write_json_atomic

    folders = list(args.results)
    spread_path = Path(args.spread)
    if args.measure_spread:
        if not args.suite:
            raise BlurbenchError("--measure-spread needs --suite FILE (its slam jobs are rerun with several seeds)")
        work = Path(args.work)  # the spread runs beside --work, never inside it (they are not leaderboard entries)
        spread = suite.measure_spread(args.suite, work.with_name(work.name + "-spread"), args.measure_spread,
                                      shared_data=args.shared_data, progress=not args.quiet,
                                      **_executor_kwargs(args))
        write_json_atomic(spread_path, {"schema": "blurbench.spread.v1", "seeds": args.measure_spread,
                                        "suite": str(args.suite), "entries": spread})
        print(f"run-to-run spread of {len(spread)} entries over {args.measure_spread} seeds: {spread_path}")
    if args.suite:
        work = Path(args.work)
        suite.run_suite(args.suite, work, shared_data=args.shared_data, progress=not args.quiet,
                        resume=args.resume, **_executor_kwargs(args))
        folders.append(str(work))
    if not folders:
        raise BlurbenchError("nothing to report: give result folders and/or --suite FILE")
    entries = rep.collect(folders)
    md, page = rep.write_leaderboard(entries, args.out)
    if args.print:
        print(md.read_text())
    print(f"leaderboard: {md} and {page} ({len(entries)} entries)")
    baseline = Path(args.baseline)
    if args.update_baseline:
        spread = json.loads(spread_path.read_text())["entries"] if spread_path.is_file() else None
        write_json_atomic(baseline, rep.make_baseline(entries, spread))
        print(f"baseline written: {baseline}" + (f" (relative tolerances from {spread_path})" if spread else
                                                  " (no spread measured: default relative tolerances)"))
    if args.check:
        if not baseline.is_file():
            raise BlurbenchError(f"--check: no baseline at {baseline} (create it with --update-baseline)")
        problems = rep.check_baseline(entries, json.loads(baseline.read_text()))
        if problems:
            print("REGRESSIONS against " + str(baseline) + ":\n  " + "\n  ".join(problems), file=sys.stderr)
            return 1
        print(f"no regression against {baseline}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from .sweep import run_sweep

    try:
        res = run_sweep(args.spec, args.out, shared_data=args.shared_data, progress=not args.quiet,
                        **_executor_kwargs(args))
    except KeyboardInterrupt:
        print("interrupted; rerun the same command to resume (finished jobs are kept)", file=sys.stderr)
        return 130
    print(Path(res["summary"]["md"]).read_text())
    print(f"{res['jobs']} jobs: {res['skipped']} finished before, {res['ran']} run, {res['failed']} failed; summary in "
          f"{res['summary']['csv']}, {res['summary']['md']}, {res['summary']['png']}")
    return 1 if res["failed"] else 0


def cmd_metrics_list(args: argparse.Namespace) -> int:
    import blurbench.metrics as bm

    rows = [s.row() for s in bm.list_metrics(args.family)]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    w = max(len(r["name"]) for r in rows) if rows else 4
    print(f"{'name':<{w}}  {'better':<6}  {'family':<9}  {'input':<11}  {'backend':<7}  {'source':<34}  available")
    for r in rows:
        src = r["citation"] if len(r["citation"]) <= 34 else r["citation"][:31] + "..."
        print(f"{r['name']:<{w}}  {'lower' if r['lower_better'] else 'higher':<6}  {r['family']:<9}  {r['input']:<11}  "
              f"{r['backend']:<7}  {src:<34}  {'yes' if r['available'] else 'no: ' + r['why_not']}")
    print(f"{len(rows)} metrics ({sum(r['available'] for r in rows)} available)")
    return 0


def cmd_weights_list(args: argparse.Namespace) -> int:
    from .metrics import deep

    rows = deep.weights_table()
    print(f"ONNX models: {deep.weights_dir() / 'onnx'}/<name>.onnx + <name>.json (registered as onnx:<name>)")
    print(f"pyiqa weights: {deep.pyiqa_cache_dir()}")
    for r in rows:
        print(f"{r['metric']:<22} {r['backend']:<6} {'ready' if r['package'] else 'unavailable: ' + r['why_not']}\n"
              f"{'':<29}needs: {r['weights']}")
    return 0


def cmd_weights_verify(args: argparse.Namespace) -> int:
    import skimage.data

    if args.name == "learned":  # the shipped learned deblurrer (no metric has this name)
        from .slam.deblur import verify_learned_deblurrer

        print(verify_learned_deblurrer(skimage.data.astronaut()))
        return 0
    from .metrics import create_metric

    m = create_metric(args.name)
    v = m(skimage.data.astronaut())
    print(f"{m.name}: ok (score {v:.6g} on scikit-image's astronaut photograph)")
    return 0


def cmd_score(args: argparse.Namespace) -> int:
    from .metrics.scoring import collect_images, default_cache_path, score_files, summarise_failures, write_table

    files = collect_images(args.inputs)
    metrics = [m.strip() for m in args.metrics.split(",")] if args.metrics else None
    rows = score_files(files, metrics, cache=None if args.no_cache else default_cache_path(),
                       progress=not args.quiet, **_executor_kwargs(args))
    path = write_table(rows, args.out)
    fails = summarise_failures(rows)
    print(f"scored {len(rows)} images with {len(rows[0]) - 2} metrics into {path}")
    if fails:
        print("undefined or failed (image count, reasons in the errors column): " +
              ", ".join(f"{m} {n}" for m, n in sorted(fails.items())))
    return 0


def cmd_deblur(args: argparse.Namespace) -> int:
    if args.list_methods:
        from .slam.deblur import list_deblurrers

        for spec in list_deblurrers():
            print(f"{spec.name:<16} {'non-blind (needs a blur field)' if spec.needs_field else 'blind':<31} "
                  f"{spec.description}")
        return 0
    if args.inp is None or args.out is None:
        raise BlurbenchError("deblur needs IN and OUT (or --list-methods)")
    from .slam.deblur_apply import deblur_path

    res = deblur_path(args.inp, args.out, method=args.method, model=args.model, options=parse_set_pairs(args.set),
                      motion_px=args.motion_px, angle_deg=args.angle_deg, n_samples=args.samples,
                      oracle=not args.no_oracle, fmt=args.fmt, device=args.device, resume=args.resume,
                      overwrite=args.overwrite, progress=not args.quiet, **_executor_kwargs(args))
    ms = f", {1000 * res.seconds_per_image:.0f} ms per image" if res.seconds_per_image is not None else ""
    print(f"deblurred {res.written} images ({res.kind}" + (f", {res.layout} layout" if res.layout else "") +
          f") with {res.method} into {res.out}{ms}" + (f"; {res.skipped} done before" if res.skipped else ""))
    print(f"blur field: {res.field}")
    for src, why in res.failed:
        print(f"failed: {src}: {why}", file=sys.stderr)
    return 1 if res.failed else 0


def cmd_rank_metrics(args: argparse.Namespace) -> int:
    from .metrics.rank import load_labels, load_pairs, rank_metrics

    pairs = [p for src in args.pairs for p in load_pairs(src, annotations=args.sharp_frames, max_gap_s=args.max_gap)]
    labelled = [x for spec in (args.labels or []) for x in load_labels(spec)]
    metrics = [m.strip() for m in args.metrics.split(",")] if args.metrics else None
    rank_metrics(pairs, args.out, metrics=metrics, n_boot=args.bootstrap, seed=args.seed,
                 cache=None if args.no_cache else "default", progress=not args.quiet, **_executor_kwargs(args),
                 inputs={"pairs": list(args.pairs), "sharp_frames": args.sharp_frames, "max_gap_s": args.max_gap,
                         "labels": list(args.labels or [])},
                 labelled=labelled, timing=not args.no_timing)
    print((Path(args.out) / "ranking.md").read_text())
    print(f"wrote scores.csv, ranking.csv, ranking_by_group.csv, ranking.md, the detector study (detection.csv/.md, "
          f"by_source.csv, by_amount.csv, transfer.csv, policy_transfer.csv, selection_stability.csv, robustness.csv, "
          f"timing.csv), plots, detector.json and "
          f"config.yaml to {args.out}")
    return 0


def cmd_datasets_export(args: argparse.Namespace) -> int:
    from .datasets import open_sequence
    from .datasets.tum import export_tum

    seq = open_sequence(args.name, data_root=args.data_root, fmt=args.fmt)
    if args.max_frames is not None:
        seq = seq.subset(0, args.max_frames)
    out = export_tum(seq, args.out, progress=not args.quiet)
    print(f"exported {len(seq)} frames of {seq.name} ({seq.format}) to {out} in the TUM layout")
    return 0


def cmd_bench_eval(args: argparse.Namespace) -> int:
    from .bench import bench_eval

    print(json.dumps(bench_eval(gt=args.gt, repeats=args.repeats), indent=2))
    return 0


def cmd_bench_raster(args: argparse.Namespace) -> int:
    from .raster.bench import bench_raster

    sizes = tuple(tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(","))
    ns = tuple(int(v) for v in args.n.split(","))
    backends = args.backends.split(",") if args.backends else None
    from .native import describe, kernel_status

    log.info("%s", describe())
    rows = bench_raster(sizes=sizes, ns=ns, backends=backends, repeats=args.repeats)
    out: dict[str, Any] = {"bench": "raster", "native_kernels": kernel_status(), "rows": rows}
    if args.mapping:
        from .raster.bench import bench_mapping

        out["mapping"] = bench_mapping(*sizes[-1], n=ns[min(1, len(ns) - 1)])
    print(json.dumps(out, indent=2))
    if not args.no_write:
        import torch

        from .artifacts import write_artifact

        log.info("wrote %s", write_artifact("raster", out, args.out, torch.get_num_threads()))
    return 0


def cmd_bench_slam(args: argparse.Namespace) -> int:
    from .slam.bench import SUITES, bench_slam, format_table

    suites = tuple(SUITES) if args.suite == "all" else (args.suite,)
    frames: dict[str, int | None] = {}
    if args.kitchen_frames is not None:
        frames["kitchen"] = args.kitchen_frames
    if args.kitchen_fast_frames is not None:
        frames["kitchen-fast"] = args.kitchen_fast_frames
    if args.kitchen_defocus_frames is not None:
        frames["kitchen-defocus"] = args.kitchen_defocus_frames
    if args.demo_frames is not None:
        frames["demo"] = args.demo_frames
    seeds = args.seeds
    rows = tuple(r.strip() for r in args.rows.split(",")) if args.rows else None
    if args.quick:  # a smoke run: one seed, short inputs, three rows, nothing written to reports/
        seeds, rows = 1, rows or ("default", "off", "opencv")
        frames = {"kitchen": frames.get("kitchen", 30), "kitchen-fast": frames.get("kitchen-fast", 12),
                  "kitchen-defocus": frames.get("kitchen-defocus", 30), "demo": frames.get("demo", 30)}
    out_dir = args.out
    report = bench_slam(suites, seeds=seeds, rows=rows, frames=frames, shared_data=args.shared_data, work=args.work,
                        threads=args.threads, out_dir=out_dir, write=not args.quick,
                        progress=None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True)))
    for payload in report.values():
        print(format_table(payload))
        print()
    return 0


def cmd_bench_detectors(args: argparse.Namespace) -> int:
    from .slam.detector_bench import QUICK, bench_detectors, format_markdown

    seeds, top, frames = args.seeds, args.top, args.frames
    if args.quick:  # a smoke run: one seed, the top 2, short input, nothing written unless --out is given
        seeds, top = QUICK["seeds"], min(top, QUICK["top"])
        frames = frames or QUICK["frames"].get(args.suite)
    payload = bench_detectors(args.study, top=top, learned=args.learned, suite=args.suite, seeds=seeds,
                              frames=frames, threshold_policy=args.threshold_policy, shared_data=args.shared_data,
                              work=args.work, threads=args.threads, out_dir=args.out,
                              write=not args.quick or args.out is not None,
                              progress=None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True)))
    print(format_markdown(payload))
    return 0


def cmd_bench_deblur(args: argparse.Namespace) -> int:
    from .slam.deblur_bench import bench_deblur, format_markdown, parse_models, parse_range

    models = parse_models(args.model)
    seeds, kitchen_frames, demo_max = args.seeds, args.kitchen_frames, None
    if args.quick:  # a smoke run: one seed, a few frames, nothing written unless --out is given
        seeds, kitchen_frames, demo_max = 1, kitchen_frames or 12, 6
    payload = bench_deblur(models=models, seeds=seeds, shared_data=args.shared_data, work=args.work,
                           kitchen_frames=kitchen_frames, demo_frames=parse_range(args.demo_frames),
                           demo=not args.no_demo, demo_max_frames=demo_max, gopro=not args.no_gopro,
                           trackers=tuple(t.strip() for t in args.trackers.split(",") if t.strip()),
                           min_blur_px=args.min_blur_px, threads=args.threads,
                           device=args.device, out_dir=args.out,
                           write=not args.no_write and (not args.quick or args.out is not None),
                           progress=None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True)))
    print(format_markdown(payload))
    return 0


def cmd_bench_score(args: argparse.Namespace) -> int:
    from .bench import bench_score

    workers = tuple(int(w) for w in args.workers.split(","))
    metrics = [m.strip() for m in args.metrics.split(",")] if args.metrics else None
    out = bench_score(pairs=args.pairs, images=args.images, workers=workers, executor=args.executor,
                      scheduler=args.scheduler, metrics=metrics, limit=args.limit, progress=not args.quiet)
    print(json.dumps(out, indent=2))
    if not args.no_write:
        from .artifacts import write_artifact

        log.info("wrote %s", write_artifact("score-scaling", out, args.out, threads=1))
    return 0


def cmd_bench_metrics(args: argparse.Namespace) -> int:
    from .bench import bench_metrics

    print(json.dumps(bench_metrics(repeats=args.repeats), indent=2))
    return 0


def cmd_bench_synth(args: argparse.Namespace) -> int:
    from .bench import bench_synth

    print(json.dumps(bench_synth(seq=args.seq, frames=args.frames, subframes=args.subframes, device=args.device,
                                 repeats=args.repeats), indent=2))
    return 0


# ----------------------------------------------------------------------------------------------------------


def cmd_train_detector(args: argparse.Namespace) -> int:
    from .learn.data import TrainData
    from .learn.train import TrainConfig

    data = TrainData(shared=args.shared_data, stride=args.stride, val_fraction=args.val_fraction,
                     demo=not args.no_demo, demo_frames=args.demo_frames, max_pairs=args.max_pairs, seed=args.data_seed,
                     workers=args.workers)
    if args.evaluate_only:
        from .learn.evaluate import evaluate_detector

        out = Path(args.out)
        res = evaluate_detector(args.shared_data, out, out / "heldout-data", model=args.model,
                                workers=args.workers, progress=not args.quiet)
        print((out / "heldout.md").read_text())
        print(f"wrote {out / 'heldout.csv'}, heldout.md, heldout.json ({len(res['rows'])} rows)")
        return 0
    from .learn.detector import train_detector

    cfg = TrainConfig(steps=args.steps, batch=args.batch, crop=args.crop, lr=args.lr, cls_weight=args.cls_weight,
                      min_scale=args.min_scale, val_every=args.val_every, checkpoint_every=args.checkpoint_every, max_minutes=args.max_minutes,
                      seed=args.seed, device=args.device, threads=args.threads)
    res = train_detector(data, cfg, args.out, resume=args.resume, progress=not args.quiet, ship=args.ship,
                         evaluate=args.evaluate)
    v = res["validation"]
    print(f"trained {res['parameters']} parameters for {res['steps']} steps ({res['stopped']}, {res['seconds']:.0f} s) "
          f"on {res['pairs']['train']} pairs; validation AUC {v['auc']:.4f}, pair accuracy {v['pair_accuracy']:.1f} % "
          f"(step {v['step']}); onnxruntime {res['timing']['ms_1_thread']:.2f} ms (1 thread), "
          f"{res['timing']['ms_2_threads']:.2f} ms (2 threads) per 320x240 frame")
    print(f"wrote {res['onnx']} (+ .json, sha256 {res['sha256'][:16]}...), curves.png, data_manifest.json"
          + (f"; shipped to {res['shipped']}" if res.get("shipped") else ""))
    if args.evaluate:
        print((Path(args.out) / "heldout.md").read_text())
    return 0


def cmd_train_deblur(args: argparse.Namespace) -> int:
    from .learn.deblur_data import DeblurData
    from .learn.deblur_train import DeblurTrainConfig, train_deblur

    data = DeblurData(shared=args.shared_data, stride=args.stride, demo=not args.no_demo, demo_stride=args.demo_stride,
                      max_pairs=args.max_pairs, seed=args.data_seed, workers=args.workers)
    cfg = DeblurTrainConfig(target=args.target, steps=args.steps, batch=args.batch, crop=args.crop, lr=args.lr,
                            width=args.width, val_every=args.val_every, checkpoint_every=args.checkpoint_every,
                            max_minutes=args.max_minutes, seed=args.seed, device=args.device, threads=args.threads)
    res = train_deblur(data, cfg, args.out, data_dir=args.data, resume=args.resume, progress=not args.quiet,
                       ship=args.ship, export_only=args.export_only)
    v = res["validation"]
    print(f"target {res['target']}: {res['parameters']} parameters, {res['steps']} steps ({res['stopped']}, "
          f"{res['seconds']:.0f} s) on {res['pairs']['train']} pairs; validation PSNR {v['psnr']:.2f} dB vs the blurred "
          f"input's {v['psnr_input']:.2f} dB (step {v['step']}; vs mid-exposure {v['psnr_mid']:.2f} / "
          f"{v['psnr_input_mid']:.2f} dB); onnxruntime {res['timing']['ms_1_thread']:.0f} ms (1 thread), "
          f"{res['timing']['ms_2_threads']:.0f} ms (2 threads) per 320x240 frame; ONNX vs torch "
          f"{res['onnx_vs_torch']:.1e}")
    print(f"wrote {res['onnx']} (+ .json, sha256 {res['sha256'][:16]}...), curves.png, training.json, "
          f"data_manifest.json" + (f"; shipped to {res['shipped']} (the learned deblurrer's default)"
                                   if res.get("shipped") else ""))
    return 0


def _add_training_options(p, steps: int, batch: int, crop: int, lr: float, item: str, crop_note: str = "") -> None:
    """The options every ``train`` command shares (:class:`blurbench.learn.loop.LoopConfig`'s settings, the data
    seed, the device and ``--resume``); the defaults are the network's (its config dataclass holds the same)."""
    p.add_argument("--steps", type=int, default=steps, help=f"optimiser steps in all (default: {steps})")
    p.add_argument("--max-minutes", type=float, default=None, metavar="M",
                   help="stop training after M minutes of wall time, then export the best weights (default: no limit)")
    p.add_argument("--batch", type=int, default=batch, help=f"{item} per step (default: {batch})")
    p.add_argument("--crop", type=int, default=crop,
                   help=f"square random-crop side in pixels{crop_note} (default: {crop})")
    p.add_argument("--lr", type=float, default=lr, help=f"peak AdamW learning rate (default: {lr:g})")
    p.add_argument("--val-every", type=int, default=250, help="validate every N steps (default: 250)")
    p.add_argument("--checkpoint-every", type=int, default=250, help="write checkpoint.pt every N steps (default: 250)")
    p.add_argument("--seed", type=int, default=0, help="training seed: initial weights and crops (default: 0)")
    p.add_argument("--data-seed", type=int, default=0, help="synthesis seed of the training pairs (default: 0)")
    p.add_argument("--device", default="auto", help="torch device: auto (CUDA when present), cpu, cuda[:N] "
                                                    "(default: auto)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt (same settings and data)")


SHARED_DATA_DEFAULT = str(Path(__file__).resolve().parents[2] / "shared" / "data")
"""``../shared/data`` beside the checkout: the default ``--shared-data`` of the benchmark commands."""


def build_parser() -> argparse.ArgumentParser:
    # only torch-free modules here (config dataclasses, DemoInput): `blurbench --help` must start fast; each command
    # imports what it needs when it runs (tests/test_cli_startup.py)
    from .synth.config import SynthConfig

    p = argparse.ArgumentParser(prog="blurbench", description="Measure, synthesize and handle image blur in dense "
                                "SLAM (Unblur-SLAM toolkit).")
    p.add_argument("--version", action="version", version=f"blurbench {__version__}")
    _add_common(p, top=True)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("synthesize", help="turn a sharp sequence into a physically blurred one with ground truth",
                       description="Average N latent sub-frames per exposure in linear light (exact rendering for the "
                                   "demo scene, depth re-projection for RGB-D + poses, optical flow for plain video), "
                                   "optionally with thin-lens defocus and Poisson-Gaussian noise. Writes a TUM-layout "
                                   "sequence with sharp ground truth, mid-exposure poses and exposure poses, or a pair "
                                   "dataset with --pairs.")
    _add_common(s)
    _add_seq_options(s)
    s.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: out/<seq>-blurry, or out/<seq>-pairs with --pairs)")
    s.add_argument("--resume", action="store_true", help="continue an interrupted run in --out without redoing "
                                                         "finished frames (same options required)")
    s.add_argument("--config", default=None, metavar="FILE", help="YAML or TOML file of options (field names as below)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any option (repeatable; wins over "
                                                                       "--config and flags)")
    _add_dataclass_options(s, SynthConfig, "synthesis options", flag_sections=("sensor",))
    s.set_defaults(func=cmd_synthesize)

    e = sub.add_parser("eval", help="score a trajectory (ATE, RPE) and optionally renderings (PSNR, SSIM, LPIPS)",
                       description="Associate the estimate with the ground truth by timestamp, align it (SE(3), Sim(3) "
                                   "or none; Umeyama), report ATE and RPE in evo's conventions, and optionally score "
                                   "rendered images against ground-truth images. LPIPS needs the `lpips` package with "
                                   "torchvision and the AlexNet weights at $TORCH_HOME/hub/checkpoints/"
                                   "alexnet-owt-7be5be79.pth; without them the column is reported as unavailable.")
    _add_common(e)
    e.add_argument("evo", nargs="*", metavar="FORMAT REF EST",
                   help="evo's positional form (as `evo_ape tum ref.txt est.txt -a -s`): FORMAT tum, kitti or euroc, "
                        "then the reference and the estimate; alignment none unless -a (default: use --est/--gt)")
    e.add_argument("--est", default=None, metavar="FILE", help="estimated trajectory (TUM, KITTI or EuRoC)")
    e.add_argument("--gt", default=None, metavar="FILE", help="ground-truth trajectory (TUM, KITTI or EuRoC)")
    e.add_argument("--align", dest="cfg_alignment", choices=("se3", "sim3", "none"), default=None, nargs="?",
                   const="se3", help="alignment: se3 for RGB-D, sim3 for monocular, none; bare --align: se3 "
                                     "(default: se3; none in the positional form)")
    e.add_argument("-a", dest="evo_align", action="store_true",
                   help="evo's -a: align with SE(3) (the same as --align se3)")
    e.add_argument("-s", "--correct_scale", "--correct-scale", dest="evo_scale", action="store_true",
                   help="evo's -s: with -a, align with Sim(3) (the same as --align sim3)")
    e.add_argument("--max-diff", dest="cfg_max_diff_s", default=None, metavar="S",
                   help="association: maximum timestamp difference in seconds (default: 0.01, as evo)")
    e.add_argument("--offset", dest="cfg_offset_s", default=None, metavar="S",
                   help="time offset added to the estimate, seconds (default: 0)")
    e.add_argument("--n-align", dest="cfg_n_align", default=None, metavar="N",
                   help="align on the first N associated poses only (default: all)")
    e.add_argument("--rpe-delta", dest="cfg_rpe_delta", default=None, metavar="D",
                   help="RPE pair spacing (default: 1)")
    e.add_argument("--rpe-unit", dest="cfg_rpe_unit", choices=("f", "m"), default=None,
                   help="RPE spacing unit: f = frames, m = metres of reference path (default: f)")
    e.add_argument("--est-format", dest="cfg_est_format", choices=("tum", "kitti", "euroc"), default=None,
                   help="estimate file format (default: detected)")
    e.add_argument("--gt-format", dest="cfg_gt_format", choices=("tum", "kitti", "euroc"), default=None,
                   help="ground-truth file format (default: detected)")
    e.add_argument("--strict", dest="cfg_strict", action="store_true", default=None,
                   help="reject non-unit quaternions and repeated timestamps instead of fixing them with a warning")
    e.add_argument("--keyframes", default=None, metavar="FILE",
                   help="keyframe timestamps (first column, seconds): also report the keyframe-only ATE")
    e.add_argument("--renders", default=None, metavar="DIR", help="rendered images to score")
    e.add_argument("--gt-images", default=None, metavar="DIR", help="ground-truth images, matched by file name")
    e.add_argument("--exposure-compensation", dest="cfg_exposure_compensation", action="store_true", default=None,
                   help="fit gt = a*render + b per image and channel before scoring renders (default: off)")
    e.add_argument("--no-plots", dest="cfg_plots", action="store_false", default=None, help="skip the PNG plots")
    e.add_argument("--out", default=None, metavar="DIR",
                   help="write metrics.json, plots and config.yaml here (default: print only)")
    e.add_argument("--config", default=None, metavar="FILE", help="YAML or TOML file of options")
    e.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any option (repeatable)")
    e.set_defaults(func=cmd_eval)

    r = sub.add_parser("report", help="collect results into reports/leaderboard.md and reports/index.html; check "
                                      "them against the committed baseline")
    _add_common(r)
    r.add_argument("results", nargs="*", metavar="DIR", help="folders searched recursively for metrics.json and "
                                                           "ranking.csv")
    r.add_argument("--suite", default=None, metavar="FILE",
                   help="run the jobs of a suite file first (e.g. reports/suite.yaml) and include their results")
    r.add_argument("--work", default="out/report", metavar="DIR", help="where suite jobs write (default: out/report)")
    r.add_argument("--resume", action="store_true",
                   help="with --suite: skip the jobs a previous run into the same --work finished (same options, seed "
                        "and blurbench version: their content key), unless a job they read runs again")
    r.add_argument("--shared-data", default=None, metavar="DIR",
                   help="the shared data folder for {shared} in the suite (default: ../shared/data beside the checkout)")
    r.add_argument("--out", default="reports", metavar="DIR", help="where the leaderboard goes (default: reports)")
    r.add_argument("--baseline", default="reports/baseline.json", metavar="FILE",
                   help="tracked figures with tolerances (default: reports/baseline.json)")
    r.add_argument("--measure-spread", type=int, default=0, metavar="N",
                   help="first rerun the suite's slam jobs with N seeds and write their run-to-run spread to --spread "
                        "(what --update-baseline sets the relative tolerances from)")
    r.add_argument("--spread", default="reports/spread.json", metavar="FILE",
                   help="run-to-run spread per entry and figure (default: reports/spread.json)")
    r.add_argument("--check", action="store_true", help="exit 1 when a tracked figure regresses beyond its tolerance")
    r.add_argument("--update-baseline", action="store_true", help="write the current figures as the new baseline")
    r.add_argument("--print", action="store_true", help="print the Markdown leaderboard")
    _add_executor_options(r, "suite jobs")
    r.set_defaults(func=cmd_report)

    sw = sub.add_parser("sweep", help="a grid of slam / synthesize / eval configurations x sequences x seeds from a "
                                      "YAML spec; resumable, each job in its own folder, summary table and plot",
                        description="Run every job of a sweep spec (kind, sequences, seeds, base, configurations, "
                                    "grid; see blurbench.sweep) into OUT/jobs/<config>-<seq>-s<seed>-<key8>/, skip "
                                    "the jobs a previous run finished (their job.json), retry failed ones, and write "
                                    "OUT/summary.csv, summary.md and summary.png (mean +- std over seeds).")
    _add_common(sw)
    sw.add_argument("spec", metavar="SPEC.yaml", help="the sweep spec (e.g. reports/sweeps/kitchen.yaml)")
    sw.add_argument("--out", required=True, metavar="DIR", help="output folder (rerun with the same DIR to resume)")
    sw.add_argument("--shared-data", default=None, metavar="DIR",
                    help="the folder for {shared} in the spec (default: the spec's shared:, else ../shared/data beside "
                         "the checkout)")
    _add_executor_options(sw, "sweep jobs")
    sw.set_defaults(func=cmd_sweep)

    ml = sub.add_parser("metrics", help="the no-reference metric registry")
    mlsub = ml.add_subparsers(dest="metrics_command", metavar="ACTION", required=True)
    mll = mlsub.add_parser("list", help="every metric: polarity, family, input, backend, available or why not")
    mll.add_argument("--family", default=None, choices=("nr-iqa", "sharpness", "focus", "deep"),
                     help="only this family (default: all)")
    mll.add_argument("--json", action="store_true", help="print JSON (with citations) instead of a table")
    mll.set_defaults(func=cmd_metrics_list)

    wt = sub.add_parser("weights", help="what the optional deep metrics need (pyiqa weights, ONNX models) and where "
                                        "it goes")
    wtsub = wt.add_subparsers(dest="weights_command", metavar="ACTION", required=True)
    wtsub.add_parser("list", help="every deep metric, its backend, where its weights go, ready or why not"
                     ).set_defaults(func=cmd_weights_list)
    wv = wtsub.add_parser("verify", help="build one metric and score a test photograph (exit 1 with the reason if not); "
                                         "`verify learned`: the shipped learned deblurrer's SHA-256 and one "
                                         "deblurred photograph")
    wv.add_argument("name", metavar="METRIC", help="a metric name (see `blurbench metrics list`), or learned (the "
                                                   "shipped deblurrer, blurbench/data/models/deblur_mid.onnx)")
    wv.set_defaults(func=cmd_weights_verify)

    sc = sub.add_parser("score", help="score images, folders or sequences with no-reference metrics into a table")
    _add_common(sc)
    sc.add_argument("inputs", nargs="+", metavar="IMAGE|DIR|SEQ", help="image files, folders of images, or sequences")
    sc.add_argument("--metrics", default=None, metavar="A,B,...",
                    help="comma-separated metric names (default: the whole offline panel, see `metrics list`)")
    sc.add_argument("--out", required=True, metavar="FILE", help="output table: .csv or .parquet (one row an image)")
    _add_executor_options(sc, "images")
    sc.add_argument("--no-cache", action="store_true",
                    help="do not read or write the score cache (default: ~/.cache/blurbench/scores.sqlite)")
    sc.set_defaults(func=cmd_score)

    db = sub.add_parser("deblur", help="apply a registered deblurrer to an image, a folder of images or a sequence "
                                       "(a sequence keeps its layout)",
                        description="Deblur in linear light and write 8-bit sRGB. A sequence keeps its layout: its "
                                    "colour images are replaced, every other file (depth, poses, lists, sharp/) is "
                                    "copied, so `blurbench slam` and `eval` read OUT. Non-blind methods "
                                    "(richardson_lucy, wiener) need a blur field: a synthesize output's recorded "
                                    "exposure (the oracle field: ground-truth poses + depth) or --motion-px/--angle-deg. "
                                    "An unreadable image is reported with its path, the others are written.")
    _add_common(db)
    db.add_argument("inp", nargs="?", metavar="IN", help="an image file, a folder of images, or a sequence (any "
                                                         "layout `blurbench datasets info` reads, or a name)")
    db.add_argument("out", nargs="?", metavar="OUT", help="output image file or folder (refused if it exists and is "
                                                          "not empty, unless --resume or --overwrite)")
    db.add_argument("--method", default="richardson_lucy", metavar="NAME",
                    help="registered deblurrer (learned, richardson_lucy alias rl-tv, wiener, onnx, none; "
                         "--list-methods prints them; default: richardson_lucy)")
    db.add_argument("--model", default=None, metavar="FILE", help="model file for learned / onnx (an .onnx network)")
    db.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="a deblurrer option, e.g. iterations=30 or multiple_of=16 (repeatable; names as in "
                         "`blurbench slam --list-options`, frontend.<method>.*)")
    db.add_argument("--motion-px", type=float, default=None, metavar="L",
                    help="non-blind methods: a uniform linear blur of L pixels over the exposure (wins over the "
                         "oracle field)")
    db.add_argument("--angle-deg", type=float, default=0.0, metavar="A",
                    help="direction of --motion-px in degrees, 0 = along +x, image y down (default: 0)")
    db.add_argument("--samples", type=int, default=None, metavar="S",
                    help="sub-instants of the blur field (default: the synthesis' own from manifest.json, else about "
                         "one per pixel of blur path)")
    db.add_argument("--no-oracle", action="store_true",
                    help="do not use the input's recorded exposure poses (then a non-blind method needs --motion-px)")
    db.add_argument("--format", dest="fmt", default=None, metavar="FMT",
                    help="force a sequence reader instead of detecting the layout (tum, 7scenes, ...)")
    db.add_argument("--device", default="cpu", help="torch device of the torch deblurrers (default: cpu)")
    db.add_argument("--resume", action="store_true",
                    help="finish an interrupted run into OUT (same options): images already written are kept")
    db.add_argument("--overwrite", action="store_true",
                    help="replace an OUT that blurbench deblur wrote before (any other non-empty OUT is refused)")
    db.add_argument("--list-methods", action="store_true", help="print the registered deblurrers and exit")
    _add_executor_options(db, "images")
    db.set_defaults(func=cmd_deblur)

    rk = sub.add_parser("rank-metrics", help="rank metrics by the paper's consistency score on sharp/blurry pairs and "
                                            "write detector.json",
                        description="Ranks the panel by the paper's consistency, computes the detector-user "
                                    "statistics (unpaired AUC, threshold transfer, both threshold policies on "
                                    "held-out sources, detection limit, robustness, time per frame) and writes the "
                                    "detector.json that `blurbench slam` loads: the metric and threshold policy "
                                    "chosen by the documented rule (blurbench.metrics.rank.SELECTION_RULE: the best "
                                    "worst case on held-out sources among metrics not trained on them), with the "
                                    "rule's candidates and its stability under bootstrap resampling.")
    _add_common(rk)
    rk.add_argument("--pairs", required=True, action="append", metavar="DIR|SEQ",
                    help="pair dataset (pairs.csv, or sharp/ + blur/ folders), or a sequence with --sharp-frames; "
                         "repeat to pool several")
    rk.add_argument("--sharp-frames", default=None, metavar="FILE",
                    help="0-based indices of the sequence's sharp frames (one per line; e.g. the I2-SLAM lists)")
    rk.add_argument("--max-gap", type=float, default=0.5,
                    help="with --sharp-frames: pair a frame with a sharp one at most this many seconds away (default: 0.5)")
    rk.add_argument("--metrics", default=None, metavar="A,B,...", help="metrics to rank (default: the offline panel)")
    rk.add_argument("--out", required=True, metavar="DIR", help="output folder")
    rk.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the 95%% CIs (default: 1000)")
    rk.add_argument("--seed", type=int, default=0, help="bootstrap seed (default: 0)")
    _add_executor_options(rk, "images")
    rk.add_argument("--no-cache", action="store_true", help="do not use the score cache")
    rk.add_argument("--labels", action="append", default=None, metavar="LABEL=DIR|CSV",
                    help="unpaired labelled images for the detector statistics (AUC, transfer, ...): sharp=DIR or "
                         "blurry=DIR (every image of the folder), or a CSV with columns image,label[,source,blur_type]; "
                         "repeat to pool several")
    rk.add_argument("--no-timing", action="store_true",
                    help="skip timing every metric per frame at 320x240 and 640x480 (timing.csv)")
    rk.set_defaults(func=cmd_rank_metrics)

    from .slam.inputs import DemoInput

    sl = sub.add_parser("slam", help="blur-aware RGB-D SLAM with a 3D Gaussian map (tracking, routing, mapping, "
                                     "loops) and its evaluation",
                        description="Route every frame (sharp / deblurred / failed) with the blur detector, track "
                                    "sharp and deblurred frames with dense RGB-D odometry, extrapolate failed ones, map "
                                    "keyframes into 3D Gaussians, close loops with a pose graph, and write "
                                    "trajectory.txt, keyframes.txt, map.ply, renders/, frames.csv, runtime.json, "
                                    "config.yaml and (with ground truth) metrics.json. Default input: the embedded "
                                    "demo scene with blur synthesized on the fly.")
    _add_common(sl)
    sl.add_argument("--seq", "--input", dest="seq", default="demo", metavar="NAME|PATH",
                    help="sequence name (demo, fr3_office, ...; see `blurbench datasets list`) or a folder in any "
                         "supported layout (default: demo)")
    sl.add_argument("--format", dest="fmt", default=None, metavar="FMT", help="force a reader (see synthesize --help)")
    sl.add_argument("--data-root", default=None, metavar="DIR",
                    help="where named sequences live (default: $BLURBENCH_DATA, else ~/.cache/blurbench)")
    sl.add_argument("--max-diff", type=float, default=None, metavar="S",
                    help="TUM: maximum colour/depth timestamp difference for association, seconds (default: 0.02)")
    demo_defaults = DemoInput()
    sl.add_argument("--demo-frames", type=int, default=demo_defaults.frames, metavar="N",
                    help="demo: frames along the fr1_desk path (default: all, the whole 23 s path, which revisits "
                         "the desk)")
    sl.add_argument("--demo-fps", type=float, default=demo_defaults.fps, metavar="HZ",
                    help=f"demo: frame rate in Hz (default: {demo_defaults.fps:g})")
    sl.add_argument("--demo-blur", default=demo_defaults.blur, choices=("mixed", "motion", "none"),
                    help="demo: blur synthesized on the fly: mixed (exposure uniform in [0, --demo-exposure-s] per "
                         "frame), motion (every frame exposed --demo-exposure-s) or none (default: mixed)")
    sl.add_argument("--demo-exposure-s", type=float, default=demo_defaults.exposure_s, metavar="S",
                    help=f"demo: the longest exposure in seconds (default: {demo_defaults.exposure_s:.4f})")
    sl.add_argument("--demo-sensor", default=demo_defaults.sensor, choices=("kinect", "none"),
                    help="demo: sensor model (blurbench.synth.sensor): kinect (depth noise, quantisation, range, "
                         "shadows, dropouts, vignetting, gamma response, auto-exposure) or none (ideal) "
                         f"(default: {demo_defaults.sensor})")
    sl.add_argument("--out", default=None, metavar="DIR", help="output folder (default: out/slam-<seq>)")
    sl.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out (same options)")
    from .slam.viewer import VIEWERS

    sl.add_argument("--viewer", default=None, choices=sorted(VIEWERS),
                    help="watch the run: rerun (rerun-sdk, pip install 'blurbench[viewer]'; spawns a viewer window "
                         "when there is a display and neither --rerun-save nor --rerun-connect is given) or none "
                         "(default: rerun when a --rerun-* option is given, else none); the results are the same")
    sl.add_argument("--rerun-save", default=None, metavar="FILE.rrd",
                    help="write a rerun recording of the run (works headless; open it later with `rerun FILE.rrd`)")
    sl.add_argument("--rerun-connect", default=None, metavar="ADDR",
                    help="stream to a running rerun viewer: HOST:PORT (e.g. 127.0.0.1:9876, what `rerun` listens "
                         "on) or a rerun+http://HOST:PORT/relay URL")
    sl.add_argument("--viewer-image-scale", type=float, default=1.0, metavar="S",
                    help="log the input images downscaled by S in (0, 1] (default: 1, the processing size)")
    sl.add_argument("--viewer-map-every", type=int, default=5, metavar="N",
                    help="show the Gaussian map every N keyframes (0: only at the end; default: 5)")
    sl.add_argument("--viewer-map-points", type=int, default=20000, metavar="N",
                    help="at most N Gaussian centres per map update, evenly subsampled (default: 20000)")
    sl.add_argument("--config", default=None, metavar="FILE", help="YAML or TOML file of options; nested sections "
                                                                    "frontend:, tracking:, mapping:, growth:, loop:")
    sl.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override any option, nested ones too (e.g. --set mapping.iterations=60); repeatable; "
                         "--list-options prints every KEY with its type, allowed values, default and help")
    from .slam.config import SlamConfig

    sl.add_argument("--list-options", action=_ListOptionsAction, config_cls=SlamConfig,
                    help="print every option --set and --config accept (frontend.*, tracking.*, mapping.*, growth.*, "
                         "loop.*, the top-level ones and the shortcuts) with type, allowed values, default and help, "
                         "then exit")

    _add_dataclass_options(sl, SlamConfig, "SLAM options")
    sl.set_defaults(func=cmd_slam)

    x = sub.add_parser("export", help="a finished SLAM run in formats other tools read (COLMAP text model, g2o)")
    xsub = x.add_subparsers(dest="export_command", metavar="FORMAT", required=True)
    xc = xsub.add_parser("colmap", help="COLMAP text model: cameras.txt (PINHOLE), images.txt (keyframe poses, "
                                        "world-to-camera), points3D.txt (Gaussian centres and colours), images/",
                         description="Write a SLAM run folder as a COLMAP text model with the keyframes' input images "
                                     "at the processing size, readable by COLMAP, pycolmap and 3DGS trainers.")
    _add_common(xc)
    xc.add_argument("run_dir", metavar="RUN_DIR", help="a finished `blurbench slam` output folder")
    xc.add_argument("out_dir", metavar="OUT_DIR", help="folder to write the model and images/ into")
    xc.add_argument("--layout", choices=("flat", "3dgs"), default="flat",
                    help="flat: the text files in OUT_DIR; 3dgs: under OUT_DIR/sparse/0/ as the reference 3DGS "
                         "trainer expects (default: flat)")
    xc.set_defaults(func=cmd_export_colmap)
    xg = xsub.add_parser("g2o", help="the pose graph as g2o: VERTEX_SE3:QUAT per keyframe, EDGE_SE3:QUAT per "
                                     "odometry and loop edge with its information matrix",
                         description="Write a SLAM run's pose graph (final keyframe poses, odometry and loop edges) "
                                     "as a g2o file; the information matrices are converted to g2o's quaternion "
                                     "rotation error (blurbench.slam.export).")
    _add_common(xg)
    xg.add_argument("run_dir", metavar="RUN_DIR", help="a finished `blurbench slam` output folder")
    xg.add_argument("out", metavar="OUT.g2o", help="the g2o file to write")
    xg.set_defaults(func=cmd_export_g2o)

    d = sub.add_parser("datasets", help="list, inspect, download and verify sequences")
    dsub = d.add_subparsers(dest="datasets_command", metavar="ACTION", required=True)
    dl = dsub.add_parser("list", help="the named sequences and whether they are on disk")
    dl.add_argument("--data-root", default=None, metavar="DIR", help="data root (default: $BLURBENCH_DATA or cache)")
    dl.add_argument("--json", action="store_true", help="print JSON instead of a table")
    dl.set_defaults(func=cmd_datasets_list)
    di = dsub.add_parser("info", help="summary of one sequence (name or path); reads no pixels")
    di.add_argument("name", metavar="NAME|PATH")
    di.add_argument("--data-root", default=None, metavar="DIR", help="data root (default: $BLURBENCH_DATA or cache)")
    di.add_argument("--format", dest="fmt", default=None, help="force a reader")
    di.set_defaults(func=cmd_datasets_info)
    dd = dsub.add_parser("download", help="fetch a named sequence from its official location (resumable, verified, "
                                          "extracted atomically)")
    dd.add_argument("name", metavar="NAME")
    dd.add_argument("--data-root", default=None, metavar="DIR", help="data root (default: $BLURBENCH_DATA or cache)")
    dd.add_argument("--keep-archive", action="store_true", help="keep the downloaded archive after extraction")
    _add_common(dd)
    dd.set_defaults(func=cmd_datasets_download)
    dv = dsub.add_parser("verify", help="check that a named sequence is complete on disk (exit code 1 if not)")
    dv.add_argument("name", metavar="NAME")
    dv.add_argument("--data-root", default=None, metavar="DIR", help="data root (default: $BLURBENCH_DATA or cache)")
    dv.set_defaults(func=cmd_datasets_verify)

    de = dsub.add_parser("export", help="write any sequence in the TUM RGB-D layout (rgb/, depth/, rgb.txt, depth.txt, "
                                        "groundtruth.txt, intrinsics.json) for SLAM systems that read TUM")
    de.add_argument("name", metavar="NAME|PATH")
    de.add_argument("--out", required=True, metavar="DIR", help="output folder (must not exist or be empty)")
    de.add_argument("--data-root", default=None, metavar="DIR", help="data root (default: $BLURBENCH_DATA or cache)")
    de.add_argument("--format", dest="fmt", default=None, help="force a reader")
    de.add_argument("--max-frames", type=int, default=None, help="export only the first N frames (default: all)")
    _add_common(de)
    de.set_defaults(func=cmd_datasets_export)

    b = sub.add_parser("bench", help="benchmarks (print JSON figures)")
    bsub = b.add_subparsers(dest="bench_command", metavar="BENCH", required=True)
    bs = bsub.add_parser("synth", help="blurred frames per second at 640x480 through the re-projection path")
    bs.add_argument("--seq", default=None, metavar="PATH",
                    help="RGB-D sequence with poses (default: ../shared/data/7scenes_redkitchen when present, else the "
                         "demo scene exported at 640x480)")
    bs.add_argument("--frames", type=int, default=24, help="blurred frames to time per run (default: 24)")
    bs.add_argument("--subframes", type=int, default=16, help="sub-frames per blurred frame (default: 16)")
    bs.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    bs.add_argument("--repeats", type=int, default=3, help="timed runs; best and median are reported (default: 3)")
    bs.set_defaults(func=cmd_bench_synth)
    be = bsub.add_parser("eval", help="ATE (association + Sim(3)) on the 36,820-pose fr2_xyz ground truth against a "
                                      "perturbed copy: ours and evo's side by side")
    be.add_argument("--gt", default=None, metavar="FILE",
                    help="ground truth (default: ../shared/data/tum_groundtruth/slucam/fr2_xyz/groundtruth.txt)")
    be.add_argument("--repeats", type=int, default=3, help="timed runs per implementation (default: 3)")
    be.set_defaults(func=cmd_bench_eval)
    br = bsub.add_parser("raster", help="Gaussian rasteriser forward+backward time and peak memory per back-end, "
                                        "side by side (JSON rows; writes reports/bench/raster.json)")
    br.add_argument("--sizes", default="160x120,320x240", help="image sizes WxH, comma-separated (default: "
                                                               "160x120,320x240)")
    br.add_argument("--n", default="5000,20000,50000", help="Gaussian counts, comma-separated (default: 5000,20000,50000)")
    br.add_argument("--backends", default=None, help="back-ends to time (default: every available one)")
    br.add_argument("--repeats", type=int, default=3, help="timed runs; the best is reported (default: 3)")
    br.add_argument("--no-mapping", dest="mapping", action="store_false",
                    help="skip the mapping-iterations/s measurement (render + 0.8 L1 + 0.2 (1-SSIM) + depth L1 + "
                         "backward + Adam, on the largest size with the second N; default: measured)")
    br.add_argument("--out", default=None, metavar="DIR",
                    help="where the artefact raster.json goes (default: reports/bench)")
    br.add_argument("--no-write", action="store_true", help="print only; write no artefact")
    br.set_defaults(func=cmd_bench_raster)
    bsl = bsub.add_parser("slam", help="the SLAM benchmark suites: every configuration on the same frames over "
                                       "several seeds, mean ± spread (writes reports/bench/slam-<suite>.json)",
                          description="Suites: kitchen (semi-synthetic: real 7-Scenes frames with bursts of "
                                      "synthesized blur at 10 Hz), kitchen-fast (the same frames at 3.3 Hz with "
                                      "300 ms bursts: the motion of a camera 9x faster, where blur limits tracking), "
                                      "kitchen-defocus (the same frames at 10 Hz with bursts of lens defocus) "
                                      "and demo (synthetic: the embedded scene along the "
                                      "whole fr1_desk path with the Kinect-like sensor). Rows: default, ablations, "
                                      "the sharp-input control, OpenCV's RGB-D odometry. Finished runs in --work are "
                                      "reused, so an interrupted benchmark resumes.")
    _add_common(bsl)
    bsl.add_argument("--suite", default="all", choices=("all", "kitchen", "kitchen-fast", "kitchen-defocus", "demo"),
                     help="which suite (default: all)")
    bsl.add_argument("--seeds", type=int, default=3, help="seeds per row (default: 3)")
    bsl.add_argument("--rows", default=None, metavar="A,B,...", help="only these rows (default: every row)")
    bsl.add_argument("--shared-data", default=SHARED_DATA_DEFAULT,
                     metavar="DIR", help="folder holding 7scenes_redkitchen/ (default: ../shared/data beside the "
                                         "checkout)")
    bsl.add_argument("--kitchen-frames", type=int, default=None,
                     help="kitchen: output frames (default: 103, real frames 130-439 at stride 3)")
    bsl.add_argument("--kitchen-fast-frames", type=int, default=None,
                     help="kitchen-fast: output frames (default: 35, real frames 130-436 at stride 9)")
    bsl.add_argument("--kitchen-defocus-frames", type=int, default=None,
                     help="kitchen-defocus: output frames (default: 103, real frames 130-439 at stride 3)")
    bsl.add_argument("--demo-frames", type=int, default=None, help="demo: frames (default: the whole path)")
    bsl.add_argument("--work", default="out/bench-slam", metavar="DIR",
                     help="where inputs and runs are kept; finished runs are reused (default: out/bench-slam)")
    bsl.add_argument("--out", default=None, metavar="DIR", help="where the artefacts go (default: reports/bench)")
    bsl.add_argument("--threads", type=int, default=2, help="torch threads per run (default: 2)")
    bsl.add_argument("--quick", action="store_true",
                     help="smoke run: 1 seed, 30 frames, rows default/off/opencv; writes no artefact")
    bsl.set_defaults(func=cmd_bench_slam)
    bdt = bsub.add_parser("detectors", help="the study's top detectors (by consistency) and the learned one routed "
                                            "through blurbench slam: ATE and held-out PSNR per detector, rank "
                                            "correlation with consistency (writes reports/bench/detectors-slam.json)",
                          description="Reads a `blurbench rank-metrics` folder (ranking.csv, scores.csv), writes one "
                                      "detector.json per chosen metric (the top by consistency and the study's own "
                                      "detector; calibrated on the study's pair scores as rank-metrics calibrates "
                                      "its detector, with the study's threshold policy at the metric's own ratio; "
                                      "learned_cnn, when the study did not score "
                                      "it, with its sidecar's validation threshold), runs the suite's default and off "
                                      "rows plus one row per detector on the same frames and seeds (finished runs in "
                                      "--work are reused), and reports Spearman's rho between consistency and each "
                                      "SLAM outcome with its exact permutation p-value.")
    _add_common(bdt)
    bdt.add_argument("--study", required=True, metavar="DIR",
                     help="a `blurbench rank-metrics` output folder (the committed one: reports/study)")
    bdt.add_argument("--top", type=int, default=5, help="the study's top N metrics by consistency (default: 5)")
    bdt.add_argument("--learned", action=argparse.BooleanOptionalAction, default=True,
                     help="also route the shipped learned detector learned_cnn (default: on; --no-learned: off)")
    bdt.add_argument("--suite", default="kitchen-fast", choices=("kitchen", "kitchen-fast", "demo"),
                     help="the bench slam suite the detectors run on (default: kitchen-fast)")
    bdt.add_argument("--seeds", type=int, default=3, help="seeds per detector (default: 3)")
    bdt.add_argument("--frames", type=int, default=None,
                     help="output frames of the suite's input (default: the suite's, e.g. 35 for kitchen-fast)")
    bdt.add_argument("--threshold-policy", default=None, choices=("relative", "fixed"),
                     help="threshold policy of the detector rows (default: the SLAM default, "
                          "frontend.threshold_policy); the row names carry it when given")
    bdt.add_argument("--shared-data", default=SHARED_DATA_DEFAULT,
                     metavar="DIR", help="folder holding 7scenes_redkitchen/ (default: ../shared/data beside the "
                                         "checkout)")
    bdt.add_argument("--work", default="out/bench-slam", metavar="DIR",
                     help="inputs, runs and the detector files (DIR/detectors/); shared with bench slam, finished "
                          "runs are reused (default: out/bench-slam)")
    bdt.add_argument("--out", default=None, metavar="DIR",
                     help="where detectors-slam.json/.md/.png go (default: reports/bench)")
    bdt.add_argument("--threads", type=int, default=2, help="torch threads per run (default: 2)")
    bdt.add_argument("--quick", action="store_true",
                     help="smoke run: 1 seed, the top 2 (+ learned_cnn), 12 kitchen-fast frames; writes no artefact "
                          "unless --out")
    bdt.set_defaults(func=cmd_bench_detectors)
    bdb = bsub.add_parser("deblur", help="deblurrers on held-out blurred frames (PSNR / SSIM / ST-LPIPS, time per "
                                         "frame) and chained odometry on their output (writes reports/bench/deblur.json)",
                          description="(a) Quality against the mid-exposure ground truth on the kitchen suite's "
                                      "blurred frames (7-Scenes 130-439), the GoPro pair(s) and held-out demo frames, "
                                      "for none, wiener, richardson_lucy (given the oracle blur field: ground-truth "
                                      "exposure poses + depth) and each --model; time per 320x240 frame. (b) The "
                                      "3D-consistency experiment: chained RGB-D odometry (default and RGB-weighted "
                                      "tracker, OpenCV) on the blurred kitchen frames vs the same frames deblurred, "
                                      "SE(3) ATE against the mid-exposure poses, mean +- spread over seeds.")
    _add_common(bdb)
    bdb.add_argument("--model", action="append", default=None, metavar="NAME=FILE",
                     help="a deblurring network to benchmark as row NAME (repeatable, e.g. --model mid=A.onnx "
                          "--model random=B.onnx --model nearest=C.onnx; default: the registered learned deblurrer, "
                          "when there is one)")
    bdb.add_argument("--seeds", type=int, default=3, help="synthesis seeds of the kitchen and demo inputs (default: 3)")
    bdb.add_argument("--kitchen-frames", type=int, default=None,
                     help="kitchen: output frames (default: 103, real frames 130-439 at stride 3)")
    bdb.add_argument("--demo-frames", default=None, metavar="A:B",
                     help="demo: the held-out frame range, 30 Hz indices along the whole path, B exclusive "
                          "(default: the last third of the path)")
    bdb.add_argument("--no-demo", action="store_true", help="leave the demo frames out")
    bdb.add_argument("--no-gopro", action="store_true", help="leave the GoPro pair(s) out")
    bdb.add_argument("--trackers", default="default,rgb-weighted,opencv", metavar="A,B,...",
                     help="odometry rows of the consistency experiment: default (the project's tracker), rgb-weighted "
                          "(depth weight 0.05), opencv (cv2.Odometry RGB-D) (default: all three)")
    bdb.add_argument("--min-blur-px", type=float, default=1.0, metavar="PX",
                     help="quality: only frames whose recorded mean blur path at 320x240 is at least PX pixels "
                          "(default: 1)")
    bdb.add_argument("--shared-data", default=SHARED_DATA_DEFAULT,
                     metavar="DIR", help="folder holding 7scenes_redkitchen/ and gopro_pairs/ (default: ../shared/data "
                                         "beside the checkout)")
    bdb.add_argument("--work", default="out/bench-slam", metavar="DIR",
                     help="where the synthesized inputs (shared with bench slam by default) and each method's "
                          "results (DIR/deblur-runs, reused on a rerun) are kept (default: out/bench-slam)")
    bdb.add_argument("--out", default=None, metavar="DIR", help="where deblur.json/.md/.png go (default: reports/bench)")
    bdb.add_argument("--threads", type=int, default=2, help="torch threads (default: 2)")
    bdb.add_argument("--device", default="cpu",
                     help="torch device of the torch deblurrers and the tracker, e.g. cuda (default: cpu)")
    bdb.add_argument("--no-write", action="store_true", help="print only; write no artefact")
    bdb.add_argument("--quick", action="store_true",
                     help="smoke run: 1 seed, 12 kitchen frames, 6 demo frames; writes no artefact unless --out")
    bdb.set_defaults(func=cmd_bench_deblur)
    bm = bsub.add_parser("metrics", help="time per metric and for the whole offline panel on a 640x480 photograph, "
                                         "beside the reference implementations")
    bm.add_argument("--repeats", type=int, default=3, help="timed runs per metric; the best is reported (default: 3)")
    bm.set_defaults(func=cmd_bench_metrics)
    bsc = bsub.add_parser("score", help="images/s of the offline panel with 1 vs 2 (or more) workers on the same "
                                        "images, side by side (writes reports/bench/score-scaling.json)",
                          description="Score the same images (default: the pairs reports/study was made from) with "
                                      "the score cache off, once per worker count, and report images/s per row, "
                                      "the speed-up over the first row and whether every row's scores are equal.")
    _add_common(bsc)
    bsc.add_argument("--workers", default="1,2", metavar="N,M,...",
                     help="worker counts to time, comma-separated (default: 1,2)")
    bsc.add_argument("--executor", default="dask", choices=("local", "processes", "dask"),
                     help="executor of every row (default: dask, a LocalCluster of N single-threaded processes)")
    bsc.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="time an existing dask cluster instead (tcp://HOST:8786)")
    bsc.add_argument("--pairs", action="append", default=None, metavar="DIR",
                     help="pair datasets to score instead of the study's (repeatable)")
    bsc.add_argument("--images", action="append", default=None, metavar="IMAGE|DIR",
                     help="image files or folders to score instead of pairs (repeatable)")
    bsc.add_argument("--metrics", default=None, metavar="A,B,...", help="metrics (default: the offline panel)")
    bsc.add_argument("--limit", type=int, default=None, metavar="N", help="only the first N images (a trial run)")
    bsc.add_argument("--out", default=None, metavar="DIR",
                     help="where the artefact score-scaling.json goes (default: reports/bench)")
    bsc.add_argument("--no-write", action="store_true", help="print only; write no artefact")
    bsc.set_defaults(func=cmd_bench_score)

    tr = sub.add_parser("train", help="train models here from blurbench's own synthesis (the learned blur detector, "
                                      "the learned deblurrer)")
    trsub = tr.add_subparsers(dest="train_command", metavar="MODEL", required=True)
    td = trsub.add_parser("detector", help="train the learned blur detector (a small CNN) on graded pairs from the "
                                           "training sources, export it to ONNX (+ sidecar), optionally ship and judge "
                                           "it on held-out sources",
                          description="Synthesize graded pairs (motion, defocus, mixed; 0.5-16 px; clean, noise, JPEG) "
                                      "from the 7-Scenes frames 0-299 and the demo scene only, train a ~80k-parameter "
                                      "CNN with a pairwise ranking + classification loss on random crops, validate on "
                                      "held-back frames of those sources, and write OUT/detector_cnn.onnx + .json "
                                      "(SHA-256, data manifest, validation figures, onnxruntime timing), curves.png and "
                                      "data_manifest.json. --ship copies the model into the package (learned_cnn); "
                                      "--evaluate judges it on the held-out sources (7-Scenes frames 300-499, GoPro, "
                                      "Levin, real blurry photographs, TUM labels).")
    _add_common(td)
    td.add_argument("--out", default="out/train-detector", metavar="DIR",
                    help="output folder (default: out/train-detector; rerun with --resume to continue)")
    td.add_argument("--shared-data", default=SHARED_DATA_DEFAULT,
                    metavar="DIR", help="folder holding 7scenes_redkitchen/ and the held-out sources (default: "
                                        "../shared/data beside the checkout)")
    _add_training_options(td, steps=3000, batch=16, crop=128, lr=2e-3, item="pairs")
    td.add_argument("--cls-weight", type=float, default=0.5,
                    help="weight of the classification term beside the pairwise ranking term (default: 0.5)")
    td.add_argument("--min-scale", type=float, default=0.5,
                    help="scale augmentation: half of the crops come from a window up to 1/MIN_SCALE times larger, "
                         "shrunk to the crop (1: off; default: 0.5)")
    td.add_argument("--stride", type=int, default=1,
                    help="every N-th 7-Scenes training frame becomes a pair (default: 1: all 300)")
    td.add_argument("--val-fraction", type=float, default=0.15,
                    help="last fraction of each source's frames used for validation only (default: 0.15)")
    td.add_argument("--no-demo", action="store_true", help="leave the demo scene out of the training sources")
    td.add_argument("--demo-frames", type=int, default=300,
                    help="demo frames rendered (every 4th becomes a pair; default: 300)")
    td.add_argument("--max-pairs", type=int, default=None, metavar="N",
                    help="at most N pairs per synthesized set (a small trial run; default: all)")
    td.add_argument("--workers", type=int, default=1, help="synthesis / scoring worker processes (default: 1)")
    td.add_argument("--ship", action="store_true",
                    help="copy the exported model into the package (blurbench/data/models/), registered as learned_cnn")
    td.add_argument("--evaluate", action="store_true",
                    help="after training, judge the model on the held-out sources (OUT/heldout.csv, .md, .json)")
    td.add_argument("--evaluate-only", action="store_true",
                    help="no training: judge --model (default: the shipped learned_cnn) on the held-out sources")
    td.add_argument("--model", default=None, metavar="FILE.onnx",
                    help="with --evaluate-only: the exported model to judge (its sidecar beside it; default: shipped)")
    td.set_defaults(func=cmd_train_detector)

    tdb = trsub.add_parser("deblur", help="train the learned deblurrer (a small NAFNet-style U-Net) on synthesized "
                                          "blurry/sharp pairs from the training frames, export it to ONNX (+ sidecar), "
                                          "optionally ship it as the `learned` deblurrer's default",
                           description="Synthesize graded blurry pairs (blur paths 1-16 px at 320x240, motion and "
                                       "motion+defocus, Poisson-Gaussian noise on the blurred image) from the 7-Scenes "
                                       "frames 0-119 and 440-499 (re-projection sub-frames) and demo frames 0-399 "
                                       "(exact sub-frames) only, train a residual U-Net on random crops against the "
                                       "chosen target, validate on held-back frames of those ranges, and write "
                                       "OUT/deblur_<target>.onnx + .json (SHA-256, data manifest digest, validation "
                                       "PSNR, onnxruntime timing), curves.png, training.json and data_manifest.json. "
                                       "--ship (target mid only) copies the model into the package.")
    _add_common(tdb)
    tdb.add_argument("--out", default="out/train-deblur", metavar="DIR",
                     help="output folder (default: out/train-deblur; rerun with --resume to continue)")
    tdb.add_argument("--target", default="mid", choices=("mid", "random", "nearest"),
                     help="training target: mid (the mid-exposure latent, the paper's constraint), random (a random "
                          "sub-frame of the exposure), nearest (the captured frame nearest to mid-exposure) "
                          "(default: mid)")
    tdb.add_argument("--data", default=None, metavar="DIR",
                     help="folder of the synthesized training sets, built there when missing and reused (share it "
                          "between runs of different --target; default: OUT/data)")
    tdb.add_argument("--shared-data", default=SHARED_DATA_DEFAULT,
                     metavar="DIR", help="folder holding 7scenes_redkitchen/ (default: ../shared/data beside the "
                                         "checkout)")
    _add_training_options(tdb, steps=2000, batch=8, crop=64, lr=1e-3, item="crops",
                          crop_note=", a multiple of 16")
    tdb.add_argument("--width", type=int, default=24, help="the network's channels at its first level (default: 24)")
    tdb.add_argument("--stride", type=int, default=2,
                     help="every N-th 7-Scenes training frame becomes a pair (default: 2)")
    tdb.add_argument("--demo-stride", type=int, default=8,
                     help="every N-th demo training frame becomes a pair (default: 8)")
    tdb.add_argument("--no-demo", action="store_true", help="leave the demo scene out of the training sources")
    tdb.add_argument("--max-pairs", type=int, default=None, metavar="N",
                     help="at most N pairs per synthesized set (a small trial run; default: all)")
    tdb.add_argument("--workers", type=int, default=1, help="synthesis worker processes (default: 1)")
    tdb.add_argument("--export-only", action="store_true",
                     help="no training: export the best weights of OUT/checkpoint.pt again (with --ship: and ship)")
    tdb.add_argument("--ship", action="store_true",
                     help="copy the exported model into the package (blurbench/data/models/deblur_mid.onnx + .json), "
                          "the learned deblurrer's default (target mid only)")
    tdb.set_defaults(func=cmd_train_deblur)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 0
    setup_logging(-1 if getattr(args, "quiet", False) else getattr(args, "verbose", 0))
    try:
        return int(args.func(args) or 0)
    except BlurbenchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as e:  # library validation errors: message only, no traceback
        if getattr(args, "verbose", 0):
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; rerun with --resume to continue where it stopped", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
