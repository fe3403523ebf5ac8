"""Security: weights-only checkpoint loading everywhere, a crafted (code-running) checkpoint refused through the CLI,
shards checked against the manifest's sha256 as the student reads them, and a local Ray on 127.0.0.1 without a
dashboard."""

from __future__ import annotations

import ast
import hashlib
import json
import shutil
import struct
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from distillflow.tasks.errors import CheckpointError, DataError
from distillflow.tasks.io import checkpoint as ckpt
from tests.ray_helpers import (
    PYTHON,
    REPO,
    kill_cli,
    listening_sockets,
    processes_mentioning,
    session_pids,
    short_temp_dir,
    subprocess_env,
)

SOURCE_DIRS = ("models", "tasks", "orchestrator")


# ---------------------------------------------------------------------------------------------------------------
# weights-only loading

def _calls(tree: ast.AST):
    """(dotted name, call node) of every call in a module, e.g. ('torch.load', node)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            parts, f = [], node.func
            while isinstance(f, ast.Attribute):
                parts.append(f.attr)
                f = f.value
            if isinstance(f, ast.Name):
                parts.append(f.id)
            yield ".".join(reversed(parts)), node


def _keyword(node: ast.Call, name: str):
    for kw in node.keywords:
        if kw.arg == name:
            return kw.value
    return None


def test_every_checkpoint_load_in_the_source_is_weights_only():
    """Every torch.load in models/, tasks/ and orchestrator/ passes weights_only=True (a literal), and nothing
    unpickles data another way (pickle/dill/cloudpickle loads, torch.jit.load, np.load(allow_pickle=True),
    yaml.load / unsafe_load)."""
    loads, problems = [], []
    forbidden = {"pickle.load", "pickle.loads", "pickle.Unpickler", "dill.load", "dill.loads", "cloudpickle.load",
                 "cloudpickle.loads", "torch.jit.load", "yaml.load", "yaml.unsafe_load", "yaml.full_load",
                 "marshal.loads", "shelve.open"}
    for folder in SOURCE_DIRS:
        for path in sorted((REPO / folder).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            for name, node in _calls(tree):
                where = f"{path.relative_to(REPO)}:{node.lineno}"
                if name == "torch.load" or name.endswith(".torch.load"):
                    loads.append(where)
                    value = _keyword(node, "weights_only")
                    if not (isinstance(value, ast.Constant) and value.value is True):
                        problems.append(f"{where}: torch.load without weights_only=True")
                elif name in forbidden:
                    problems.append(f"{where}: {name} can run code from the data it reads")
                elif name in ("np.load", "numpy.load"):
                    value = _keyword(node, "allow_pickle")
                    if value is not None and not (isinstance(value, ast.Constant) and value.value is False):
                        problems.append(f"{where}: np.load with allow_pickle")
    assert loads, "found no torch.load at all: the scan is looking in the wrong place"
    assert not problems, "\n".join(problems)


class _Payload:
    """Unpickling this runs ``exec(code)``: the classic code-execution checkpoint."""

    def __init__(self, code: str):
        self.code = code

    def __reduce__(self):
        return exec, (self.code,)


def _crafted_checkpoint(path: Path, marker: Path) -> Path:
    """A checkpoint that looks like ours (format, keys, a matching sha256 sidecar) but whose unpickling would
    create ``marker``."""
    state = {"format": ckpt.FORMAT, "step": 1, "model": _Payload(f"open({str(marker)!r}, 'w').write('pwned')"),
             "optimizer": None, "scheduler": None, "rng": {}, "extra": {"arch": "irr_pwc", "width": 0.25}}
    torch.save(state, path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    Path(f"{path}.sha256").write_text(f"{digest}  {path.name}\n")
    return path


def _write_png(path: Path, h: int, w: int, seed: int = 0) -> Path:
    cv2.imwrite(str(path), np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8))
    return path


def _middlebury(root: Path, h: int = 48, w: int = 64) -> Path:
    """A one-pair Middlebury layout (other-data + other-gt-flow) with a valid .flo."""
    seq = root / "other-data" / "Seq"
    seq.mkdir(parents=True)
    _write_png(seq / "frame10.png", h, w, 1)
    _write_png(seq / "frame11.png", h, w, 2)
    gt = root / "other-gt-flow" / "Seq"
    gt.mkdir(parents=True)
    (gt / "flow10.flo").write_bytes(struct.pack("<fii", 202021.25, w, h) + np.zeros((h, w, 2), "<f4").tobytes())
    return root


def test_crafted_checkpoint_is_refused_and_runs_nothing(tmp_path):
    """A checkpoint whose unpickling would create a file (it does, with weights_only=False) is refused by
    load_checkpoint and by `distillflow infer` / `distillflow eval --checkpoint`: non-zero exit, one paragraph
    naming the file, nothing created (no marker, no output)."""
    probe = tmp_path / "probe-marker"
    torch.load(_crafted_checkpoint(tmp_path / "probe.pt", probe), weights_only=False)
    assert probe.exists(), "the payload is not dangerous: this test would prove nothing"

    marker = tmp_path / "pwned"
    evil = _crafted_checkpoint(tmp_path / "ckpt-00000001.pt", marker)
    with pytest.raises(CheckpointError, match="refused"):
        ckpt.load_checkpoint(evil)
    with pytest.raises(CheckpointError, match="refused"):
        ckpt.load_model_weights(evil)
    assert not marker.exists()

    img1, img2 = _write_png(tmp_path / "a.png", 48, 64, 1), _write_png(tmp_path / "b.png", 48, 64, 2)
    out = tmp_path / "out.flo"
    data = _middlebury(tmp_path / "mb")
    procs = {
        "infer": subprocess.Popen([PYTHON, "-m", "distillflow", "infer", "--checkpoint", str(evil), str(img1),
                                   str(img2), "-o", str(out), "--vis", str(tmp_path / "vis.png")],
                                  cwd=REPO, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True),
        "eval": subprocess.Popen([PYTHON, "-m", "distillflow", "eval", "--dataset", f"middlebury:{data}",
                                  "--checkpoint", str(evil), "--json"],
                                 cwd=REPO, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True),
    }
    for command, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 2, (command, stdout, stderr)
        assert stderr.startswith(f"distillflow {command}: error: checkpoint {evil} refused"), stderr
        assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1, stderr
        assert stdout == ""
    assert not marker.exists(), "the crafted checkpoint ran code"
    assert not out.exists() and not (tmp_path / "vis.png").exists()


def test_checkpoint_without_matching_sidecar_is_not_even_unpickled(tmp_path):
    """A crafted checkpoint with no sidecar, or a sidecar that does not match, is rejected by its sha256 before
    torch.load is reached."""
    marker = tmp_path / "pwned"
    evil = _crafted_checkpoint(tmp_path / "ckpt-00000001.pt", marker)
    Path(f"{evil}.sha256").write_text("0" * 64 + "  ckpt-00000001.pt\n")
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        ckpt.load_checkpoint(evil)
    Path(f"{evil}.sha256").unlink()
    with pytest.raises(CheckpointError, match="no sha256 sidecar"):
        ckpt.load_checkpoint(evil)
    assert ckpt.list_checkpoints(tmp_path) == [] and ckpt.latest_valid_checkpoint(tmp_path) is None
    assert not marker.exists()


# ---------------------------------------------------------------------------------------------------------------
# shards: schema and sha256 before (and while) the student trains

def _shard_rows(value: float, n: int = 2) -> list[dict]:
    img = np.full((32, 40, 3), 0.25, np.float32)
    flow = np.full((32, 40, 2), value, np.float32)
    ones, zeros = np.ones((32, 40), np.uint8), np.zeros((32, 40), np.float32)
    return [dict(sample_id=f"s{i}", source="test", img1=img, img2=img, flow_fw=flow, flow_bw=-flow, conf_fw=ones,
                 conf_bw=ones, spread_fw=zeros, spread_bw=zeros) for i in range(n)]


META = {"ensemble_fingerprint": "e" * 64, "config_hash": "c" * 16, "alpha1": 0.01, "alpha2": 0.5, "members": ["m"]}


def test_student_stream_refuses_a_shard_that_differs_from_the_manifest(tmp_path):
    """ShardStream given the manifest's sha256 values reads a genuine shard and raises DataError (naming the file)
    for one swapped after labelling, even a well-formed one; validate_shard reports sha256 and schema problems."""
    import pyarrow.parquet as pq

    from distillflow.tasks.labels.shards import validate_shard, write_shard
    from distillflow.tasks.training.stages import ShardStream

    path = tmp_path / "part-00000.parquet"
    genuine = write_shard(str(path), _shard_rows(1.0), metadata=META)
    stream = ShardStream([path], seed=0, sha256=[genuine["sha256"]])
    assert np.all(stream.row(0)["flow_fw"] == 1.0)

    write_shard(str(path), _shard_rows(9.0), metadata=META)  # tampered: valid schema, other bytes
    assert any("sha256 mismatch" in p for p in validate_shard(str(path), expected_sha256=genuine["sha256"]))
    stream = ShardStream([path], seed=0, sha256=[genuine["sha256"]])
    with pytest.raises(DataError, match=f"shard {path} changed since it was labelled"):
        stream.row(0)

    table = pq.read_table(path)
    pq.write_table(table.drop_columns(["spread_bw"]).replace_schema_metadata(table.schema.metadata), path)
    assert any("schema mismatch" in p for p in validate_shard(str(path)))


# ---------------------------------------------------------------------------------------------------------------
# the local Ray the project starts

_RAY_PROBE = r'''
import json, os, sys, time
import ray
from distillflow.orchestrator.actors import init_ray

assert init_ray(address=None, num_cpus=1)

@ray.remote(num_cpus=0.5)
def where():
    return os.getpid()

worker = ray.get(where.remote())
nodes = [{k: n[k] for k in ("NodeManagerAddress", "Alive")} for n in ray.nodes()]
webui = ray._private.worker.global_worker.node.address_info.get("webui_url")
print(json.dumps({"nodes": nodes, "webui_url": webui, "worker": worker}), flush=True)
time.sleep(600)
'''


def test_local_ray_binds_loopback_without_dashboard(tmp_path):
    """The local Ray that orchestrator.actors.init_ray starts: its node address is 127.0.0.1, every TCP socket its
    processes listen on (GCS, raylet, workers, agents) is bound to loopback, no dashboard URL exists and nothing of
    it listens on the dashboard port 8265; a cluster `ray start` recorded on the machine is not joined."""
    ray_tmp = short_temp_dir("dfs")
    # a cluster `ray start` recorded on the machine (here unreachable) is not joined: address=None starts a local Ray
    (Path(ray_tmp) / "ray").mkdir(parents=True)
    (Path(ray_tmp) / "ray" / "ray_current_cluster").write_text("127.0.0.1:1\n")
    proc = subprocess.Popen([PYTHON, "-c", _RAY_PROBE], cwd=REPO, env=subprocess_env(RAY_TMPDIR=ray_tmp),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()[-3000:]
        info = json.loads(line)
        time.sleep(1.0)  # let the agents finish binding
        sockets = listening_sockets(session_pids(proc.pid))
    finally:
        leaked = kill_cli(proc)
        proc.stdout.close()
        proc.stderr.close()
        lingering = processes_mentioning(ray_tmp)
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert not leaked and not lingering, "processes of the probe's Ray survived"
    assert [n["NodeManagerAddress"] for n in info["nodes"]] == ["127.0.0.1"]
    assert not info["webui_url"], f"a dashboard is running at {info['webui_url']}"
    assert len({pid for pid, _, _ in sockets}) >= 3, f"too few listening processes found: {sockets}"
    exposed = [s for s in sockets if s[1] not in ("127.0.0.1", "::1")]
    assert not exposed, f"Ray listens beyond loopback: {exposed}"
    assert not [s for s in sockets if s[2] == 8265], "the dashboard port is open"
    assert any(pid == info["worker"] for pid, _, _ in sockets), "the worker's own server was not checked"
