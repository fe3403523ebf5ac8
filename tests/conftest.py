"""Shared fixtures: one torch thread per test process, real data location, one session-scoped Ray, and a local
S3 server (moto) for run directories on an object store; and the markers that cannot drift: ``ray`` on every test
that uses the session Ray, ``slow`` on every test measured (tests/durations.json) to take SLOW_S or more and on
every test using the reference pipeline (``reference_run``, tests/reference_run.py)."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from tests.measure_durations import SLOW_S
from tests.ray_helpers import PYTHON, short_temp_dir, subprocess_env

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# Ray Train's controller looks at its workers every 2 s by default: a data-parallel stage that ends is then noticed
# up to 2 s late, and its start takes a few such looks. The tests run dozens of seconds-long stages, so they look
# every 0.5 s (two DDP tests: 124 s → 83 s on 2 cores); a real stage runs for hours and keeps Ray's default.
os.environ.setdefault("RAY_TRAIN_HEALTH_CHECK_INTERVAL_S", "0.5")
# The suite's Ray declares GPUs that do not exist (ray.init(num_gpus=N) on CPU machines): a stage given one may
# then train on the CPU under device auto (orchestrator.actors.CPU_FOR_DECLARED_GPUS); a real run refuses it.
# tests/test_gpu_refusal.py checks the refusal with the variable unset.
os.environ.setdefault("DISTILLFLOW_CPU_FOR_DECLARED_GPUS", "1")
from distillflow import tasks  # noqa: E402,F401  (sets MKL_CBWR before MKL's first call: equal bits across processes)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# S3 in the tests is a local moto server, never AWS: fake credentials and its endpoint are set before anything
# (Ray's workers included, which inherit this environment) talks to S3. The server starts only when a selected
# test needs it, before the first test runs.
# Chosen once per test process: a second import of this file (``from tests import conftest`` in a test module, beside
# pytest's own ``conftest``) must not move the endpoint away from the server already started. Each pytest-xdist
# worker runs a server of its own, on a port of its own (a variable per worker: they inherit the controller's).
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
S3_PORT = int(os.environ.setdefault(f"DISTILLFLOW_TEST_S3_PORT_{_WORKER.upper()}" if _WORKER else
                                    "DISTILLFLOW_TEST_S3_PORT", str(_free_port())))
os.environ.update(AWS_ENDPOINT_URL=f"http://127.0.0.1:{S3_PORT}", AWS_ACCESS_KEY_ID="testing",
                  AWS_SECRET_ACCESS_KEY="testing", AWS_DEFAULT_REGION="us-east-1", AWS_REGION="us-east-1",
                  AWS_EC2_METADATA_DISABLED="true", AWS_CONFIG_FILE=os.devnull,
                  AWS_SHARED_CREDENTIALS_FILE=os.devnull)

import torch  # noqa: E402

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = Path(os.environ.get("DISTILLFLOW_REAL_DATA", REPO.parent / "shared" / "data" / "real"))


def real_data_required() -> bool:
    """DISTILLFLOW_REQUIRE_REAL_DATA=1, where the real data must be present (a CI that provides them): their absence
    fails the tests that need them instead of skipping them."""
    return os.environ.get("DISTILLFLOW_REQUIRE_REAL_DATA", "") not in ("", "0")


@pytest.fixture(scope="session")
def real_data() -> Path:
    """Root of the small real benchmark copies; skips the test when they are absent (fails it under
    DISTILLFLOW_REQUIRE_REAL_DATA=1)."""
    if not REAL_DATA.is_dir():
        why = f"real benchmark data not found at {REAL_DATA} (set DISTILLFLOW_REAL_DATA to its folder)"
        if real_data_required():
            pytest.fail(f"{why}; DISTILLFLOW_REQUIRE_REAL_DATA is set, so the tests that read them fail")
        pytest.skip(why)
    return REAL_DATA


# ---------------------------------------------------------------------------------------------------------------
# Markers from what a test uses and how long it was measured to take

#: the measured seconds of every test (setup + call + teardown), written by tests/measure_durations.py; a test
#: measured at SLOW_S or more is ``slow``
DURATIONS = Path(__file__).with_name("durations.json")


def measured_durations() -> dict:
    """tests/durations.json: {"tests": {node id: seconds}, "setup": {node id: seconds of its setup}} (empty when
    the file is missing)."""
    if not DURATIONS.is_file():
        return {"tests": {}, "setup": {}}
    data = json.loads(DURATIONS.read_text(encoding="utf-8"))
    return {"tests": data.get("tests", {}), "setup": data.get("setup", {})}


#: session fixtures that take SLOW_S or more to set up (the reference pipeline: ~40 s on 2 cores; the simulated
#: cluster: ~3 min): every test using one runs in the slow part, so that only one part of README's test command pays
#: it
SLOW_SESSION_FIXTURES = {"reference_run", "simulated_cluster"}


def _shared_fixtures(item: pytest.Item) -> set[tuple[str, str]]:
    """(fixture name, where it is defined) of the class-, module- or package-scoped fixtures ``item`` uses (a
    session fixture is paid once whichever test comes first)."""
    info = getattr(item, "_fixtureinfo", None)  # only test functions have fixtures
    if info is None:
        return set()
    return {(name, fixturedef.baseid) for name, defs in info.name2fixturedefs.items() for fixturedef in defs
            if fixturedef.scope in ("class", "module", "package")}


@pytest.hookimpl(tryfirst=True)  # before pytest's own hook deselects by -m
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """``ray`` on every test that uses ``ray_session``; ``slow`` on every test measured at SLOW_S or more, on every
    test that shares a module fixture whose setup was measured that long (deselecting the first test of a module
    would hand its fixture's cost to the next one), and on every test using a SLOW_SESSION_FIXTURES fixture."""
    measured = measured_durations()
    heavy = set()
    for item in items:
        if measured["setup"].get(item.nodeid, 0.0) >= SLOW_S:
            heavy |= _shared_fixtures(item)
    for item in items:
        if "ray_session" in item.fixturenames:
            item.add_marker(pytest.mark.ray)
        if (measured["tests"].get(item.nodeid, 0.0) >= SLOW_S or _shared_fixtures(item) & heavy
                or SLOW_SESSION_FIXTURES & set(item.fixturenames)):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray for the whole test session: 2 CPUs, bound to 127.0.0.1, no dashboard."""
    import ray

    from distillflow.orchestrator.actors import init_ray

    init_ray(address=None, num_cpus=2)  # the project's own local start: loopback only, no dashboard
    yield ray
    ray.shutdown()


def built_once(tmp_path_factory: pytest.TempPathFactory, name: str, build) -> Path:
    """The folder ``name`` that ``build(folder)`` fills once per pytest run: in one process, or, under pytest-xdist,
    in the first worker that asks (the others wait on a lock, then read what it built; a build that failed is tried
    again by the next). What is built there is only read afterwards."""
    if _WORKER is None:
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    shared = tmp_path_factory.getbasetemp().parent  # one per pytest run, shared by its workers
    folder, done = shared / name, shared / f"{name}.done"
    with open(shared / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            build(folder)
            done.write_text(_WORKER)
    return folder


@pytest.fixture(scope="session")
def reference_run(ray_session, tmp_path_factory):
    """The suite's one uninterrupted reference pipeline (tests/reference_run.py), run once per pytest run (once for
    all xdist workers): its folder (``.root``) and config (``.cfg``). Tests read it or copy it; none writes into it."""
    from tests.reference_run import reference_config, run_reference

    folder = built_once(tmp_path_factory, "reference", lambda f: run_reference(f / "run"))
    return SimpleNamespace(root=folder / "run", cfg=reference_config())


def _simulate_cluster(folder: Path) -> None:
    """tests/test_cluster_sim.py as a script into ``folder`` (found.json, the run folders), in its own process and
    Ray temp dir."""
    proc = subprocess.run([PYTHON, "-m", "tests.test_cluster_sim", str(folder)], cwd=REPO,
                          env=subprocess_env(RAY_TMPDIR=short_temp_dir("dfc")), capture_output=True, text=True,
                          timeout=540)
    assert proc.returncode == 0, proc.stderr[-4000:]


@pytest.fixture(scope="session")
def simulated_cluster(tmp_path_factory):
    """The findings of one simulated multi-node GPU cluster (tests/test_cluster_sim.py), once per pytest run: its
    found.json, with ``root`` the folder of the runs it left (``run``: the data-parallel reference)."""
    folder = built_once(tmp_path_factory, "cluster", _simulate_cluster)
    return dict(json.loads((folder / "found.json").read_text()), root=folder)


#: the moto server of this test session (started before the first test, see pytest_collection_finish)
_S3_SERVER: dict = {}


def _start_s3_server() -> None:
    """Start moto on S3_PORT and wait until it, and not another process, answers there."""
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(S3_PORT)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _S3_SERVER["proc"] = proc
    deadline = time.time() + 30
    while True:
        try:
            socket.create_connection(("127.0.0.1", S3_PORT), timeout=1).close()
            if proc.poll() is None:
                return
        except OSError:
            pass
        if time.time() > deadline or proc.poll() is not None:
            _S3_SERVER["error"] = (f"the moto S3 server did not start on port {S3_PORT} (exit code {proc.poll()}: "
                                   f"the port may have been taken by another process)")
            return
        time.sleep(0.2)


def pytest_collection_finish(session: pytest.Session) -> None:
    """The moto server starts before the first test when a selected test needs it: its port, chosen when this file
    was imported, is then still free (started at the first S3 test, another process of the session, a Ray
    worker, could have taken it meanwhile)."""
    if any("s3_server" in getattr(item, "fixturenames", ()) for item in session.items):
        try:
            import moto.server  # noqa: F401  (only whether the test dependency is there)
        except ImportError:
            return
        _start_s3_server()


def pytest_sessionfinish(session: pytest.Session) -> None:
    """Stop the moto server of this session."""
    proc = _S3_SERVER.pop("proc", None)
    if proc is not None:
        proc.kill()
        proc.wait(timeout=30)


@pytest.fixture(scope="session")
def s3_server():
    """A moto S3 server on 127.0.0.1 at AWS_ENDPOINT_URL; yields a function that creates an empty bucket."""
    pytest.importorskip("moto", reason="moto[server] (a test dependency: pip install -e '.[test]') is missing")
    import pyarrow.fs as pafs

    if "proc" not in _S3_SERVER:
        _start_s3_server()
    if "error" in _S3_SERVER:
        pytest.fail(_S3_SERVER["error"])

    def make_bucket(name: str) -> str:
        s3 = pafs.S3FileSystem(endpoint_override=os.environ["AWS_ENDPOINT_URL"], allow_bucket_creation=True)
        s3.create_dir(name)
        return name

    yield make_bucket
