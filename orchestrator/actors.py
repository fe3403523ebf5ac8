"""The Ray side: teacher, student and labelling actors, and starting / joining Ray.

Everything here only forwards to ``tasks/``; paths (never tensors or state dicts) cross the object store.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import sys
import threading
from dataclasses import asdict

import ray

from ..tasks import REPRODUCIBLE_ENV
from ..tasks.errors import ConfigError

#: how often Ray restarts a dead actor, and retries the call it was running (it then resumes from its checkpoint),
#: when no config says: the stage actors get ray.max_failures (orchestrator.ddp.restarts)
MAX_RESTARTS = 3


#: True once :func:`init_ray` started a local Ray in this process (no node can join it: nothing to wait for)
_STARTED_LOCAL = [False]


def init_ray(*, address: str | None, num_cpus: int | None = None, num_gpus: int | None = None,
             log=None) -> bool:
    """Join ``address`` (or RAY_ADDRESS, as under ``ray job submit``), else start a local Ray on 127.0.0.1 with no
    dashboard, ``num_cpus`` / ``num_gpus`` (None: all the machine has). ``auto`` joins RAY_ADDRESS or the cluster
    ``ray start`` recorded on this machine, else starts the local Ray and says so through ``log`` (default stderr).
    Returns True when this call started Ray (the caller shuts it down)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    plain_output()
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS")
    if address == "auto":
        address = auto_address()
        if address is None:
            (log or _stderr)(f"ray.address = auto: no Ray is running on this machine (no RAY_ADDRESS, no `ray start`), "
                             f"so a local Ray starts with {_amount(num_cpus, 'CPU')} and {_amount(num_gpus, 'GPU')}; "
                             f"to join a cluster instead, start it first (ray start --head, or ray up cluster.yaml)")
    # workers of a cluster started elsewhere do not inherit this process's environment: pass what makes results
    # reproducible (tasks.REPRODUCIBLE_ENV) with it
    reproducible = {key: os.environ.get(key, value) for key, value in REPRODUCIBLE_ENV.items()}
    env = {"env_vars": {"RAY_USAGE_STATS_ENABLED": "0", **reproducible}}
    if address:
        check_reachable(address)
        ray.init(address=address, runtime_env=env, log_to_driver=True)
        _STARTED_LOCAL[0] = False
        return True
    # token authentication stays on (Ray 2.60's default for a new local cluster); its notice that it is, and
    # Ray's INFO banner, are kept out of a local run's output
    logging.getLogger("ray._private.authentication.authentication_token_setup").addFilter(_quiet_token_notice)
    with _loopback_only():
        # "local": a new Ray even where `ray start` left a cluster recorded on this machine (Ray's default would
        # join that one, and refuse num_cpus)
        ray.init(address="local", num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=False,
                 _node_ip_address="127.0.0.1",
                 runtime_env=env, log_to_driver=True, logging_level=logging.WARNING)
    _STARTED_LOCAL[0] = True
    return True


def started_local_ray() -> bool:
    """True when this process started the local Ray it runs on (so no node will join it)."""
    return _STARTED_LOCAL[0] and ray.is_initialized()


def auto_address() -> str | None:
    """What ``ray.address = auto`` joins: RAY_ADDRESS, else the address ``ray start`` recorded on this machine
    (RAY_TMPDIR/ray/ray_current_cluster), else None (start a local Ray). Ray's own ``auto`` would also join any Ray
    process it finds running, another user's included; this never does."""
    from ray._common.utils import get_ray_address_file

    if os.environ.get("RAY_ADDRESS"):
        return os.environ["RAY_ADDRESS"]
    try:
        with open(get_ray_address_file(None)) as fh:
            return fh.read().strip() or None
    except OSError:
        return None


def _amount(n: int | None, what: str) -> str:
    """'all its CPUs', '8 GPUs'."""
    return f"all its {what}s" if n is None else f"{n} {what}{'s' if n != 1 else ''}"


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def plain_output() -> None:
    """No ANSI colour codes around the ``(StudentActor pid=…)`` prefixes Ray puts on workers' lines when the
    driver's output is not a terminal (a log file, a pipe, ``ray job logs``); a user's RAY_COLOR_PREFIX wins."""
    if not (getattr(sys.stdout, "isatty", lambda: False)() and getattr(sys.stderr, "isatty", lambda: False)()):
        os.environ.setdefault("RAY_COLOR_PREFIX", "0")


