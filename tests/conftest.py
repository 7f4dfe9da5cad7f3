"""Shared fixtures.

``shared_data`` is the folder of real reference data (TUM ground truth, association lists, ...) that lives beside
the repository checkout, at ``<checkout>/../shared/data``. Tests that use it are skipped when it is absent.
"""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``Path`` of the shared data folder; skips the test when the folder is not there."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder not available: {SHARED_DATA}")
    return SHARED_DATA


def _shared_file(rel: str) -> Path:
    p = SHARED_DATA / rel
    if not p.exists():
        pytest.skip(f"shared data file not available: {p}")
    return p


@pytest.fixture(scope="session")
def tum_groundtruth_dir(shared_data: Path) -> Path:
    """``shared/data/tum_groundtruth`` (real TUM RGB-D ground-truth trajectories, no images)."""
    return _shared_file("tum_groundtruth")


@pytest.fixture(scope="session")
def tum_associations_dir(shared_data: Path) -> Path:
    """``shared/data/tum_associations`` (real rgb<->depth association lists)."""
    return _shared_file("tum_associations")


def _write_arc_trajectory(path: Path, n: int, noise_m: float, seed: int) -> None:
    """A TUM trajectory of ``n`` poses 50 ms apart along a gentle arc, positions perturbed by N(0, noise_m)."""
    import numpy as np

    from blurbench.geometry import make_T, rotation_exp
    from blurbench.trajectory import write_tum_trajectory

    rng = np.random.default_rng(seed)
    T = np.stack([make_T(rotation_exp(np.array([0.0, 0.01 * k, 0.0])), np.array([0.01 * k, 0.002 * k, 0.0]))
                  for k in range(n)])
    T[:, :3, 3] += rng.normal(0, noise_m, (n, 3))
    write_tum_trajectory(path, np.arange(n) * 0.05, T)


@pytest.fixture()
def write_arc_trajectory():
    """``write(path, n, noise_m, seed)``: a small synthetic TUM trajectory (see :func:`_write_arc_trajectory`)."""
    return _write_arc_trajectory


@pytest.fixture()
def one_torch_thread():
    """Small tensors: one torch thread is several times faster than two on a loaded two-core machine (restored
    afterwards). Use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
