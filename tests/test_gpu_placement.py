"""Device placement and the resource pre-flight, on CPU, with GPUs that Ray declares but that do not exist
(``ray.init(num_gpus=N)``): the session Ray of the suite has none, so the fake-GPU checks start their own Ray in a
subprocess through the project's ``init_ray``."""

from __future__ import annotations

import json
import subprocess

import pytest

from distillflow.orchestrator.resources import check_cluster_resources, stage_requests
from distillflow.tasks.config import load_config
from distillflow.tasks.errors import ConfigError
from tests.ray_helpers import PYTHON, REPO, subprocess_env
from tests.reference_run import OVERRIDES

# the `ray` marker: tests/conftest.py adds it to every test that uses ray_session

#: run in a fresh process: a local Ray with 2 CPUs and 2 fake GPUs; CUDA_VISIBLE_DEVICES=0,1 as on a GPU node (Ray
#: 2.60 leaves it so for a worker that asked for no GPU), DISTILLFLOW_CPU_FOR_DECLARED_GPUS unset (as on a real
#: cluster). A worker given a GPU first asks for its device as a stage would (refused: torch sees no CUDA), then
#: with the declared-GPU switch (CPU), then with torch.cuda.is_available patched to True, so assigned_device shows
#: which CUDA device a worker would take on a real GPU machine.
PLACEMENT = r"""
import json, os, ray, torch
from distillflow.orchestrator import actors
from distillflow.tasks.config import load_config, to_dict
from distillflow.tasks.errors import ConfigError

actors.init_ray(address=None, num_cpus=2, num_gpus=2)

def probe():
    try:
        actors.assigned_device("auto", stage="teacher")
        refused = None
    except ConfigError as err:                                    # a GPU torch cannot use: never a silent CPU run
        refused = str(err)
    os.environ[actors.CPU_FOR_DECLARED_GPUS] = "1"
    real = actors.placement(actors.assigned_device("auto"))       # declared GPUs on purpose: CPU
    del os.environ[actors.CPU_FOR_DECLARED_GPUS]
    torch.cuda.is_available = lambda: True                        # what a GPU machine would answer
    return dict(real, refused=refused, would_use=actors.assigned_device("auto"))

def error_of(ref):
    try:
        return {"result": ray.get(ref)}
    except Exception as err:
        return {"error": str(err)}

@ray.remote(max_calls=1)
def task_probe():
    return probe()

@ray.remote
class Probe:
    def run(self):
        return probe()

cfg = to_dict(load_config(preset="tiny"))
out = {}
half = [Probe.options(num_cpus=0.5, num_gpus=0.5).remote() for _ in range(2)]
none = Probe.options(num_cpus=0.5, num_gpus=0).remote()
out["half"] = ray.get([a.run.remote() for a in half])
out["none"] = ray.get(none.run.remote())
actors.kill(half + [none])  # 2 CPUs only: free them for what follows
out["task_gpu"] = ray.get(task_probe.options(num_cpus=0.5, num_gpus=1).remote())
out["task_cpu"] = ray.get(task_probe.options(num_cpus=0.5, num_gpus=0).remote())
teacher = actors.TeacherActor.options(num_cpus=0.5, num_gpus=0.5, max_restarts=0).remote(cfg, 0, "/tmp/unused")
out["teacher"] = error_of(teacher.placement.remote())
out["label_task"] = error_of(actors.placement_task.options(num_cpus=0.5, num_gpus=0.5).remote())
actors.kill([teacher])
print("RESULT " + json.dumps(out))
ray.shutdown()
"""


