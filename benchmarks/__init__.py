"""``distillflow bench``'s measurements that need no Ray, one module per figure; orchestrator.bench runs them (and
the Ray benchmark) and prints the report.

- harness: settings (full and --quick), interleaved timing, paired ratios, targets, the table
- flops: FLOP counting and the device's peak
- train_step, inference, cost_volume, labeling, student_input: one benchmark each
- teacher_processes: the single-process and bare-process halves of the Ray benchmark
- ddp: the config and figures of the data-parallel (Ray Train) benchmark

Every figure is a ratio of quantities measured in the same run, so it holds on a shared, noisy machine.
"""

from benchmarks.cost_volume import bench_cost_volume
from benchmarks.ddp import ddp_config, ddp_figures, step_seconds
from benchmarks.flops import conv2d_flops, count_flops, matmul_flops, op_time_shares, peak_cases
from benchmarks.harness import (SECTIONS, TARGETS, BenchSettings, attach_targets, bench_settings, check_target,
                                cpu_name, demo_config, device_info, format_table, interleave, log, median,
                                paired_ratio, synchronize, synthetic_spec, target_summary, timed)
from benchmarks.inference import bench_inference, synthetic_pair
from benchmarks.labeling import bench_labeling, make_checkpoints, read_flow_column
from benchmarks.student_input import bench_student_input
from benchmarks.teacher_processes import (ray_teacher_config, run_teacher_processes, run_teachers_parallel,
                                          run_teachers_sequential)
from benchmarks.train_step import bench_train_step, teacher_step_fn

__all__ = [name for name in dir() if not name.startswith("_")]
