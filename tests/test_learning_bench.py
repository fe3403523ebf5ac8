"""benchmarks/learning.py: the learning-per-CPU-minute harness trains each seed in its own process and reports a
curve whose wall time excludes validation, for the teacher and the supervised bound."""

from __future__ import annotations

import json

import pytest

from distillflow.benchmarks import learning

SMALL = ["train_data=[\"synthetic?split=train&n=4&size=64x96\"]", "model.width=0.25", "model.levels=4"]


@pytest.mark.parametrize("mode, steps", [("teacher", "teacher.steps=4"), ("supervised", "finetune.steps=4")])
def test_each_seed_reports_a_validated_curve_in_training_seconds(tmp_path, mode, steps, capsys):
    sets = [a for o in SMALL + [steps] for a in ("--set", o)]
    assert learning.main([mode, "--name", "t", "--seeds", "0", "1", "--eval-every", "2", "--out", str(tmp_path),
                          *sets]) == 0
    report = json.loads((tmp_path / f"{mode}-t.json").read_text())
    assert [r["seed"] for r in report["runs"]] == [0, 1]
    for run in report["runs"]:
        assert [c["step"] for c in run["curve"]] == [2, 4] and run["steps"] == 4
        assert 0 < run["curve"][0]["train_s"] < run["curve"][1]["train_s"] <= run["wall_s"]
        assert all(c["epe_all"] > 0 for c in run["curve"])
    final = report["final"]["epe_all"]
    assert final["values"] == [r["curve"][-1]["epe_all"] for r in report["runs"]] and final["std"] >= 0
    assert f"| {mode} | t |" in capsys.readouterr().out


def test_a_failing_seed_fails_the_call_and_names_its_folder(tmp_path, capsys):
    assert learning.main(["teacher", "--seeds", "0", "--out", str(tmp_path), "--set", "teacher.steps=-1"]) == 1
    assert "seed 0 failed" in capsys.readouterr().err
