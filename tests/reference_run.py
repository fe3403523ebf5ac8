"""The suite's one reference pipeline: the ``tiny`` preset made smaller still, run once per test session
(``reference_run`` in tests/conftest.py) through the CLI, uninterrupted. The pipeline tests read its artifacts and
derive runs from copies of it (more teachers, another config, fine-tuning); the fault tests compare every faulty run
with it (same final checkpoints tensor for tensor, same shards row for row).
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from distillflow.tasks.config import Config, load_config

#: the pairs of its training data
PAIRS = 8
#: PAIRS pairs of 48×64, 2 teachers × 10 steps at lr 1e-3, two-pair shards of 2 members per teacher, 24 student
#: steps (steps are ~0.1 s here: enough of them that a kill lands mid-stage)
OVERRIDES = [
    f"train_data=['synthetic?split=train&n={PAIRS}&size=48x64']",
    "eval_data=['synthetic?split=test&n=1&size=48x64']",
    "teacher.steps=10", "teacher.ckpt_every=2", "teacher.crop=[48,64]", "teacher.batch_size=1",
    "teacher.log_every=1", "teacher.optim.lr=1e-3",  # flow well above guards.min_flow_px after 10 steps
    "labels.shard_size=2", "labels.members_per_teacher=2",
    "student.steps=24", "student.ckpt_every=2", "student.crop=[48,64]", "student.batch_size=1",
    "student.log_every=1",
    "device=cpu",  # the runs are compared bitwise: CUDA's atomics-based backward kernels are not deterministic
]
#: the overrides as CLI arguments: ``distillflow COMMAND --preset tiny *SETS``
SETS = [a for o in OVERRIDES for a in ("--set", o)]
#: the eval stage runs in the driver with ray.num_cpus torch threads: 1, as the session Ray's workers share the 2
#: cores (ray.* is not part of the config hash: the same run as without it)
DRIVER_SETS = ["--set", "ray.num_cpus=1"]


def reference_config() -> Config:
    """The reference run's config."""
    return load_config(preset="tiny", overrides=OVERRIDES)


def run_reference(root: Path) -> SimpleNamespace:
    """``distillflow run --preset tiny SETS --run-dir ROOT`` in this process (on the session Ray, torch threads
    restored afterwards): the run's folder and its config."""
    import torch

    from distillflow.orchestrator.cli import main as cli

    try:
        code = cli(["run", "--preset", "tiny", "--run-dir", str(root), "--no-progress", *SETS, *DRIVER_SETS])
    finally:
        torch.set_num_threads(1)  # the eval stage sets the driver's threads to ray.num_cpus
    assert code == 0, f"the reference run failed (exit {code})"
    return SimpleNamespace(root=root, cfg=reference_config())


#: the data-parallel reference: 8 pairs of 48×64; 2 teachers × 8 steps of global batch 2 on 2 workers (the first 4
#: steps are the warm-up on all pixels), 2 shards of 4 pairs, a student of 4 steps of global batch 2 on 2 workers.
#: It runs once per pytest run, on the simulated multi-node cluster of tests/test_cluster_sim.py (which adds
#: declared GPUs: unhashed, on CPU the same weights as on the session Ray); tests/test_ddp.py compares with it.
DATA_PARALLEL_OVERRIDES = [
    "train_data=['synthetic?split=train&n=8&size=48x64']",
    "eval_data=['synthetic?split=test&n=1&size=48x64']",
    "teacher.count=2", "teacher.steps=8", "teacher.ckpt_every=2", "teacher.crop=[48,64]", "teacher.batch_size=2",
    "teacher.warmup_fraction=0.5", "teacher.log_every=1", "teacher.workers=2", "teacher.num_cpus=0.5",
    "labels.shard_size=4", "labels.members_per_teacher=2",
    "student.steps=4", "student.ckpt_every=2", "student.crop=[48,64]", "student.batch_size=2",
    "student.log_every=1", "student.workers=2", "student.num_cpus=1",
    # 8 teacher steps move the flow by about 0.1 px, the flow guard's default bound: these runs are of the data
    # parallelism, the guards have theirs (tests/test_guards.py)
    "guards.min_flow_px=0.01",
]