def _quiet_token_notice(record: logging.LogRecord) -> bool:
    """Drop Ray's "Token authentication is enabled" notice (expected here); every other record passes."""
    return not str(record.msg).startswith("Token authentication is enabled")


def check_reachable(address: str, *, timeout_s: float = 5.0) -> None:
    """ConfigError when nothing accepts a TCP connection at a ``host:port`` (or ``ray://host:port``) address within
    ``timeout_s``: ray.init would otherwise retry for minutes (Ray rewrites the address it reports). ``auto`` and
    addresses without a port are left to Ray."""
    import socket

    text = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = text.rpartition(":")
    if address == "auto" or not sep or not port.isdigit():
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return
    except OSError as err:
        raise ConfigError(f"--address / ray.address {address}: nothing accepts connections there "
                          f"({err.strerror or err}; waited {timeout_s:.0f} s). Start the cluster first (ray start "
                          f"--head, or ray up cluster.yaml), fix the address, or leave it out to start a local "
                          f"Ray") from None


@contextlib.contextmanager
def _loopback_only():
    """Make a local Ray really bind to 127.0.0.1.

    Ray 2.60 rewrites ``_node_ip_address="127.0.0.1"`` to the machine's routable address
    (``services.resolve_ip_for_localhost``), and its GCS, raylet and worker gRPC servers then listen on all
    interfaces. Ray keeps a node on loopback only when ``ray_constants.ENABLE_RAY_CLUSTER`` is off (its
    single-machine mode); it is read at call time, so it is switched off just while the local Ray starts (joining a
    cluster never goes through here). If a future Ray drops the constant this does nothing, and
    tests/test_security.py::test_local_ray_binds_loopback_without_dashboard says so.
    """
    from ray._private import ray_constants

    had = hasattr(ray_constants, "ENABLE_RAY_CLUSTER")
    old = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    if had:
        ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        if had:
            ray_constants.ENABLE_RAY_CLUSTER = old


#: CUDA_VISIBLE_DEVICES when this process first asked torch about CUDA: torch keeps that view for the process's
#: life, whatever Ray sets for later calls (None: not asked yet; "" in the list: the variable was unset)
_CUDA_VIEW: list[str] | None = None


#: set to 1 where Ray declares GPUs that do not exist (``ray.init(num_gpus=N)`` on a CPU machine, the tests of
#: placement): a stage given such a GPU then trains on the CPU under device 'auto' instead of being refused
CPU_FOR_DECLARED_GPUS = "DISTILLFLOW_CPU_FOR_DECLARED_GPUS"


def no_cuda_error(*, stage: str, requested: str, gpu: str, node: str) -> ConfigError:
    """The error of a stage given a GPU that torch cannot use: it would hold the GPU and train on the CPU."""
    import torch

    build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
    return ConfigError(
        f"stage {stage} (device = {requested!r}): Ray gave this worker GPU {gpu} on node {node}, but torch "
        f"{torch.__version__} ({build}) sees no CUDA device there (torch.cuda.is_available() is False), so it would "
        f"hold the GPU and train on the CPU. On that node check `nvidia-smi -L`, that torch is a CUDA build the "
        f"driver supports (python -c 'import torch; print(torch.version.cuda, torch.cuda.is_available())'; "
        f"nvidia-smi's 'CUDA Version' must be at least torch's), and CUDA_VISIBLE_DEVICES; to train on the CPU on "
        f"purpose, give the stage no GPU ({stage}.num_gpus=0) or set device=cpu")


