"""The leaderboard page (``blurbench report`` -> ``index.html``) opened in a real browser: headless Chromium (Debian's
``chromium`` package, which .ci/run installs) driven by Playwright for Python, never a browser of Playwright's own.

The page is built from a run folder in ``blurbench slam``'s layout (synthetic data) and three ``blurbench eval`` runs
(data of unspecified kind, one without RPE: a missing value), then checked: no console or page errors, its
sections and figures present and decoded, a click on a column header sorts the rows (numbers numerically, missing
values last), the data-kind buttons hide the other kinds' rows; a screenshot ``index.png`` is written beside the
page. Skipped, with the reason, when Playwright or Chromium is absent.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = os.environ.get("BLURBENCH_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]


def _require_browser():
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as e:
        pytest.skip(f"Playwright for Python is not installed ({e}): pip install playwright (no `playwright install`: "
                    f"the test drives the system Chromium at {CHROMIUM})")
    if not (Path(CHROMIUM).is_file() or shutil.which(CHROMIUM)):
        pytest.skip(f"no Chromium at {CHROMIUM}: apt-get install chromium (Debian; .ci/run installs it), or set "
                    "BLURBENCH_CHROMIUM to a Chromium executable")


def _eval_run(root: Path, name: str, noise_m: float, seed: int, extra: list[str]) -> None:
    from blurbench.cli import main
    from blurbench.geometry import se3_exp
    from blurbench.trajectory import write_tum_trajectory

    rng = np.random.default_rng(seed)
    n = 40
    ts = 10.0 + 0.05 * np.arange(n)
    gt = np.stack([se3_exp(np.r_[0.04 * k, 0.1 * np.sin(k / 6), 0.0, 0.0, 0.02 * k, 0.0]) for k in range(n)])
    est = gt.copy()
    est[:, :3, 3] += rng.normal(0.0, noise_m, (n, 3))
    d = root / "inputs" / name
    write_tum_trajectory(d / "gt.txt", ts, gt)
    write_tum_trajectory(d / "est.txt", ts, est)
    assert main(["-q", "eval", "--est", str(d / "est.txt"), "--gt", str(d / "gt.txt"), "--out",
                 str(root / "results" / "eval" / name), *extra]) == 0


def _slam_run_folder(out: Path, n: int = 24) -> None:
    """A run folder in the layout ``blurbench slam`` writes (trajectory.txt, eval/groundtruth.txt, frames.csv with its
    columns, renders_heldout/ + renders_heldout_gt/), evaluated with the library calls the run's own evaluation makes
    (``evaluate``, ``score_heldout``): a real SLAM run takes too long for this test (tests/test_slam_system.py runs
    those)."""
    from blurbench.evaluation.run import EvalConfig, evaluate, write_results
    from blurbench.geometry import se3_exp
    from blurbench.io import write_image
    from blurbench.slam.outputs import FRAMES_CSV_COLUMNS, score_heldout
    from blurbench.trajectory import write_tum_trajectory

    (out / "eval").mkdir(parents=True)
    rng = np.random.default_rng(3)
    ts = 100.0 + 0.1 * np.arange(n)
    gt = np.stack([se3_exp(np.r_[0.03 * k, 0.05 * np.sin(k / 4), 0.01 * k, 0.0, 0.03 * k, 0.0]) for k in range(n)])
    est = gt.copy()
    est[:, :3, 3] += rng.normal(0.0, 0.001, (n, 3)) + np.linspace(0, 0.004, n)[:, None]  # noise and a drift
    write_tum_trajectory(out / "eval" / "groundtruth.txt", ts, gt)
    write_tum_trajectory(out / "trajectory.txt", ts, est)
    res = evaluate(out / "trajectory.txt", out / "eval" / "groundtruth.txt", EvalConfig(alignment="se3",
                                                                                         max_diff_s=0.005))
    y, x = np.mgrid[0:120, 0:160]
    for k in (5, 15):  # held-out views: a smooth scene and a slightly shifted, dimmer "render" of it
        gt_img = np.stack([x / 160, y / 120, 0.5 + 0.5 * np.sin((x + y + 10 * k) / 9)], -1)
        write_image(out / "renders_heldout_gt" / f"{k:06d}.png", (255 * gt_img).astype(np.uint8))
        write_image(out / "renders_heldout" / f"{k:06d}.png", (230 * np.roll(gt_img, 2, axis=1)).astype(np.uint8))
    res["heldout"] = score_heldout(out / "renders_heldout", out / "renders_heldout_gt")
    res["contract"].update(data_kind="synthetic", system="blurbench slam")
    write_results(res, out, plots=False)
    classes = ["sharp"] * n
    classes[7] = classes[8] = "deblurred"
    classes[15] = "failed"
    lines = [",".join(FRAMES_CSV_COLUMNS)]
    for k in range(n):
        row = {"index": k, "timestamp_s": f"{ts[k]:.6f}", "name": f"{ts[k]:.6f}", "class": classes[k],
               "detector_score": {"sharp": 0.85, "deblurred": 0.6, "failed": 0.4}[classes[k]] + 0.01 * np.sin(k),
               "threshold": 0.81, "keyframe": int(k % 6 == 0), "tracked": 1, "track_ok": 1}
        lines.append(",".join(str(row.get(c, "")) for c in FRAMES_CSV_COLUMNS))
    (out / "frames.csv").write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    _require_browser()
    from blurbench.cli import main

    root = tmp_path_factory.mktemp("page")
    _slam_run_folder(root / "results" / "slam" / "demo")
    _eval_run(root, "small", 0.002, 0, [])
    _eval_run(root, "mid", 0.005, 2, [])
    _eval_run(root, "large", 0.010, 1, ["--rpe-delta", "1000"])  # no pose pair 1000 frames apart: RPE missing
    assert main(["-q", "report", str(root / "results"), "--out", str(root / "site")]) == 0
    return root / "site" / "index.html"


def _column(page, table: str, col: int) -> list[str]:
    return page.eval_on_selector_all(f"{table} tbody tr", f"rs => rs.map(r => r.cells[{col}].textContent.trim())")


def test_the_page_in_headless_chromium(site):
    from playwright.sync_api import sync_playwright

    problems: list[str] = []
    with tempfile.TemporaryDirectory() as profile, sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                   args=CHROMIUM_FLAGS, viewport={"width": 1300, "height": 900})
        try:
            page = ctx.new_page()
            page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            page.goto(site.as_uri(), wait_until="load")

            # sections and figures
            heads = page.eval_on_selector_all("h2", "hs => hs.map(h => h.textContent)")
            for want in ("Trajectories — synthetic data (rendered scenes)", "Trajectories — data of unspecified kind",
                         "Renderings — synthetic data (rendered scenes)", "Runs"):
                assert want in heads, (want, heads)
            run = "section.run#run-slam-demo"
            assert page.locator(f"{run} figure.plot img").count() == 3  # top view, detector, ATE per frame
            assert page.locator(f"{run} figure.pair img").count() == 4  # 2 held-out renders beside their ground truth
            assert "1 failed" in page.inner_text(f"{run} p.facts")
            assert "held-out" in page.inner_text(f"{run} p.cap")
            assert page.locator("section.run#run-eval-small figure.plot img").count() == 2  # no frames.csv
            imgs = page.eval_on_selector_all("img", "is => is.map(i => [i.alt, i.complete, i.naturalWidth])")
            assert len(imgs) >= 9 and all(ok and w > 0 for _, ok, w in imgs), imgs

            # sorting: RPE (column 7) of the unspecified table, numbers numerically, the missing one last both ways
            tb = "table[data-section='trajectories'][data-kind='unspecified']"
            assert _column(page, tb, 0) == ["eval/small", "eval/mid", "eval/large"]  # default: best ATE first
            header = page.locator(f"{tb} th[data-col='7']")
            header.click()
            asc = _column(page, tb, 7)
            assert asc[-1] == "—" and [float(x) for x in asc[:2]] == sorted(float(x) for x in asc[:2])
            header.click()
            desc = _column(page, tb, 7)
            assert desc == asc[:2][::-1] + ["—"]  # reversed, the missing value still last
            assert page.get_attribute(f"{tb} th[data-col='7']", "aria-sort") == "descending"
            page.locator(f"{tb} th[data-col='4']").click()  # ATE RMSE, ascending
            ate = [float(x) for x in _column(page, tb, 4)]
            assert ate == sorted(ate) and _column(page, tb, 0) == ["eval/small", "eval/mid", "eval/large"]
            page.locator(f"{tb} th[data-col='4']").click()  # descending
            assert _column(page, tb, 0) == ["eval/large", "eval/mid", "eval/small"]
            page.locator(f"{tb} th[data-col='0']").click()  # text, ascending
            assert _column(page, tb, 0) == ["eval/large", "eval/mid", "eval/small"]
            page.locator(f"{tb} th[data-col='3']").click()  # poses: equal everywhere, the order before is kept
            assert _column(page, tb, 0) == ["eval/large", "eval/mid", "eval/small"]

            # the data-kind filter hides the other kinds' rows and run views
            page.click("nav button[data-filter='synthetic']")
            assert page.locator(f"{tb} tbody tr").first.is_hidden()
            assert page.locator("table[data-kind='synthetic'] tbody tr").first.is_visible()
            assert page.locator("section.run#run-eval-small").is_hidden() and page.locator(run).is_visible()
            page.click("nav button[data-filter='unspecified']")
            assert page.locator(f"{tb} tbody tr").first.is_visible() and page.locator(run).is_hidden()
            page.click("nav button[data-filter='all']")
            assert page.locator(f"{tb} tbody tr").first.is_visible() and page.locator(run).is_visible()

            shot = site.with_name("index.png")
            page.screenshot(path=str(shot), full_page=True)
        finally:
            ctx.close()
    assert not problems, problems
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000
    print(f"screenshot: {shot}")
