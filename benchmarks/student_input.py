"""student_input: how fast one core builds student samples (KITTI and demo sizes), and how long the student waits
for its shard data (rows of real resolution with the demo crops, and the labelled 64×96 shards)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from benchmarks.harness import BenchSettings, log
from benchmarks.input_pipeline import samples_per_s_per_core, student_run, wait_fraction, write_input_shard


def bench_student_input(settings: BenchSettings, *, shards: Sequence[str], sha256: Sequence[str] | None,
                        init_checkpoint: str, label_config, workdir: str | Path) -> dict:
    """Samples/s per core, and the share of a short student run spent waiting for batches (steady state)."""
    out: dict = {}
    for name, size, crop in (("", settings.input_kitti_size, settings.input_kitti_crop),
                             ("_demo", settings.input_real_size, settings.student_crop),
                             ("_64x96", (64, 96), settings.student_crop)):
        log(f"student_input: samples/s per core, {size[0]}x{size[1]} rows, {crop[0]}x{crop[1]} crops")
        rate = samples_per_s_per_core(size=size, crop=crop, rows=settings.input_rows, passes=settings.repeats,
                                      workdir=workdir)
        out[f"samples_per_s_per_core{name}"] = rate["samples_per_s_per_core"]
        out[f"ms_per_sample_wall{name}"] = rate["ms_per_sample_wall"]
    real = write_input_shard(Path(workdir) / "student-real.parquet", size=settings.input_real_size,
                             rows=max(8, settings.student_batch * 2), seed=4)
    log(f"student_input: {settings.student_steps} steps, batch {settings.student_batch}, crop "
        f"{settings.student_crop[0]}x{settings.student_crop[1]}, rows {settings.input_real_size[0]}x"
        f"{settings.input_real_size[1]} and 64x96")
    result = student_run(label_config, shards=[real["path"]], sha256=[real["sha256"]],
                         init_checkpoint=init_checkpoint, steps=settings.student_steps,
                         batch=settings.student_batch, crop=settings.student_crop, workdir=workdir)
    small = student_run(label_config, shards=shards, sha256=sha256, init_checkpoint=init_checkpoint,
                        steps=settings.student_steps, batch=settings.student_batch, crop=settings.student_crop,
                        workdir=workdir)
    out.update({"steps": result.step, "batch": settings.student_batch, "crop": list(settings.student_crop),
                "rows": list(settings.input_real_size), "wall_s": result.wall_s, "data_wait_s": result.data_wait_s,
                "first_batch_s": result.data_wait_first_s, "step_ms": result.wall_s / max(1, result.step) * 1e3,
                # wait fraction = (wait − first batch's wait) / (run time − the same), rows of real size
                "wait_fraction": wait_fraction(result),
                "wait_fraction_64x96": wait_fraction(small), "step_ms_64x96": small.wall_s / max(1, small.step) * 1e3})
    # the same student step on rows of real size ÷ on 64×96 rows (almost pre-cropped): 1 when the input is hidden
    out["step_time_vs_small_rows"] = out["step_ms"] / out["step_ms_64x96"]
    return out
