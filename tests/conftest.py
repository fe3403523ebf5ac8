"""Shared fixtures: one torch thread per test process, real data location, one session-scoped Ray."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = Path(os.environ.get("DISTILLFLOW_REAL_DATA", REPO.parent / "shared" / "data" / "real"))


@pytest.fixture(scope="session")
def real_data() -> Path:
    """Root of the small real benchmark copies; skips the test when they are absent."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real benchmark data not found at {REAL_DATA} (set DISTILLFLOW_REAL_DATA to its folder)")
    return REAL_DATA


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray for the whole test session: 2 CPUs, bound to 127.0.0.1, no dashboard."""
    import ray

    from orchestrator.actors import init_ray

    init_ray(address=None, num_cpus=2)  # the project's own local start: loopback only, no dashboard
    yield ray
    ray.shutdown()