def assigned_device(requested: str = "auto", *, stage: str = "this") -> str:
    """The torch device of this Ray worker (of ``stage``, named in errors): exactly what Ray gave it.

    'cpu' when it asked Ray for no GPU, whatever CUDA_VISIBLE_DEVICES says (Ray 2.60 leaves the variable as the
    node had it then), or when ``requested`` is 'cpu'; otherwise 'cuda:k' for its first assigned GPU, k its place in
    the CUDA view this process started with. A GPU Ray assigned but torch cannot use (a CPU wheel, a driver older
    than torch's CUDA) is a ConfigError (:func:`no_cuda_error`), never a silent CPU run; only where
    :data:`CPU_FOR_DECLARED_GPUS` is 1 (Ray's declared GPUs on a CPU machine) does device 'auto' then give 'cpu'.
    """
    global _CUDA_VIEW
    ids = [str(i) for i in ray.get_runtime_context().get_accelerator_ids().get("GPU", [])]
    if requested == "cpu" or not ids:
        return "cpu"  # never touches CUDA: a later GPU call in this worker still gets a clean view
    import torch

    if _CUDA_VIEW is None:
        env = os.environ.get("CUDA_VISIBLE_DEVICES")
        _CUDA_VIEW = [""] if env is None else [d.strip() for d in env.split(",") if d.strip()]
    if not torch.cuda.is_available():
        if requested == "auto" and os.environ.get(CPU_FOR_DECLARED_GPUS) == "1":
            return "cpu"
        raise no_cuda_error(stage=stage, requested=requested, gpu=ids[0],
                            node=ray.get_runtime_context().get_node_id())
    view = _CUDA_VIEW
    if view == [""]:
        index = int(ids[0])  # no CUDA_VISIBLE_DEVICES: torch numbers the node's GPUs as Ray does
    elif ids[0] in view:
        index = view.index(ids[0])
    else:
        raise RuntimeError(f"this worker process started CUDA seeing GPUs {','.join(view)} and Ray now assigns it GPU "
                           f"{ids[0]}, which it cannot reach; a GPU task must not reuse such a worker")
    return f"cuda:{index}"


def _set_threads() -> int:
    """torch threads = the CPUs Ray assigned to this worker (a reused worker may hold a stale count)."""
    import torch

    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 1.0)
    n = max(1, int(round(cpus)))
    torch.set_num_threads(n)
    os.environ["OMP_NUM_THREADS"] = str(n)
    return n


def one_stage_call(method):
    """A stage call (``train``, ``finetune``) waits for another one still running in the same actor: the driver sends
    a call again when the actor could not be reached, and the first may still be running there (a network blip, not
    a restart); the second then resumes from what the first finished instead of training beside it."""

    @functools.wraps(method)
    def one_at_a_time(self, *args, **kwargs):
        with self._stage_lock:
            return method(self, *args, **kwargs)

    return one_at_a_time


class _StageActor:
    """A training stage in an actor; ``progress()`` answers while ``train()`` runs (two concurrent calls)."""

    #: the stage's config section, named in errors
    STAGE = "training"

    def __init__(self, cfg_dict: dict):
        from ..tasks.config import from_dict

        self.cfg = from_dict(cfg_dict)
        # the stage trains on exactly what Ray gave the actor
        self.cfg.device = assigned_device(self.cfg.device, stage=self.STAGE)
        self.threads = _set_threads()
        self._progress: dict | None = None
        self._lock = threading.Lock()
        self._stage_lock = threading.Lock()  # one stage call at a time (one_stage_call)
        self._warnings: list[str] = []

    def _on_progress(self, p) -> None:
        with self._lock:
            self._progress = asdict(p)

    def _warn(self, message: str) -> None:
        with self._lock:
            self._warnings.append(message)

    def progress(self) -> dict | None:
        """The latest progress report (step, steps, loss, eta_s, terms)."""
        with self._lock:
            return dict(self._progress) if self._progress else None

    def take_warnings(self) -> list[str]:
        """Warnings since the last call (e.g. a corrupt checkpoint skipped)."""
        with self._lock:
            out, self._warnings = self._warnings, []
            return out

    def pid(self) -> int:
        """The worker process id (the fault-injection tests kill it)."""
        return os.getpid()

    def placement(self) -> dict:
        """Where this actor runs: its torch device, the GPU ids Ray assigned and CUDA_VISIBLE_DEVICES."""
        return placement(self.cfg.device)


@ray.remote(max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS, max_concurrency=2)
class TeacherActor(_StageActor):
    """Stage 1 for one teacher: trains (or resumes) into ``RUN/teachers/t<i>``, keeping the last checkpoints."""

    STAGE = "teacher"

    def __init__(self, cfg_dict: dict, index: int, out_dir: str, init: str | None = None):
        super().__init__(cfg_dict)
        self.index, self.out_dir, self.init = index, out_dir, init

    @one_stage_call
    def train(self, stop_after: int | None = None) -> dict:
        """Train to the configured step count from the newest valid checkpoint; returns the TrainResult as a dict."""
        from ..tasks.training.stages import train_teacher

        self.threads = _set_threads()  # in the thread that trains (a threaded actor runs calls off __init__'s)
        result = train_teacher(self.cfg, self.index, self.out_dir, init=self.init, on_progress=self._on_progress,
                               stop_after=stop_after, warn=self._warn)
        return asdict(result)


