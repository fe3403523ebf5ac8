"""The driver's progress bars: rate and ETA count from an actor's first report, not from when its bar opened."""

from __future__ import annotations

import time

from distillflow.orchestrator.progress import ProgressBoard


def test_rate_counts_from_the_first_report_of_a_queued_or_resumed_stage():
    board = ProgressBoard(enabled=True)
    board.add("t0", total=1000, desc="teacher t0")
    time.sleep(0.5)  # waiting in Ray's queue for a free CPU: no steps yet
    board.update("t0", {"step": 400, "loss": 1.0, "eta_s": None})  # resumed at step 400
    bar = board.bars["t0"]
    assert bar.n == 400 and bar.initial == 400
    time.sleep(0.2)
    board.update("t0", {"step": 420, "loss": 1.0, "eta_s": None})
    rate = (bar.n - bar.initial) / (time.time() - bar.start_t)
    assert 20 / 0.5 < rate < 20 / 0.15  # 20 steps in ~0.2 s, not 420 steps in ~0.7 s
    board.close()
