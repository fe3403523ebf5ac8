"""The driver: ``distillflow run`` = teachers → labels → student → (finetune → self-annotate → semi) → eval.

Each stage reads what the run directory already holds and does only what is missing, so rerunning any command
continues where it stopped:

- teachers: a finished teacher (``state.json`` finished, same stage hash) is skipped; an unfinished one resumes from
  its newest valid checkpoint; a larger ``--teachers`` trains only the new ones;
- labels: a shard is redone only when it is missing, fails its sha256 / schema check, or was made by another
  ensemble (fingerprint = hash of the member checkpoints' sha256); one whose size and mtime are those recorded at
  its last full check is kept unread (the plan itself is cached, keyed by the frames' sizes and mtimes);
- student / finetune: resume from their newest valid checkpoint; retrained when their labels changed;
- eval: cached per (model fingerprint, dataset).
"""

from __future__ import annotations

import argparse
import json
import time

import ray

from ..tasks.config import Config, config_hash, to_dict
from ..tasks.errors import ConfigError, DataError
from ..tasks.io import checkpoint as ckpt
from ..tasks.io.storage import RunFS
from ..tasks.preflight import check_inputs, init_teacher_index, preflight  # noqa: F401 (check_inputs, preflight: API)
from ..tasks.training import guards
from ..tasks.training.curves import read_metrics
from ..tasks.training.stages import (
    pretrain_config,
    pretrain_on,
    resolve_real_defaults,  # noqa: F401 (API)
    student_loss_floor,
    teacher_stage_hash,
    trained_start,
)
from . import actors, ddp
from .members import ensemble_members, members_report, teacher_init, teacher_start
from .progress import ProgressBoard
from .resources import check_cluster_resources, check_device_requests, plan_only, print_plan
from .rundir import RunDirectory
from .settings import (  # noqa: F401 (existing_run_config, resolve_config: API)
    existing_run_config,
    print_resolution,
    resolve_command,
    resolve_config,
    run_root,
)

MODELS = ("teacher0", "ensemble", "student", "finetuned")


def main(args: argparse.Namespace) -> int:
    """Entry of ``run`` and of the single-stage commands."""
    plan_for = getattr(args, "plan_for", None)
    # the one resolve step (with --plan-for: the config only, no data needed, no Ray): every config value,
    # cross-reference and input header fails here, before the run directory or Ray exist; on real frames the crops
    # follow their size and the teachers start from a pre-training, where the user left those values to the rules
    resolution = resolve_command(args, check=None if plan_for else args.command)
    cfg, defaults = resolution.config, list(resolution.lines)
    check_device_requests(cfg, args.command)  # from the config alone, so before Ray too
    print_resolution(resolution)
    if plan_for:  # the plan on a declared cluster shape: resources only
        return plan_only(cfg, args.command, plan_for=plan_for)
    if getattr(args, "dry_run", False):  # the capacity plan on the cluster: no run directory, no work
        return plan_only(cfg, args.command)
    root = run_root(args, cfg)
    # one writer per run directory: the lease is taken before anything is written there, and given back at the end
    with RunDirectory.lease(root, cfg, command=args.command):
        return _drive(args, cfg, root, defaults=defaults)


def _drive(args: argparse.Namespace, cfg: Config, root: str, *, defaults: list[str]) -> int:
    """The command on a run directory whose lease this driver holds; ``defaults``: the plan lines of
    :func:`tasks.training.resolve.resolve`."""
    board = ProgressBoard(enabled=not args.no_progress and ProgressBoard.interactive())
    run = RunDirectory.open(root, cfg, force=args.force, warn=board.warn)
    for i in range(cfg.teacher.count):  # a missing init checkpoint fails here, before Ray starts
        teacher_init(cfg, run, index=i, warn=board.warn)
    started = actors.init_ray(address=cfg.ray.address, num_cpus=cfg.ray.num_cpus, num_gpus=cfg.ray.num_gpus)
    try:
        # a stage no node can hold fails here, at once (a local Ray this command started gains no node: no wait)
        check_cluster_resources(cfg, args.command, log=board.warn, wait_s=0 if actors.started_local_ray() else None)
        print_plan(cfg, args.command)
        if args.command == "run":
            report = run_pipeline(cfg, run, board, allow_partial=args.allow_partial, defaults=defaults)
            print(run.format_results(report))
            for w in report["warnings"]:  # stderr: stdout holds the results
                board.warn(f"{guards.warning_heading(w)}: {w['message']}")
            print(f"report: {run.path('report.md')}")
        elif args.command == "teachers":
            stage_pretrain(cfg, run, board)
            print(json.dumps(stage_teachers(cfg, run, board), indent=2))
        elif args.command == "label":
            print(json.dumps(stage_labels(cfg, run, board, allow_partial=args.allow_partial,
                                          rewrite_old_formats=args.force), indent=2))
        elif args.command == "student":
            print(json.dumps(stage_student(cfg, run, board), indent=2))
        elif args.command == "finetune":  # preflight refused it when fine-tuning is off
            print(json.dumps(stage_finetune(cfg, run, board), indent=2))
    finally:
        board.close()
        if started:
            ray.shutdown()
    return 0