def _run(args: list[str], *, timeout: float, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(args, cwd=REPO, env=subprocess_env(**env), capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_fake_gpus_each_worker_sees_exactly_its_own_device():
    """A 0.5-GPU actor sees one device id (two of them share GPU 0 or take one each) and would use cuda:0 of its
    own view; a 0-GPU actor or task sees no id and stays on CPU whatever CUDA_VISIBLE_DEVICES says."""
    proc = _run([PYTHON, "-c", PLACEMENT], timeout=240, CUDA_VISIBLE_DEVICES="0,1", DISTILLFLOW_CPU_FOR_DECLARED_GPUS="")
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("RESULT ", 1)[1])
    for p in out["half"] + [out["task_gpu"]]:
        assert len(p["gpu_ids"]) == 1 and p["cuda_visible_devices"] == p["gpu_ids"][0], p
        assert p["device"] == "cpu" and p["would_use"] == "cuda:0", p  # declared GPU: CPU on purpose; else its own
        assert "stage teacher (device = 'auto'): Ray gave this worker GPU" in p["refused"], p
        assert "nvidia-smi -L" in p["refused"] and "teacher.num_gpus=0" in p["refused"], p
    for p in (out["none"], out["task_cpu"]):
        assert p["gpu_ids"] == [] and p["device"] == "cpu" and p["would_use"] == "cpu" and p["refused"] is None, p
        assert p["cuda_visible_devices"] == "0,1", p  # Ray left the node's variable: the device choice ignored it
    # a stage actor and a labelling task given a GPU torch cannot use fail with the stage's ConfigError
    assert "stage teacher" in out["teacher"]["error"] and "sees no CUDA device" in out["teacher"]["error"]
    assert "sees no CUDA device" in out["label_task"]["error"]


def test_missing_gpus_are_a_config_error_naming_the_stage(ray_session):
    """The session Ray has 2 CPUs and no GPU: a stage asking for one fails at once, naming what it asked and what
    exists; a stage asking for more CPUs than a node has too."""
    cfg = load_config(preset="tiny", overrides=["teacher.num_gpus=1", "labels.num_cpus=3"])
    with pytest.raises(ConfigError) as info:
        check_cluster_resources(cfg, "run")
    msg = str(info.value)
    assert "stage teachers asks for 1 CPU and 1 GPU" in msg and "teacher.num_gpus = 1" in msg
    assert "stage labels asks for 3 CPU and 0 GPU" in msg and "1 node with 2 CPU and 0 GPU" in msg
    assert "stage eval asks for 2 CPU and 1 GPU" in msg and "stage student" not in msg  # only what misfits
    assert "after waiting" not in msg  # at once: the session's fixed cluster (ray.resource_wait_s 0) is not waited on
    check_cluster_resources(load_config(preset="tiny"), "run")  # what fits passes


def test_autoscaling_wait_says_what_it_waits_for_then_gives_up(ray_session):
    """With ray.resource_wait_s a missing GPU is waited for (a message names it and the timeout), then refused."""
    cfg = load_config(preset="tiny", overrides=["student.num_gpus=0.5", "ray.resource_wait_s=1.5"])
    lines = []
    with pytest.raises(ConfigError, match=r"stage student asks for 2 CPU and 0.5 GPU.*after waiting 2 s"):
        check_cluster_resources(cfg, "student", log=lines.append)
    assert lines and "waiting up to 1.5 s" in lines[0] and "student: 2 CPU + 0.5 GPU" in lines[0]


def test_stage_requests_use_each_stage_s_own_resources():
    """finetune.num_gpus is the fine-tuning actor's (not the student's); eval asks for the largest model stage."""
    cfg = load_config(preset="tiny", overrides=["finetune.enabled=true", "finetune.data=['synthetic']",
                                                "finetune.num_gpus=0.25", "student.num_gpus=0.5",
                                                "teacher.num_gpus=1"])
    req = stage_requests(cfg, "run")
    assert req["finetune"] == ("finetune", {"CPU": 1.0, "GPU": 0.25})
    assert req["student"][1]["GPU"] == 0.5 and req["eval"][1] == {"CPU": 2.0, "GPU": 1.0}
    with pytest.raises(ConfigError, match=r"device = 'cuda'.*labels \(labels.num_gpus = 0\)"):
        check_cluster_resources(load_config(preset="tiny", overrides=["device=cuda"] + [
            f"{s}.num_gpus=1" for s in ("teacher", "student")]), "run")


def test_cli_asking_for_missing_gpus_exits_with_the_message(ray_session, tmp_path, capsys):
    """`distillflow teachers --set teacher.num_gpus=1` on a Ray without GPUs ends with exit code 2 and the message
    (it used to wait forever)."""
    from distillflow.orchestrator.cli import main as cli

    code = cli(["teachers", "--preset", "tiny", "--run-dir", str(tmp_path / "run"), "--no-progress",
                "--set", "teacher.num_gpus=1"])
    assert code == 2
    assert "stage teachers asks for 1 CPU and 1 GPU" in capsys.readouterr().err


@pytest.mark.slow
def test_tiny_pipeline_with_fractional_gpus_finishes_on_cpu(tmp_path):
    """Every stage asks for a share of a fake GPU (teachers 0.5 each, labels 0.5, student 1, eval 1): the run
    finishes on CPU and reports every model."""
    run_dir = tmp_path / "run"
    sets = [*(o for o in OVERRIDES if o != "device=cpu"), "teacher.steps=4", "student.steps=4", "ray.num_gpus=1", "teacher.num_gpus=0.5",
            "labels.num_gpus=0.5", "student.num_gpus=1", "labels.shard_size=8"]  # one shard: one fresh GPU worker
    proc = _run([PYTHON, "-m", "distillflow", "run", "--preset", "tiny", "--run-dir", str(run_dir), "--no-progress",
                 *[a for s in sets for a in ("--set", s)]], timeout=420)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((run_dir / "report.json").read_text())
    assert {r["model"] for r in report["results"]} == {"teacher0", "ensemble", "teachers", "student"}
    assert report["stages"]["eval"]["computed"] == 3 + 2 * 2  # the models, and each of the 2×2 members alone


def test_a_data_parallel_stage_larger_than_the_cluster_is_refused_at_once(ray_session, tmp_path, capsys):
    """The reproduced hang: a 2-worker student (2 CPUs a worker) on a 2-CPU Ray used to retry its worker group's
    start for ever; the pre-flight counts the workers of a group (and every teacher's group) and refuses it before
    any work, naming the stage and what it asks."""
    from distillflow.orchestrator.cli import main as cli
    from distillflow.orchestrator.resources import stage_bundles

    over = ["--set", "teacher.count=1", "--set", "teacher.workers=2", "--set", "student.workers=2"]
    cfg = load_config(preset="tiny", overrides=[o for o in over if o != "--set"])
    assert stage_bundles(cfg, "run") == {"teachers": 2, "labels": 1, "student": 2, "eval": 1}
    assert stage_bundles(load_config(preset="tiny", overrides=["teacher.workers=2"]), "teachers") == {"teachers": 4}
    code = cli(["run", "--preset", "tiny", "--run-dir", str(tmp_path / "run"), "--no-progress", *over])
    assert code == 2
    err = capsys.readouterr().err
    assert "stage student starts 2 data-parallel workers at once (student.workers = 2), each asking for 2 CPU" in err
    assert "the nodes hold 1 of them" in err and not (tmp_path / "run" / "teachers").exists()
    # the teachers alone fit (1 teacher × 2 workers × 1 CPU on 2 CPUs)
    check_cluster_resources(cfg, "teachers")