@ray.remote(max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS, max_concurrency=2)
class StudentActor(_StageActor):
    """Stage 2 (and the fine-tuning stages): trains on the Parquet shards into its stage folder."""

    STAGE = "student"

    @one_stage_call
    def train(self, shard_paths: list[str], init_checkpoint: str | None, out_dir: str,
              stage_hash: str | None = None, stop_after: int | None = None,
              shard_sha256: list[str] | None = None) -> dict:
        """Train (or resume) the student; with ``shard_sha256`` each shard is checked against it as it is read.
        Returns the TrainResult as a dict."""
        from ..tasks.training.stages import train_student

        self.threads = _set_threads()  # in the thread that trains (a threaded actor runs calls off __init__'s)
        result = train_student(self.cfg, shard_paths, init_checkpoint, out_dir, stage_hash=stage_hash,
                               on_progress=self._on_progress, stop_after=stop_after, warn=self._warn,
                               shard_sha256=shard_sha256)
        return asdict(result)

    @one_stage_call
    def finetune(self, init_checkpoint: str, out_dir: str, self_annotated: list[str] | None = None,
                 stage_hash: str | None = None) -> dict:
        """Supervised fine-tuning (or, with self-annotated shards, semi-supervised distillation)."""
        from ..tasks.training.stages import train_finetune

        self.threads = _set_threads()  # in the thread that trains (a threaded actor runs calls off __init__'s)
        result = train_finetune(self.cfg, init_checkpoint, out_dir, self_annotated=self_annotated,
                                stage_hash=stage_hash, on_progress=self._on_progress, warn=self._warn)
        return asdict(result)


def placement(device: str) -> dict:
    """{device, gpu_ids, cuda_visible_devices, cuda_initialized, node_id} of the calling worker (the placement tests
    and the GPU smoke check)."""
    import torch

    return {"device": device, "gpu_ids": [str(i) for i in ray.get_gpu_ids()],
            "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
            "cuda_initialized": bool(torch.cuda.is_initialized()),
            "node_id": ray.get_runtime_context().get_node_id()}


@ray.remote(max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS)
class LabelActor:
    """A labelling actor (one per GPU share or CPU share): loads and verifies the ensemble once, then labels the
    shards the driver feeds it one after another. Ray restarts it if it dies and retries the shard it was labelling
    (the restarted process loads the ensemble again); a shard is published only by its atomic rename."""

    def __init__(self, cfg_dict: dict, members: list[str]):
        from ..tasks.labels.labeling import ShardLabeller

        _set_threads()
        cfg_dict = dict(cfg_dict, device=assigned_device(cfg_dict.get("device", "auto"), stage="labels"))
        self.labeller = ShardLabeller(cfg_dict, members)

    def label(self, items: list[list], out_path: str, metadata: dict) -> dict:
        """Label one shard and write it atomically; its stats with this process's ``loads`` of every member."""
        _set_threads()
        return self.labeller.label(items, out_path, metadata)

    def pid(self) -> int:
        """The worker process id (the fault-injection tests kill it)."""
        return os.getpid()


def label_actors(cfg_dict: dict, members: list[str], *, count: int, num_cpus: float, num_gpus: float) -> list:
    """``count`` labelling actors with these resources each (more than the cluster holds wait in Ray's queue)."""
    return [LabelActor.options(num_cpus=num_cpus, num_gpus=num_gpus).remote(cfg_dict, members)
            for _ in range(count)]


@ray.remote(max_retries=0, max_calls=1)
def placement_task(requested: str = "auto") -> dict:
    """The placement of a task with the resources it was given (tests and the GPU smoke check), in a fresh worker
    (its CUDA query must not pin the view of a worker that later runs on another GPU)."""
    return placement(assigned_device(requested))


def kill(actors) -> None:
    """Free the actors' CPUs now (an actor holds its resources for life)."""
    for a in actors:
        try:
            ray.kill(a, no_restart=True)
        except Exception:  # already dead
            pass

