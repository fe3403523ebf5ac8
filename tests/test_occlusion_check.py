"""benchmarks/occlusion_check: the paper's fw-bw check read on exact flows, on flows with known errors and on a model,
against the synthetic scenes' ground-truth occlusion."""

from __future__ import annotations

import dataclasses

import pytest

from distillflow.benchmarks import occlusion_check
from tests.test_api import _checkpoint

SPLIT = "synthetic?split=test&n=4&size=64x96"


def test_exact_flows_find_the_occlusion_and_errors_of_a_pixel_drown_it(tmp_path):
    report = occlusion_check.measure(dataset=SPLIT, sigmas=(0.25, 2.0), models=[_checkpoint(tmp_path)])
    exact, small, large, model = report["rows"]
    assert report["samples"] == 4 and [r["flows"] for r in report["rows"][:3]] == \
        ["exact", "exact + N(0, 0.25 px)", "exact + N(0, 2 px)"]
    assert exact["epe"] == 0.0 and exact["occ_f1"] > 0.7 and exact["dropped_by_guard"] == 0.0
    assert abs(exact["occluded"] - exact["gt_occluded"]) < 0.1  # the check on exact flows: about the GT's share
    assert exact["occluded"] < small["occluded"] < large["occluded"]
    assert large["occluded"] > 0.8 and large["dropped_by_guard"] == 1.0 and large["occ_f1"] < exact["occ_f1"]
    assert small["epe"] == pytest.approx(0.25 * (3.14159 / 2) ** 0.5, rel=0.1)  # E|N(0, σ²I₂)| = σ√(π/2)
    assert large["occ_f1"] == pytest.approx(large["chance_f1"], abs=0.05)  # 2-px errors: the mask is chance
    assert exact["occ_f1"] > 3 * exact["chance_f1"]
    assert occlusion_check.chance_f1(0.5, 0.1) == pytest.approx(2 * 0.05 / 0.6)
    assert model["flows"].endswith(".pt") and model["epe"] > 0 and 0 <= model["occluded"] <= 1
    table = occlusion_check.markdown(report)
    assert table.count("\n") == 2 + len(report["rows"]) - 1 and "| exact | 0.000 |" in table


def test_a_split_without_occlusion_ground_truth_is_refused_by_name():
    sample = occlusion_check.open_dataset(SPLIT)[0]
    bare = dataclasses.replace(sample, occ=None)
    with pytest.raises(ValueError, match=f"sample {sample.sample_id} .* no flow or occlusion ground truth"):
        occlusion_check.check_row("exact", occlusion_check.exact, [bare])