def run_pipeline(cfg: Config, run: RunDirectory, board: ProgressBoard, *, allow_partial: bool = False,
                 defaults: list[str] = ()) -> dict:
    """The whole graph; returns the report (also written to RUN/report.json and RUN/report.md); ``defaults``: the
    summary lines of :func:`tasks.training.resolve.resolve`, kept in the report."""
    t0 = time.perf_counter()
    stages = {"pretrain": stage_pretrain(cfg, run, board)} if pretrain_on(cfg) else {}
    stages["teachers"] = stage_teachers(cfg, run, board)
    stages["labels"] = stage_labels(cfg, run, board, allow_partial=allow_partial)
    stages["student"] = stage_student(cfg, run, board, allow_partial=allow_partial)
    if cfg.finetune.enabled:
        stages["finetune"] = stage_finetune(cfg, run, board)
    results, stages["eval"] = stage_eval(cfg, run, board)
    members = members_report(cfg, run)  # how much each teacher's members differ (the table's "members" row)
    report = {"preset": cfg.preset, "wall_s": round(time.perf_counter() - t0, 2), "stages": stages,
              "results": results, "config_hash": config_hash(cfg), "defaults": list(defaults), "members": members}
    report["recomputed"] = _recomputed(stages)
    report["warnings"] = [w for info in stages.values() if isinstance(info, dict) for w in info.get("warnings", [])]
    run.write_report(report)
    return report


def _recomputed(stages: dict) -> list[str]:
    """Which stages did any work in this invocation (empty on a rerun of a finished run)."""
    out = []
    for name, info in stages.items():
        if name == "teachers":
            if any(t["status"] != "reused" for t in info.values() if isinstance(t, dict)):
                out.append(name)
        elif name == "labels":
            if info.get("computed", 0):
                out.append(name)
        elif name == "eval":
            if info.get("computed", 0):
                out.append(name)
        elif info.get("status") not in ("reused", "skipped"):
            out.append(name)
    return out


# ---------------------------------------------------------------------------------------------------------------
# Stage 1: the teachers, N TeacherActors in parallel

def _stage_status(out_dir: str, expected_hash: str, *, warn=None) -> str:
    """'reused' (finished with this config and its final checkpoint intact), 'resume' (has checkpoints), or 'new'.

    A finished stage whose final checkpoint fails its sha256 check is not reused with an older one: it resumes from
    its newest valid checkpoint and recomputes the lost steps (``warn`` reports the skipped file).
    """
    from ..tasks.training.train import read_state

    state = read_state(out_dir, warn=warn)
    if state and state.get("finished") and state.get("config_hash") == expected_hash:
        found = ckpt.latest_valid_checkpoint(out_dir, warn=warn)
        if found is not None and found[0] >= int(state.get("steps", 0)):
            return "reused"
    return "resume" if ckpt.list_checkpoints(out_dir) else "new"


#: how long a call whose actor is unreachable waits for the restarted actor to answer before the run fails
RESTART_WAIT_S = 600.0


