"""student_input: how long the student waits for its shard data."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Sequence


from benchmarks.harness import (BenchSettings, log)

# ---------------------------------------------------------------------------------------------------------------
# student_input: how long the student waits for its shard data

def bench_student_input(settings: BenchSettings, *, shards: Sequence[str], sha256: Sequence[str] | None,
                        init_checkpoint: str, label_config, workdir: str | Path) -> dict:
    """Share of a short student run spent waiting for batches (Prefetcher wait / run time)."""
    from tasks.config import to_dict, from_dict
    from tasks.stages import train_student

    data = to_dict(label_config)
    data["student"].update(steps=settings.student_steps, batch_size=settings.student_batch,
                           crop=list(settings.student_crop), ckpt_every=settings.student_steps,
                           log_every=settings.student_steps)
    cfg = from_dict(data)
    log(f"student_input: {settings.student_steps} steps, batch {settings.student_batch}, "
        f"crop {settings.student_crop[0]}x{settings.student_crop[1]}")
    out_dir = Path(tempfile.mkdtemp(prefix="student-", dir=workdir))
    result = train_student(cfg, list(shards), init_checkpoint, out_dir, shard_sha256=sha256)
    return {"steps": result.step, "batch": settings.student_batch, "crop": list(settings.student_crop),
            "wall_s": result.wall_s, "data_wait_s": result.data_wait_s,
            "step_ms": result.wall_s / max(1, result.step) * 1e3,
            # wait fraction = Prefetcher.wait_s / run time
            "wait_fraction": result.data_wait_s / result.wall_s}


