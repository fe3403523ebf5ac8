"""The markers that cannot drift (tests/conftest.py): ``ray`` from the fixture a test uses, ``slow`` from its
measured duration (tests/durations.json, tests/measure_durations.py)."""

from __future__ import annotations

import json

import pytest

from tests import conftest, measure_durations

REPORT = """\
============================= slowest durations ==============================
31.20s setup    tests/test_x.py::test_first
2.50s call     tests/test_x.py::test_first
0.01s teardown tests/test_x.py::test_first
0.40s call     tests/test_x.py::test_case[a-b c]
(2 durations < 0.005s hidden.  Use -vv to show these durations.)
"""


def test_the_durations_report_is_summed_per_test_with_its_setup_kept():
    data = measure_durations.parse(REPORT)
    assert data["tests"] == {"tests/test_x.py::test_first": 33.71, "tests/test_x.py::test_case[a-b c]": 0.4}
    assert data["setup"] == {"tests/test_x.py::test_first": 31.2}


def test_every_collected_test_carries_the_markers_its_fixtures_and_durations_give(request):
    items = request.session.items
    assert items, "no collected tests to check"
    measured = conftest.measured_durations()
    for item in items:
        marks = {m.name for m in item.iter_markers()}
        if "ray_session" in item.fixturenames:
            assert "ray" in marks, item.nodeid
        if measured["tests"].get(item.nodeid, 0.0) >= conftest.SLOW_S:
            assert "slow" in marks, item.nodeid
        if conftest.SLOW_SESSION_FIXTURES & set(item.fixturenames):
            # (`ray` as well where the fixture runs on the session Ray, as the reference pipeline does: above)
            assert "slow" in marks, item.nodeid


def test_the_committed_durations_file_reads(tmp_path, monkeypatch):
    data = json.loads(conftest.DURATIONS.read_text(encoding="utf-8"))
    assert set(data["tests"]) >= set(data["setup"]) and all(s >= 0 for s in data["tests"].values())
    monkeypatch.setattr(conftest, "DURATIONS", tmp_path / "absent.json")
    assert conftest.measured_durations() == {"tests": {}, "setup": {}}


@pytest.mark.parametrize("value, required", [("", False), ("0", False), ("1", True)])
def test_the_real_data_requirement_is_read_from_the_environment(value, required, monkeypatch):
    monkeypatch.setenv("DISTILLFLOW_REQUIRE_REAL_DATA", value)
    assert conftest.real_data_required() is required
