"""`distillflow bench`: FLOP counting against analytic counts, the timing/ratio helpers, and one --quick run whose
JSON must hold every benchmark with finite values, exact cost volume, the shard round trip within its grid and the
scale section."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from distillflow import benchmarks as bm

REPO = Path(__file__).resolve().parents[1]

#: every measure each section must report (the targeted ones are {"value", "target", "meets_target"} records)
EXPECTED = {
    "train_step": ["peak_matmul_gflops", "peak_conv2d_gflops", "peak_gflops", "fraction_of_peak", "step_ms_fp32",
                   "step_ms_bf16", "bf16_vs_fp32", "bf16_loss_rel_diff", "demo_step_ms_levels6", "demo_step_ms_levels4",
                   "levels4_vs_6"],
    "inference": [],
    "cost_volume": ["fast_ms", "loop_ms", "speedup", "speedup_fwd_bwd", "max_abs_diff", "grad_max_abs_diff"],
    "labeling": ["pairs_per_s", "label_shard_s", "pure_model_s", "load_members_s", "overhead_vs_inference",
                 "overhead_at_label_size", "checkpoint_loads_per_member", "shards_labelled",
                 "overhead_label_s_per_pair", "overhead_pure_s_per_pair", "overhead_first_shard", "bytes_per_pair", "payload_bytes_per_pixel", "bytes_per_pixel",
                 "payload_bytes_per_pixel_random_members", "flow_roundtrip_max_error", "spread_roundtrip_max_error",
                 "shard_vs_direct_max_abs_diff"],
    "driver": ["plan_s_per_1000_pairs", "plan_cached_s_per_1000_pairs", "plan_by_decoding_s_per_1000_pairs",
               "rerun_s", "rerun_full_check_s", "rerun_pairs", "rerun_shards"],
    "ray": ["sequential_s", "ray_s", "processes_s", "parallel_speedup", "overhead_vs_processes", "ray_init_s"],
    "student_input": ["wall_s", "data_wait_s", "wait_fraction", "wait_fraction_64x96", "samples_per_s_per_core",
                      "samples_per_s_per_core_demo", "samples_per_s_per_core_64x96", "first_batch_s",
                      "step_ms_kept", "step_ms_precropped", "step_ms_streamed", "step_vs_precropped",
                      "step_vs_precropped_streamed", "samples_per_s_1_worker", "samples_per_s_2_workers",
                      "worker_scaling", "decodes_per_shard_per_epoch", "reads_per_shard_per_epoch_2_workers"],
    "teacher_input": ["wall_s", "data_wait_s", "wait_fraction", "first_batch_s", "step_ms"],
    "ddp": ["one_worker_step_s", "two_worker_step_s", "step_ratio", "scaling_efficiency"],
    "scale": ["label_s_per_pair_1x", "label_s_per_pair_10x", "label_s_per_pair_ratio", "student_step_ms_1x",
              "student_step_ms_10x", "student_step_ratio", "reader_rss_growth_mb_10x", "decoded_data_mb_10x",
              "reader_rss_growth_vs_data"],
}
#: measures that are differences of times, so legitimately negative on a noisy machine (but > -1)
SIGNED = {"overhead_vs_inference", "overhead_at_label_size", "overhead_first_shard", "plan_decodes", "overhead_vs_processes", "max_abs_diff",
          "grad_max_abs_diff", "flow_roundtrip_max_error", "spread_roundtrip_max_error", "shard_vs_direct_max_abs_diff",
          "data_wait_s", "wait_fraction", "wait_fraction_64x96", "first_batch_s", "reader_rss_growth_mb_1x",
          "reader_rss_growth_mb_10x", "reader_rss_growth_vs_data", "bf16_loss_rel_diff"}


def analytic_conv_flops(b, c_in, c_out, h, w, k, stride, pad, groups=1):
    """Independent count: every output element is a dot product of length c_in/groups·k² (a mul and an add each)."""
    ho = (h + 2 * pad - k) // stride + 1
    wo = (w + 2 * pad - k) // stride + 1
    return 2 * (b * c_out * ho * wo) * (c_in // groups) * k * k


# ---------------------------------------------------------------------------------------------------------------
# FLOP counting

@pytest.mark.parametrize("groups", [1, 2])
def test_conv_flops_forward_and_backward_match_analytic(groups):
    conv = torch.nn.Conv2d(4, 6, kernel_size=3, stride=2, padding=1, groups=groups)
    x = torch.randn(2, 4, 17, 23, requires_grad=True)
    fwd = analytic_conv_flops(2, 4, 6, 17, 23, 3, 2, 1, groups)
    assert bm.conv2d_flops(batch=2, in_channels=4, out_channels=6, out_hw=(9, 12), kernel=(3, 3),
                           groups=groups) == fwd
    with torch.no_grad():
        assert bm.count_flops(lambda: conv(x)) == fwd
    # backward: the input gradient and the weight gradient cost one forward each
    assert bm.count_flops(lambda: conv(x).sum().backward()) == 3 * fwd
    # an input that needs no gradient (the images): only the weight gradient
    assert bm.count_flops(lambda: conv(x.detach()).sum().backward()) == 2 * fwd


def test_transposed_conv_flops_match_analytic():
    up = torch.nn.ConvTranspose2d(3, 5, kernel_size=4, stride=2, padding=1)
    x = torch.randn(2, 3, 6, 7, requires_grad=True)
    fwd = 2 * (2 * 3 * 6 * 7) * 5 * 4 * 4  # every input element scatters a 5×4×4 slab: a mul and an add each
    assert bm.count_flops(lambda: up(x).sum().backward()) == 3 * fwd


def test_matmul_and_inplace_batched_matmul_flops():
    a, b = torch.randn(5, 7), torch.randn(7, 3)
    assert bm.count_flops(lambda: a @ b) == bm.matmul_flops(5, 7, 3) == 2 * 5 * 7 * 3
    acc, x, y = torch.zeros(4, 5, 3), torch.randn(4, 5, 7), torch.randn(4, 7, 3)
    assert bm.count_flops(lambda: acc.baddbmm_(x, y)) == 2 * 4 * 5 * 7 * 3  # the cost volume's backward


def test_model_flops_count_on_the_meta_device_and_backward_doubles_the_forward():
    """IRR-PWC counted on the meta device (warp's autocast check used to raise there): the forward grows with the
    pixels and the batch, and forward + backward is about 3 × the forward (each conv's two gradients)."""
    from distillflow.benchmarks.flops import model_flops

    small = model_flops(width=0.25, size=(64, 96), batch=1)
    assert small > 0
    assert model_flops(width=0.25, size=(64, 96), batch=2) == pytest.approx(2 * small, rel=1e-3)
    assert model_flops(width=0.25, size=(128, 192), batch=1) > 2 * small  # 4 × the pixels (coarse levels vary)
    assert 2.5 < model_flops(width=0.25, size=(64, 96), batch=1, backward=True) / small < 3.5
    with pytest.raises(ValueError, match="batch"):
        model_flops(size=(64, 96), batch=0)


def test_conv_flops_rejects_bad_groups():
    with pytest.raises(ValueError, match="groups"):
        bm.conv2d_flops(batch=1, in_channels=3, out_channels=4, out_hw=(2, 2), kernel=(3, 3), groups=2)


# ---------------------------------------------------------------------------------------------------------------
# the labelling speed-ups: members built on the meta device, and reused across shards

@pytest.mark.parametrize("arch", ["irr_pwc", "pwc"])
def test_fast_member_load_equals_load_flow_model_and_reuse_still_verifies(tmp_path, arch):
    from distillflow.tasks.errors import CheckpointError
    from distillflow.tasks.infer import load_flow_model
    from distillflow.tasks.labels.pseudo_label import forget_reused_members, load_members

    cpu = torch.device("cpu")
    paths = bm.make_checkpoints(tmp_path, teachers=1, members_per_teacher=2, width=0.25, arch=arch)
    x1, x2 = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    fast = load_members(paths, device=cpu)
    with torch.no_grad():
        for (model, extra), path in zip(fast, paths):
            reference, _ = load_flow_model(path, device=cpu)
            assert not model.training and extra["arch"] == arch
            assert all(torch.equal(a, b) for a, b in zip(model(x1, x2), reference(x1, x2)))
    try:
        first = load_members(paths, device=cpu, reuse=True)
        assert [m for m, _ in load_members(paths, device=cpu, reuse=True)] == [m for m, _ in first]
        data = bytearray(Path(paths[1]).read_bytes())
        data[len(data) // 2] ^= 0xFF
        Path(paths[1]).write_bytes(bytes(data))
        with pytest.raises(CheckpointError, match="corrupt"):
            load_members(paths, device=cpu, reuse=True)  # a damaged file is caught even when reused
    finally:
        forget_reused_members()


# ---------------------------------------------------------------------------------------------------------------
# timing and ratio helpers

def test_interleave_alternates_order_and_drops_warmup():
    calls = []
    cases = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    times = bm.interleave(cases, repeats=3, device=torch.device("cpu"), warmup=1)
    assert calls == ["a", "b", "b", "a", "a", "b", "b", "a"]
    assert {k: len(v) for k, v in times.items()} == {"a": 3, "b": 3}
    assert all(t >= 0 for v in times.values() for t in v)
    with pytest.raises(ValueError, match="repeats"):
        bm.interleave(cases, repeats=0, device=torch.device("cpu"))


def test_paired_ratio_is_median_of_round_ratios():
    assert bm.paired_ratio([2.0, 9.0, 4.0], [1.0, 3.0, 1.0]) == 3.0  # ratios 2, 3, 4
    with pytest.raises(ValueError, match="equally long"):
        bm.paired_ratio([1.0], [1.0, 2.0])


def test_check_target_and_summary():
    assert bm.check_target(2.5, ">=", 2.0) == {"value": 2.5, "target": ">= 2", "meets_target": True}
    assert not bm.check_target(0.2, "<=", 0.1)["meets_target"]
    assert not bm.check_target(math.nan, "<=", 0.1)["meets_target"]
    out = bm.attach_targets("cost_volume", {"speedup": 1.5, "max_abs_diff": 0.0, "fast_ms": 3.0})
    assert out["fast_ms"] == 3.0 and out["speedup"]["meets_target"] is False
    assert bm.target_summary({"cost_volume": out}) == {"all_met": False, "met": ["cost_volume.max_abs_diff"],
                                                        "missed": ["cost_volume.speedup"]}


# ---------------------------------------------------------------------------------------------------------------
# one --quick run of the whole command

@pytest.fixture(scope="module")
def quick_report():
    env = dict(os.environ, OMP_NUM_THREADS="1", RAY_USAGE_STATS_ENABLED="0")
    env.pop("RAY_ADDRESS", None)
    # -X faulthandler: a crash in native code leaves the Python stack of every thread at the end of stderr
    proc = subprocess.run([sys.executable, "-X", "faulthandler", "-m", "distillflow", "bench", "--json", "--quick"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-6000:]
    return json.loads(proc.stdout)  # exactly one JSON object on stdout: progress and Ray logs went to stderr


def _value(entry):
    return entry["value"] if isinstance(entry, dict) else entry


@pytest.mark.slow
def test_quick_bench_reports_every_benchmark(quick_report):
    r = quick_report
    assert r["quick"] is True and r["device_type"] in ("cpu", "cuda")
    assert r["device"] and r["torch"] == str(torch.__version__) and r["threads"] >= 1
    assert list(r["benchmarks"]) == list(bm.SECTIONS)
    for section, keys in EXPECTED.items():
        results = r["benchmarks"][section]
        assert set(keys) <= set(results), (section, sorted(set(keys) - set(results)))
        for measure, entry in results.items():
            value = _value(entry)
            if isinstance(value, str) or isinstance(value, list):
                continue
            assert math.isfinite(value), (section, measure, value)
            if measure in SIGNED:
                assert value > -1, (section, measure, value)
            else:
                assert value > 0, (section, measure, value)
    inference = r["benchmarks"]["inference"]
    for method in ("model", "dis", "farneback"):
        assert sum(k.startswith(f"{method}_ms_") for k in inference) == 2
    train = r["benchmarks"]["train_step"]
    assert sum(k.startswith("samples_per_s_") for k in train) == 2
    assert train["peak_gflops"] == max(train["peak_matmul_gflops"], train["peak_conv2d_gflops"])


@pytest.mark.slow
def test_quick_bench_exactness_and_targets(quick_report):
    b = quick_report["benchmarks"]
    assert b["cost_volume"]["max_abs_diff"]["value"] <= 1e-4
    assert b["cost_volume"]["grad_max_abs_diff"] <= 1e-4
    # formats 2 and 3: flows on the 1/64 px grid, so within 1/128 px of the float labels
    assert 0 <= b["labeling"]["flow_roundtrip_max_error"]["value"] <= 1 / 128
    assert 0 <= b["labeling"]["spread_roundtrip_max_error"] <= 1 / 32
    assert b["labeling"]["shard_vs_direct_max_abs_diff"] <= 1 / 128
    assert b["labeling"]["payload_bytes_per_pixel"]["value"] < b["labeling"]["bytes_per_pixel"]["value"]
    assert b["scale"]["pairs_10x"] == 10 * b["scale"]["pairs_1x"] and b["scale"]["shards_10x"] > 2
    # the loaders of 1 and 2 workers decoded every shard's rows exactly once an epoch (speed is not judged here)
    assert b["student_input"]["decodes_per_shard_per_epoch"]["value"] == 1.0
    assert 0 < b["student_input"]["reads_per_shard_per_epoch_2_workers"] <= 2.0  # each worker reads, once an epoch
    # one load per member over a multi-shard labelling run; planning decodes no frame; the rerun covers its pairs
    assert b["labeling"]["checkpoint_loads_per_member"]["value"] == 1 and b["labeling"]["shards_labelled"] > 1
    assert b["driver"]["plan_decodes"] == 0 and b["driver"]["rerun_shards"] * 8 >= b["driver"]["rerun_pairs"]
    for (section, measure), (comparison, threshold) in bm.TARGETS.items():
        entry = b[section][measure]
        assert entry["target"] == f"{comparison} {threshold:g}"
        holds = entry["value"] >= threshold if comparison == ">=" else entry["value"] <= threshold
        assert entry["meets_target"] == holds, (section, measure, entry)
    summary = quick_report["targets"]
    assert len(summary["met"]) + len(summary["missed"]) == len(bm.TARGETS)
    assert summary["all_met"] == (not summary["missed"])
    table = bm.format_table(quick_report)
    header = table.splitlines()[1].split()
    assert header == ["benchmark", "measure", "value", "target", "ok"]
    for section, measure in bm.TARGETS:
        assert any(line.split()[:2] == [section, measure] for line in table.splitlines())


def test_gpu_smoke_skips_cleanly_without_cuda(capfd):
    """`distillflow bench --gpu-smoke` on a machine without CUDA: exit code 0 and one JSON object naming why."""
    from distillflow.orchestrator.cli import main as cli

    if torch.cuda.is_available():
        pytest.skip("CUDA is here: the smoke run itself runs (minutes), not its skip")
    assert cli(["bench", "--gpu-smoke", "--json"]) == 0
    report = json.loads(capfd.readouterr().out)  # the bench writes its result to the real stdout (fd 1)
    assert report["ok"] and "no CUDA device" in report["skipped"]
