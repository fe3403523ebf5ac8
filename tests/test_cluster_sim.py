"""A simulated multi-node GPU cluster on this machine (``ray.cluster_utils.Cluster``): a CPU head and two raylets
that each declare 2 GPUs that do not exist. A tiny-model pipeline whose stages ask for the ``paper`` preset's shape
(teachers and student on whole GPUs with ``workers`` = 2, labelling on half GPUs fanned out over the nodes) runs on
it, and the tests check that it finishes on CPU, that each rank saw only its own GPU ids, that the capacity plan
matches what Ray placed, that a stage larger than the cluster is refused within seconds, and that a node removed in
the middle of a data-parallel teacher is survived by the restart policy, the run ending bitwise as the
uninterrupted one (docs/guarantees.md: bitwise across restarts on CPU).

The cluster cannot share the session Ray of conftest.py, so it runs in a subprocess (this file run as a script, once
per pytest run: the session fixture ``simulated_cluster``), with its own RAY_TMPDIR: the address file Cluster writes
never reaches another Ray user of the machine. Its pipeline is the data-parallel reference that tests/test_ddp.py
compares with.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest

from tests.reference_run import DATA_PARALLEL_OVERRIDES

pytestmark = pytest.mark.slow

#: the nodes: a head with the driver and no GPU (cluster.yaml's CPU head), and GPU workers
HEAD = {"num_cpus": 1, "num_gpus": 0}
WORKER = {"num_cpus": 2, "num_gpus": 2}
WORKERS = 2
#: the data-parallel reference (tests/reference_run.py) in the paper preset's shape: whole GPUs per teacher / student
#: rank, 2 ranks each, half-GPU labelling fanned out over the nodes
OVERRIDES = DATA_PARALLEL_OVERRIDES + [
    "teacher.num_gpus=1", "labels.num_gpus=0.5", "labels.num_cpus=0.5", "labels.max_in_flight=2",
    "student.num_cpus=0.5", "student.num_gpus=1",
]
#: what the cluster cannot hold: 4 student ranks of 2 GPUs each (a node has 2)
TOO_LARGE = ["student.workers=4", "student.batch_size=4", "student.num_gpus=2"]
#: labelling-shaped probes submitted at once (half a GPU each: more than one node holds)
FAN_OUT = 5


# ---------------------------------------------------------------------------------------------------------------
# The simulation (run as a script in its own process)

def _probe_task():
    """A remote function that reports where it ran (node, GPU ids, CUDA view) and holds its resources a while (no
    torch import: a placement, not a stage)."""
    import ray

    @ray.remote
    def probe() -> dict:
        time.sleep(3.0)  # held together: the fan-out needs more than one node
        return {"gpu_ids": [str(i) for i in ray.get_gpu_ids()], "node_id": ray.get_runtime_context().get_node_id(),
                "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES")}

    return probe


def _remove_mid_stage(cluster, cfg, root: Path) -> dict:
    """Train teacher 0 alone in a new run directory; after its first checkpoint, remove the node of rank 1."""
    import ray

    from distillflow.orchestrator import driver
    from distillflow.orchestrator.progress import ProgressBoard
    from distillflow.orchestrator.rundir import RunDirectory
    from tests.ray_helpers import wait_for

    cfg.teacher.count = 1
    run, board = RunDirectory.open(root, cfg), ProgressBoard(enabled=False)
    launched = driver.launch_teachers(cfg, run, board)
    group = launched[1]["t0"]
    placed = wait_for(lambda: (lambda p: p if len(p) == 2 else None)(ray.get(group.worker_placements.remote())),
                      timeout=180, what="both ranks placed")
    wait_for(lambda: (ray.get(group.progress.remote(), timeout=30) or {}).get("step", 0) >= 2, timeout=180,
             what="teacher step 2")
    victim = placed[1]["node_id"]
    coordinator = ray.get(group.placement.remote())["node_id"]
    node = next(n for n in cluster.worker_nodes if n.node_id == victim)
    cluster.remove_node(node, allow_graceful=False)
    removed_at = time.monotonic()
    driver.collect_teachers(board, [("", launched)], retries=cfg.ray.max_failures)
    return {"removed_node": victim, "placed_before": placed, "info": launched[0]["t0"],
            "coordinator_node": coordinator, "head_node": ray.get_runtime_context().get_node_id(),
            "recovered_s": time.monotonic() - removed_at}


def simulate(out: Path) -> dict:
    """Run every scenario on one simulated cluster; the findings as a JSON-able dict."""
    import ray
    from ray.cluster_utils import Cluster

    from distillflow.orchestrator import actors, driver
    from distillflow.orchestrator.progress import ProgressBoard
    from distillflow.orchestrator.resources import _nodes, capacity_plan, check_cluster_resources
    from distillflow.orchestrator.rundir import RunDirectory
    from distillflow.tasks.config import load_config
    from distillflow.tasks.errors import ConfigError

    # node loss is noticed in about 3 s (Ray's default health check takes 15 s or more)
    system = {"health_check_initial_delay_ms": 0, "health_check_period_ms": 1000, "health_check_failure_threshold": 3}
    cluster = Cluster(initialize_head=True, head_node_args=dict(HEAD, _system_config=system))
    found: dict = {"phase_s": {}}  # seconds of each scenario: where the module's minutes go
    mark = time.monotonic()

    def phase(name: str) -> None:
        nonlocal mark
        found["phase_s"][name] = round(time.monotonic() - mark, 1)
        mark = time.monotonic()

    try:
        for _ in range(WORKERS):
            cluster.add_node(**WORKER)
        cluster.wait_for_nodes()
        actors.init_ray(address=cluster.address)
        nodes = _nodes()
        found["nodes"] = nodes
        phase("cluster_up")

        cfg = load_config(preset="tiny", overrides=TOO_LARGE + [o for o in OVERRIDES if not o.startswith(
            ("student.workers", "student.batch_size", "student.num_gpus"))])
        found["waits"] = []  # what check_cluster_resources logs when it waits for a node (a fixed cluster: nothing)
        try:
            check_cluster_resources(cfg, "run", log=found["waits"].append)
            found["refused"] = None
        except ConfigError as err:
            found["refused"] = str(err)
        phase("refusal")

        cfg = load_config(preset="tiny", overrides=OVERRIDES)
        check_cluster_resources(cfg, "run")
        found["plan"] = capacity_plan(cfg, "run", nodes)
        results: dict = {}
        follow = driver._follow

        def spy(board, running, calls, **kw):
            got = follow(board, running, calls, **kw)
            results.update(got)
            return got

        driver._follow = spy  # keeps each stage's result: a group's carries its ranks' placements
        report = driver.run_pipeline(cfg, RunDirectory.open(out / "run", cfg), ProgressBoard(enabled=False))
        driver._follow = follow
        found["report"] = {"results": [r["model"] for r in report["results"]], "stages": report["stages"]}
        found["placements"] = {name: r.get("placements") for name, r in results.items()}
        phase("pipeline")

        probe = _probe_task()
        found["fan_out"] = ray.get([probe.options(num_cpus=0.5, num_gpus=0.5).remote() for _ in range(FAN_OUT)])
        phase("fan_out")

        found["removal"] = _remove_mid_stage(cluster, load_config(preset="tiny", overrides=OVERRIDES),
                                             out / "removed")
        phase("node_removal")
        return found
    finally:
        ray.shutdown()
        cluster.shutdown()


# ---------------------------------------------------------------------------------------------------------------
# The tests

@pytest.fixture(scope="module")
def sim(simulated_cluster):
    """The findings of the one simulation of this pytest run (tests/conftest.py: this file as a script, in its own
    process and Ray temp dir)."""
    return simulated_cluster


def test_the_paper_shaped_pipeline_finishes_on_cpu(sim):
    assert {"teacher0", "ensemble", "student"} <= set(sim["report"]["results"])
    assert sim["report"]["stages"]["student"]["workers"] == 2
    teachers = sim["report"]["stages"]["teachers"]
    assert [teachers[t]["workers"] for t in ("t0", "t1")] == [2, 2]


def test_each_rank_sees_only_its_own_gpu_and_uses_gloo_on_cpu(sim):
    """Every rank of every group holds one GPU id of its node, no two ranks the same (node, GPU), and sees no GPU
    of another group: Ray Train shows a rank the GPUs of its group's ranks on the same node (CUDA_VISIBLE_DEVICES,
    for NCCL's peer access) and picks its own among them. CUDA is absent here, so each rank's tensors are on the
    CPU and its process group is gloo (backend and tensors agree)."""
    for name, ranks in sim["placements"].items():
        assert len(ranks) == 2, (name, ranks)
        for p in ranks:
            group_on_node = sorted(q["gpu_ids"][0] for q in ranks if q["node_id"] == p["node_id"])
            assert len(p["gpu_ids"]) == 1 and p["cuda_visible_devices"].split(",") == group_on_node, p
            assert p["device"] == "cpu" and p["backend"] == "gloo", p
    held = [(p["node_id"], p["gpu_ids"][0]) for name in ("t0", "t1") for p in sim["placements"][name]]
    assert len(set(held)) == 4, held  # the two teachers' groups run at once, on 4 distinct GPUs


def test_the_capacity_plan_matches_what_ray_placed(sim):
    plan = {row["stage"]: row for row in sim["plan"]}
    teachers = [p for name in ("t0", "t1") for p in sim["placements"][name]]
    assert plan["teachers"]["units"] == len(teachers) == 4
    assert plan["teachers"]["held"]["GPU"] == len({(p["node_id"], p["gpu_ids"][0]) for p in teachers})
    assert plan["student"]["units"] == len(sim["placements"]["student"]) == 2
    assert plan["teachers"]["idle"]["GPU"] == 4 - 4 and plan["student"]["idle"]["GPU"] == 4 - 2
    assert plan["labels"]["units"] == 2 and plan["labels"]["held"]["GPU"] == 1.0


def test_labelling_shaped_tasks_fan_out_over_the_nodes_each_on_its_own_gpu_id(sim):
    probes = sim["fan_out"]
    assert len({p["node_id"] for p in probes}) >= 2, probes
    for p in probes:
        assert len(p["gpu_ids"]) == 1 and p["cuda_visible_devices"] == p["gpu_ids"][0], p
    per_gpu: dict = {}
    for p in probes:
        per_gpu[(p["node_id"], p["gpu_ids"][0])] = per_gpu.get((p["node_id"], p["gpu_ids"][0]), 0) + 1
    assert max(per_gpu.values()) <= 2  # half a GPU each


def test_a_stage_larger_than_the_cluster_is_refused_within_seconds(sim):
    assert sim["refused"] and "stage student starts 4 data-parallel workers at once" in sim["refused"]
    assert "the nodes hold 2 of them" in sim["refused"] and "3 nodes" in sim["refused"]
    # at once: a fixed cluster (ray.resource_wait_s 0) is not waited on, and the message says Ray would wait forever
    assert sim["waits"] == [] and "after waiting" not in sim["refused"] and "Ray would wait forever" in sim["refused"]


def test_a_node_removed_mid_stage_is_survived_and_the_teacher_ends_bitwise(sim):
    import torch

    from distillflow.tasks.io import checkpoint as ckpt

    removal = sim["removal"]
    # the group actor (and Ray Train's controller with it) lives beside the driver, on the head: never on the node
    # of a rank that can be lost
    assert removal["coordinator_node"] == removal["head_node"] != removal["removed_node"], removal
    assert removal["info"]["steps"] == 8 and removal["info"]["resumed_from"] is not None
    mine = ckpt.list_checkpoints(sim["root"] / "removed" / "teachers" / "t0")
    theirs = ckpt.list_checkpoints(sim["root"] / "run" / "teachers" / "t0")
    assert [s for s, _ in mine] == [s for s, _ in theirs] and mine[-1][0] == 8
    a, b = ckpt.load_model_weights(mine[-1][1])[0], ckpt.load_model_weights(theirs[-1][1])[0]
    assert all(torch.equal(a[k], b[k]) for k in a), "the restarted teacher differs from the uninterrupted one"


if __name__ == "__main__":  # the simulation itself, in its own process (see the module's doc)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import torch

    torch.set_num_threads(1)
    target = Path(sys.argv[1])
    findings = simulate(target)
    (target / "found.json").write_text(json.dumps(findings, default=str))