def _answers(actor, *, timeout_s: float) -> bool:
    """Whether an actor that could not be reached answers again (``pid()``) within ``timeout_s``; False when it is
    dead for good or still unreachable."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            ray.get(actor.pid.remote(), timeout=10)
            return True
        except ray.exceptions.ActorDiedError:
            return False
        except (ray.exceptions.ActorUnavailableError, ray.exceptions.GetTimeoutError):
            time.sleep(1.0)
    return False


class StageCall:
    """One stage call on an actor (``train`` or ``finetune`` with its arguments), sent at once.

    :func:`_follow` sends it again when the actor could not be reached: every stage call resumes from the newest
    valid checkpoint of its stage folder, so a second send continues the work instead of repeating it."""

    def __init__(self, actor, method: str, *args):
        self.actor, self.method, self.args = actor, method, args
        self.ref = self.send()

    def send(self):
        """Send the call (again); its new object ref."""
        self.ref = getattr(self.actor, self.method).remote(*self.args)
        return self.ref


def _follow(board: ProgressBoard, running: dict, calls: dict, *, retries: int = 0) -> dict:
    """Wait for the actors' stage calls (``{name: StageCall}``), feeding the progress bars; returns {name: result}.

    An actor is killed as soon as its call returns, so its CPUs go to actors still waiting for resources (more
    actors than CPUs queue in Ray and start one after another). Each actor has at most one progress probe in flight:
    one that is still being scheduled (or restarting after a crash) is simply not shown yet.

    A call that ends in ``ActorUnavailableError`` (its node was lost and Ray is restarting the actor, or the news of
    its death has not arrived yet; Ray's own retries can be spent while the actor restarts) is sent again once the
    actor answers a progress probe, up to ``retries`` times per call (``ray.max_failures``). An actor dead for good,
    or still unreachable after :data:`RESTART_WAIT_S`, fails the run with Ray's error.
    """
    results, probes, returning = {}, {}, {}  # returning: {name: (deadline, error)} until the actor answers again
    pending = {call.ref: name for name, call in calls.items()}
    resent = dict.fromkeys(calls, 0)
    try:
        while pending or returning:
            if pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            else:
                done = []
                time.sleep(0.5)
            for name, actor in running.items():
                if name not in results and name not in probes:
                    probes[name] = actor.progress.remote()
            ready, _ = ray.wait(list(probes.values()), num_returns=len(probes), timeout=0.2)
            for name, ref in list(probes.items()):
                if ref not in ready:
                    continue
                del probes[name]
                try:
                    p = ray.get(ref)
                    warnings = ray.get(running[name].take_warnings.remote(), timeout=5)
                except ray.exceptions.ActorDiedError:
                    if name in returning:
                        raise
                    continue  # its stage call reports the death
                except (ray.exceptions.GetTimeoutError, ray.exceptions.RayActorError):
                    continue  # restarting after a crash: it resumes from its checkpoint
                if name in returning:
                    del returning[name]
                    pending[calls[name].send()] = name
                for w in warnings:
                    board.warn(f"{name}: {w}")
                if p:
                    board.update(name, p)
            for deadline, err in returning.values():
                if time.monotonic() > deadline:
                    raise err
            for ref in done:
                name = pending.pop(ref)
                try:
                    results[name] = ray.get(ref)
                except ray.exceptions.ActorUnavailableError as err:
                    if resent[name] >= retries:
                        raise
                    resent[name] += 1
                    returning[name] = (time.monotonic() + RESTART_WAIT_S, err)
                    board.warn(f"{name}: its actor could not be reached; the call is sent again when the actor "
                               f"answers (resend {resent[name]} of {retries}, ray.max_failures)")
                    continue
                probes.pop(name, None)
                actors.kill([running[name]])
                board.finish(name)
    finally:
        actors.kill(running.values())
    return results


def launch_teachers(cfg: Config, run: RunDirectory, board: ProgressBoard, *, label: str = "") -> tuple:
    """Start a TeacherActor for every missing or unfinished teacher (finished ones are reused).

    Returns ``(info, running, calls)`` for :func:`collect_teachers`; ``label`` prefixes the names (several run
    directories training at once, as in ``distillflow ablate``).
    """
    info, running, calls = {}, {}, {}
    for i in range(cfg.teacher.count):
        init = teacher_start(cfg, run, index=i, warn=board.warn)  # each its own with teacher.init_checkpoint's {index}
        expected = teacher_stage_hash(cfg, init=init, index=i)
        out = run.teacher_dir(i)
        run.retire_if_stale(out, expected)
        status = _stage_status(out, expected, warn=lambda m, i=i: board.warn(f"{label}t{i}: {m}"))
        if status == "reused":
            info[f"t{i}"] = {"status": "reused", "steps": cfg.teacher.steps}
            continue
        actor = ddp.teacher_actor(cfg, i, out, init)  # one actor, or a Ray Train job of teacher.workers
        running[f"{label}t{i}"] = actor
        calls[f"{label}t{i}"] = StageCall(actor, "train")
        board.add(f"{label}t{i}", total=cfg.teacher.steps,
                  desc=f"teacher {label}t{i}{ddp.on_workers(cfg.teacher.workers)}")
        info[f"t{i}"] = {"status": "resumed" if status == "resume" else "trained", "workers": cfg.teacher.workers}
    return info, running, calls


def collect_teachers(board: ProgressBoard, launched: list[tuple[str, tuple]], *, retries: int = 0) -> None:
    """Follow the teachers of one or more :func:`launch_teachers` calls to the end, filling in their info."""
    running, calls, where = {}, {}, {}
    for label, (info, r, c) in launched:
        running.update(r)
        calls.update(c)
        where.update({name: (info, name[len(label):]) for name in r})
    for name, result in _follow(board, running, calls, retries=retries).items():
        info, key = where[name]
        info[key].update(steps=result["step"], wall_s=round(result["wall_s"], 2),
                         resumed_from=result["resumed_from"], last_loss=result["last_loss"],
                         skipped_steps=result["skipped_steps"])


def stage_teachers(cfg: Config, run: RunDirectory, board: ProgressBoard) -> dict:
    """Train the missing or unfinished teachers in parallel; finished ones are reused."""
    launched = launch_teachers(cfg, run, board)
    collect_teachers(board, [("", launched)], retries=cfg.ray.max_failures)
    info = launched[0]
    warmup = int(round(cfg.teacher.warmup_fraction * cfg.teacher.steps))
    findings, advice = [], guards.what_to_try(cfg)
    started_trained = trained_start(cfg)
    for i in range(cfg.teacher.count):
        lines, stage = read_metrics(RunFS.open(run.teacher_dir(i))), f"teachers: t{i}"
        findings += [guards.check_loss_fell(lines, stage=stage, warmup_steps=warmup, min_drop=cfg.guards.min_loss_drop,
                                            trained_start=started_trained, advice=advice),
                     guards.check_flow_collapsed(lines, stage=stage, min_flow_px=cfg.guards.min_flow_px, advice=advice)]
        phase = guards.occlusion_phase(lines, warmup_steps=warmup)
        if phase is not None:  # the report's stage table: what the occlusion-aware phase saw
            info[f"t{i}"].update(occ_checked=round(phase["occluded"], 4), occ_maps_dropped=round(phase["dropped"], 4))
        if cfg.teacher.occlusion:
            findings.append(guards.check_occlusion_ran(
                lines, stage=stage, warmup_steps=warmup, max_dropped=cfg.guards.max_dropped_masks,
                max_occluded=cfg.teacher.max_occluded, advice=guards.occlusion_advice(cfg)))
    return _guarded(cfg, board, info, findings)


def stage_pretrain(cfg: Config, run: RunDirectory, board: ProgressBoard) -> dict:
    """The synthetic pre-training the teachers start from (``teacher.pretrain``): one teacher of the demo's recipe in
    RUN/pretrain, reused when finished with the same recipe, resumed from its newest valid checkpoint otherwise."""
    if not pretrain_on(cfg):
        return {"status": "skipped"}
    pre = pretrain_config(cfg)
    out, expected = run.stage_dir("pretrain"), teacher_stage_hash(pre)
    run.retire_if_stale(out, expected)
    status = _stage_status(out, expected, warn=lambda m: board.warn(f"pretrain: {m}"))
    info = {"status": "reused", "steps": pre.teacher.steps}
    if status != "reused":
        actor = ddp.teacher_actor(pre, 0, out, None)
        board.add("pretrain", total=pre.teacher.steps,
                  desc="synthetic pre-training" + ddp.on_workers(pre.teacher.workers))
        result = _follow(board, {"pretrain": actor}, {"pretrain": StageCall(actor, "train")},
                         retries=cfg.ray.max_failures)["pretrain"]
        info = {"status": "resumed" if status == "resume" else "trained", "steps": result["step"],
                "wall_s": round(result["wall_s"], 2), "last_loss": result["last_loss"]}
    lines = read_metrics(RunFS.open(out))
    warmup = int(round(pre.teacher.warmup_fraction * pre.teacher.steps))
    advice = guards.what_to_try(cfg, stage="pretrain")
    return _guarded(cfg, board, info, [
        guards.check_loss_fell(lines, stage="pretrain", warmup_steps=warmup, min_drop=cfg.guards.min_loss_drop,
                               advice=advice),
        guards.check_flow_collapsed(lines, stage="pretrain", min_flow_px=cfg.guards.min_flow_px, advice=advice)])


def _guarded(cfg: Config, board: ProgressBoard, info: dict, findings: list) -> dict:
    """``info`` with the stage's degenerate-training findings (tasks/training/guards.py) warned of and listed under
    ``warnings``; raises when ``guards.on_degenerate`` is ``stop`` and there is one."""
    found = [f for f in findings if f is not None]
    if found:
        info["warnings"] = guards.act(found, on_degenerate=cfg.guards.on_degenerate, warn=board.warn)
    return info


# ---------------------------------------------------------------------------------------------------------------
# Pseudo-labels: long-lived labelling actors, fed shard after shard

def stage_labels(cfg: Config, run: RunDirectory, board: ProgressBoard, *, allow_partial: bool = False,
                 rewrite_old_formats: bool = False) -> dict:
    """Pseudo-label the training data with the teacher ensemble (last checkpoints of every teacher);
    ``rewrite_old_formats`` (``distillflow label --force``): valid shards of an older format are rewritten too."""
    members = ensemble_members(cfg, run, allow_partial=allow_partial)
    return label_with(cfg, run, board, members=members, folder=run.path("labels"), desc="pseudo-labels",
                      rewrite_old_formats=rewrite_old_formats)


def label_with(cfg: Config, run: RunDirectory, board: ProgressBoard, *, members: list[str], folder: str,
               desc: str, rewrite_old_formats: bool = False) -> dict:
    """Write the shards under ``folder`` that are missing, corrupt, made by another ensemble or with another
    ``labels.frames`` (or, with ``rewrite_old_formats``, in an older format); keep the rest (format 1 included).

    The plan comes from the frames' headers and is cached in ``folder`` (tasks.labels.labeling.cached_plan); a shard the
    manifest records done is kept without reading it when its size and mtime are those recorded after its last full
    check, else it is validated in full (sha256, schema, fingerprint) and recorded again."""
    from ..tasks.labels.labeling import cached_plan, shard_metadata
    from ..tasks.labels.shards import (
        FORMAT_VERSION,
        READABLE_FORMATS,
        shard_stats,
        unchanged_since_checked,
        validate_shard,
    )

    t0 = time.perf_counter()
    fingerprint = ckpt.checkpoint_fingerprint(members)
    plan, plan_reused = cached_plan(cfg.train_data, shard_size=cfg.labels.shard_size, folder=run.fs.sub_at(
        run.fs.resolve(folder)))
    manifest = run.read_manifest(folder)
    metadata = shard_metadata(cfg, members, fingerprint)
    old = {s["name"]: s for s in manifest.get("shards", [])} if manifest.get("fingerprint") == fingerprint else {}
    formats = (FORMAT_VERSION,) if rewrite_old_formats else READABLE_FORMATS
    stats = shard_stats(folder, fs=run.fs)
    shards, todo, verified = [], [], 0
    for k, items in enumerate(plan):
        name = f"part-{k:05d}.parquet"
        path = run.child(folder, name)
        prev = old.get(name)
        if prev and prev.get("status") == "done" and prev.get("items") == items and name in stats:
            if unchanged_since_checked(prev, stats[name], expected_frames=cfg.labels.frames, formats=formats):
                shards.append(prev)
                continue
            problems = validate_shard(path, expected_sha256=prev.get("sha256"), expected_fingerprint=fingerprint,
                                      expected_frames=cfg.labels.frames, formats=formats)
            verified += 1
            if not problems:
                shards.append(_checked(prev, path, run, frames=cfg.labels.frames))
                continue
            board.warn(f"{desc}: shard {path} is invalid ({'; '.join(problems)}); recomputing it")
        shards.append({"name": name, "items": items, "status": "pending"})
        todo.append(k)
    manifest = {"fingerprint": fingerprint, "members": json.loads(metadata["distillflow.members"]),
                "alpha1": cfg.alpha1, "alpha2": cfg.alpha2, "shards": shards}
    run.write_manifest(folder, manifest)
    run.remove_stale_shards(folder, keep={s["name"] for s in shards})

    board.add(desc, total=len(plan), desc=desc, initial=len(plan) - len(todo))
    loads = _label_shards(cfg, run, board, members=members, folder=folder, desc=desc, manifest=manifest,
                          todo=todo, metadata=metadata) if todo else {}
    board.finish(desc)
    info = {"shards": len(plan), "computed": len(todo), "reused": len(plan) - len(todo), "members": len(members),
            "fingerprint": fingerprint, "plan_reused": plan_reused, "verified_in_full": verified,
            "wall_s": round(time.perf_counter() - t0, 2)}
    if loads:
        # checkpoint loads of each member by each labelling actor process: 1 (a restarted actor's process loads
        # again and counts on its own)
        info["actors"] = len(loads)
        info["checkpoint_loads_per_member"] = max(n for per in loads.values() for n in per.values())
    g, advice = cfg.guards, guards.what_to_try(cfg)
    return _guarded(cfg, board, info, [
        guards.check_label_flow(shards, stage=desc, min_flow_px=g.min_flow_px, advice=advice),
        guards.check_confident_share(shards, stage=desc, margin=g.confident_margin, advice=advice)])


def _checked(entry: dict, path: str, run: RunDirectory, *, frames: str, format_version: str | None = None) -> dict:
    """``entry`` recording the shard's size and mtime now (just checked or written), its format and frames mode."""
    from ..tasks.io.storage import split_location
    from ..tasks.labels.shards import shard_metadata as read_footer

    folder, name = split_location(path)
    stat = _shard_stat(run, folder, name)
    version = format_version or read_footer(path, fs=run.fs).get("format")
    return dict(entry, bytes=stat["bytes"], mtime_ns=stat["mtime_ns"], format=version, frames=frames)


def _shard_stat(run: RunDirectory, folder: str, name: str) -> dict:
    """{"bytes", "mtime_ns"} of one shard (a stat; no byte read)."""
    import pyarrow.fs as pafs

    info = run.fs.filesystem.get_file_info(run.fs.fs_path(run.child(folder, name)))
    if info.type != pafs.FileType.File:
        raise DataError(f"shard {run.child(folder, name)} vanished right after it was written or checked; check "
                        f"that no other process deletes files in {folder}, then rerun")
    return {"bytes": int(info.size), "mtime_ns": int(info.mtime_ns or 0)}


def _label_shards(cfg: Config, run: RunDirectory, board: ProgressBoard, *, members: list[str], folder: str,
                  desc: str, manifest: dict, todo: list[int], metadata: dict) -> dict:
    """Label the shards ``todo`` on long-lived labelling actors (as many as ``labels.max_in_flight``, the shards and
    the cluster allow), feeding each idle actor the next shard; returns {actor: {member: loads}}.

    An actor that dies is restarted by Ray, which retries its shard there; one that could not be reached (its node
    lost while Ray's retries ran out) labels the shard again once it answers, up to ``ray.max_failures`` times; one
    that cannot be restarted any more hands its shard back to the queue for the others (the run fails only when none
    is left)."""
    from ..tasks.labels.shards import FORMAT_VERSION
    from .resources import cluster_room

    shards = manifest["shards"]
    ask = {"CPU": float(cfg.labels.num_cpus), "GPU": float(cfg.labels.num_gpus)}
    count = max(1, min(cfg.labels.max_in_flight, len(todo), cluster_room(ask)))
    pool = actors.label_actors(to_dict(cfg), members, count=count, num_cpus=cfg.labels.num_cpus,
                               num_gpus=cfg.labels.num_gpus)
    queue, busy, loads = list(todo), {}, {}
    idle, strikes = list(range(count)), [0] * count
    try:
        while queue or busy:
            while queue and idle:
                a, k = idle.pop(0), queue.pop(0)
                busy[pool[a].label.remote(shards[k]["items"], run.child(folder, shards[k]["name"]), metadata)] = (a, k)
            done, _ = ray.wait(list(busy), num_returns=1)
            for ref in done:
                a, k = busy.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayActorError as err:
                    queue.insert(0, k)
                    if isinstance(err, ray.exceptions.ActorUnavailableError) and strikes[a] < cfg.ray.max_failures \
                            and _answers(pool[a], timeout_s=RESTART_WAIT_S):
                        strikes[a] += 1  # restarted (its node was lost): it labels the shard again
                        idle.append(a)
                        continue
                    if not idle and not busy:
                        raise
                    # this actor is gone for good: another labels the shard
                    board.warn(f"{desc}: a labelling actor died for good; shard {shards[k]['name']} goes to another")
                    continue
                loads[a] = result.get("loads", {})
                path = run.child(folder, shards[k]["name"])
                shards[k].update(status="done", sha256=result["sha256"], rows=result["rows"],
                                 confident_fw=result["confident_fw"], flow_px=result["flow_px"])
                shards[k].update(_checked(shards[k], path, run, frames=cfg.labels.frames,
                                          format_version=FORMAT_VERSION))
                if shards[k]["bytes"] != result["bytes"]:
                    raise DataError(f"shard {path} has {shards[k]['bytes']} bytes on the storage, but "
                                    f"{result['bytes']} were written; check the storage, then rerun")
                run.write_manifest(folder, manifest)
                board.advance(desc)
                idle.append(a)
    finally:
        actors.kill(pool)
    return loads


# ---------------------------------------------------------------------------------------------------------------
# Stage 2: the student actor

def _train_in_actor(cfg: Config, board: ProgressBoard, name: str, total: int, method: str, *call_args) -> dict:
    # stage 2 on student.workers (a Ray Train job when > 1); fine-tuning in one actor with its own resources
    workers = cfg.student.workers if method == "train" else 1
    actor = ddp.student_actor(cfg, workers=workers, stage=cfg.student if method == "train" else cfg.finetune)
    board.add(name, total=total, desc=name + ddp.on_workers(workers))
    try:
        return _follow(board, {name: actor}, {name: StageCall(actor, method, *call_args)},
                       retries=cfg.ray.max_failures)[name]
    finally:
        actors.kill([actor])


def _invalid_shards(run: RunDirectory, manifest: dict, *, frames: str | None = None) -> list[str]:
    """One line per shard of a label manifest that is missing or fails its sha256 / schema / fingerprint check (or,
    given ``frames``, stores its frames otherwise)."""
    from ..tasks.labels.shards import validate_shard

    bad = []
    for s in manifest.get("shards", []):
        path = run.path("labels", s["name"])
        problems = validate_shard(path, expected_sha256=s.get("sha256"),
                                  expected_fingerprint=manifest.get("fingerprint"), expected_frames=frames)
        if problems:
            bad.append(f"{path} ({'; '.join(problems)})")
    return bad


def stage_student(cfg: Config, run: RunDirectory, board: ProgressBoard, *, allow_partial: bool = False) -> dict:
    """Train (or resume) the student on the finished shards, starting from teacher t0's final weights.

    Every shard is revalidated first (the sha256 the manifest recorded, the schema, the ensemble fingerprint): an
    invalid one is relabelled, with a warning, before the student starts, and the actor checks each shard's sha256
    again as it reads it, so the student never trains on a tampered or damaged shard.
    """
    manifest = run.read_manifest(run.path("labels"))
    if not manifest.get("shards") or any(s.get("status") != "done" for s in manifest["shards"]):
        raise ConfigError(f"the pseudo-labels in {run.path('labels')} are incomplete; run `distillflow label` first")
    expected = config_hash(cfg, section="student") + ":" + manifest["fingerprint"][:16]
    out = run.stage_dir("student")
    run.retire_if_stale(out, expected)
    status = _stage_status(out, expected, warn=lambda m: board.warn(f"student: {m}"))
    if status == "reused":
        return _guarded(cfg, board, {"status": "reused", "steps": cfg.student.steps}, _student_guards(cfg, out))
    bad = _invalid_shards(run, manifest, frames=cfg.labels.frames)
    if bad:
        for line in bad:
            board.warn(f"student: shard {line} failed its check before training; relabelling it")
        stage_labels(cfg, run, board, allow_partial=allow_partial)  # recomputes exactly the invalid shards
        manifest = run.read_manifest(run.path("labels"))
        bad = _invalid_shards(run, manifest, frames=cfg.labels.frames)
        if bad:
            raise DataError(f"pseudo-label shards still fail their check after relabelling: {'; '.join(bad)}; "
                            f"check the disk, delete {run.path('labels')} and rerun `distillflow run`")
    init = run.final_checkpoint(run.teacher_dir(init_teacher_index(cfg)))
    shard_paths = [run.path("labels", s["name"]) for s in manifest["shards"]]
    shard_sha256 = [s["sha256"] for s in manifest["shards"]]
    result = _train_in_actor(cfg, board, "student", cfg.student.steps, "train", shard_paths, init, out,
                             expected, None, shard_sha256)
    info = {"status": "resumed" if status == "resume" else "trained", "steps": result["step"],
            "workers": cfg.student.workers,
            "wall_s": round(result["wall_s"], 2), "data_wait_s": round(result["data_wait_s"], 3),
            "last_loss": result["last_loss"], "init_from": init}
    return _guarded(cfg, board, info, _student_guards(cfg, out))


def _student_guards(cfg: Config, out: str) -> list:
    """The student's guards on its metrics.jsonl: its flow collapsed, its loss at the floor of an exact copy."""
    lines = read_metrics(RunFS.open(out))
    floor = student_loss_floor(cfg)
    advice = guards.what_to_try(cfg)
    found = [guards.check_flow_collapsed(lines, stage="student", min_flow_px=cfg.guards.min_flow_px, advice=advice)]
    if floor is not None:
        found.append(guards.check_loss_not_zero(lines, stage="student", min_loss=cfg.guards.min_student_loss,
                                                floor=floor, advice=advice))
    return found


def stage_finetune(cfg: Config, run: RunDirectory, board: ProgressBoard) -> dict:
    """Supervised fine-tuning of the student on labelled data; with ``finetune.semi_supervised``, then
    self-annotate the raw training data with the fine-tuned model and train on it mixed with the labelled pairs."""
    init = run.final_checkpoint(run.stage_dir("student"))
    info = {}
    for name, enabled in (("finetune", True), ("semi", cfg.finetune.semi_supervised)):
        if not enabled:
            continue
        out = run.stage_dir(name)
        expected = config_hash(cfg, section="finetune") + ":" + ckpt.checkpoint_fingerprint([init])[:16]
        self_annotated = None
        if name == "semi":
            labels = label_with(cfg, run, board, members=[init], folder=run.path("semi", "labels"),
                                desc="self-annotation")
            info["self_annotation"] = labels
            manifest = run.read_manifest(run.path("semi", "labels"))
            self_annotated = [run.path("semi", "labels", s["name"]) for s in manifest["shards"]]
            expected += ":" + labels["fingerprint"][:16]
        run.retire_if_stale(out, expected)
        status = _stage_status(out, expected, warn=lambda m, name=name: board.warn(f"{name}: {m}"))
        if status == "reused":
            info[name] = {"status": "reused"}
        else:
            steps = cfg.finetune.steps if name == "finetune" else cfg.finetune.semi_steps
            result = _train_in_actor(cfg, board, name, steps, "finetune", init, out, self_annotated, expected)
            info[name] = {"status": "resumed" if status == "resume" else "trained", "steps": result["step"],
                          "wall_s": round(result["wall_s"], 2), "last_loss": result["last_loss"]}
        init = run.final_checkpoint(out)
    info["status"] = "reused" if all(v.get("status") == "reused" for k, v in info.items()
                                     if k in ("finetune", "semi")) else "trained"
    return info


# ---------------------------------------------------------------------------------------------------------------
# Evaluation of every model on every benchmark

def stage_eval(cfg: Config, run: RunDirectory, board: ProgressBoard) -> tuple[list, dict]:
    """Evaluate teacher0, the ensemble, the student (and the fine-tuned model) on ``cfg.eval_data``."""
    from .evaluation import evaluate_models

    return evaluate_models(cfg, run, board)
