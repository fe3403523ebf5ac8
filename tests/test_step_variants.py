"""benchmarks/step_variants: the demo's teacher step under one change at a time, as ratios to the demo step."""

from __future__ import annotations

import pytest
import torch

from distillflow.benchmarks import step_variants


def test_each_variant_reports_its_step_and_its_ratio_to_the_demo_step():
    report = step_variants.measure(["width0.25"], rounds=2, device=torch.device("cpu"))
    variants = report["variants"]
    assert set(variants) == {"demo", "width0.25"} and report["rounds"] == 2
    assert variants["demo"]["vs_demo"] == 1.0  # the demo step against itself, round by round
    for entry in variants.values():
        assert entry["step_ms"] > 0 and entry["vs_demo"] > 0 and entry["warmup_s"] > 0
    assert report["step"] == {"size": [64, 96], "batch": 4, "width": 0.5, "levels": 4}


def test_an_unknown_variant_is_refused_before_anything_is_built(monkeypatch):
    monkeypatch.setattr(step_variants, "_step", lambda *a, **k: pytest.fail("built a step"))
    with pytest.raises(ValueError, match="unknown variant.*compile-loss"):
        step_variants.measure(["width-big", "channels_last"], rounds=1, device=torch.device("cpu"))
