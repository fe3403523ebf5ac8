"""Pseudo-labelling of one shard (the body of a Ray task) and the shard plan, as plain single-process Python."""

from __future__ import annotations

import json
import time
from collections import defaultdict
from typing import Sequence

import numpy as np

from distillflow.tasks.config import Config, config_hash, from_dict
from distillflow.tasks.datasets import open_dataset
from distillflow.tasks.errors import DataError
from distillflow.tasks.pseudo_label import label_samples, load_members
from distillflow.tasks.train import choose_device


def plan_shards(specs: Sequence[str], *, shard_size: int) -> list[list[list]]:
    """Split the pairs of ``specs`` into shards of at most ``shard_size`` pairs of one image size.

    Each item is ``[spec, index, sample_id]``; the plan is deterministic in the data, so a rerun finds the same
    shards.
    """
    groups: dict[tuple[int, int], list[list]] = defaultdict(list)
    order: list[tuple[int, int]] = []
    for spec in specs:
        ds = open_dataset(spec)
        ids = ds.sample_ids()
        for i, sid in enumerate(ids):
            s = ds.images(i)
            size = (s.height, s.width)
            if size not in groups:
                order.append(size)
            groups[size].append([spec, i, sid])
    plan = []
    for size in order:
        items = groups[size]
        plan.extend(items[k:k + shard_size] for k in range(0, len(items), shard_size))
    return plan


def member_name(location: str) -> str:
    """``t0/ckpt-00000100.pt`` for a member checkpoint (its teacher folder and file name; path or URI)."""
    from distillflow.tasks.storage import split_location

    folder, name = split_location(location)
    return split_location(folder)[1] + "/" + name


def shard_metadata(cfg: Config, members: Sequence[str], fingerprint: str) -> dict[str, str]:
    """The Parquet key-value metadata of every shard labelled by ``members`` (DESIGN §2; checked on read); the writer
    adds the format, the quantisation grids and the counts of clipped values."""
    return {"distillflow.ensemble_fingerprint": fingerprint,
            "distillflow.config_hash": config_hash(cfg, section="labels"),
            "distillflow.alpha1": str(cfg.alpha1), "distillflow.alpha2": str(cfg.alpha2),
            "distillflow.members": json.dumps([member_name(m) for m in members]),
            "distillflow.frames": cfg.labels.frames}


def label_shard(cfg_dict: dict, members: Sequence[str], items: Sequence[Sequence], out_path: str,
                metadata: dict) -> dict:
    """Load the ensemble once, label ``items`` and write one Parquet shard atomically; returns its stats."""
    from distillflow.tasks.shards import write_shard

    t0 = time.perf_counter()
    cfg = from_dict(cfg_dict)
    device = choose_device(cfg.device)
    ensemble = load_members(members, device=device, reuse=True)  # a worker's next shard skips the load
    t_load = time.perf_counter() - t0
    datasets = {}
    samples = []
    for spec, index, sample_id in items:
        if spec not in datasets:
            datasets[spec] = open_dataset(spec)
        s = datasets[spec].images(int(index))
        if s.sample_id != sample_id:
            raise DataError(f"dataset {spec} changed since the shard plan was made: item {index} is now "
                            f"{s.sample_id}, the plan says {sample_id}; rerun with --force to replan the labels")
        samples.append(s)
    t1 = time.perf_counter()
    rows = label_samples(ensemble, samples, device=device, alpha1=cfg.alpha1, alpha2=cfg.alpha2)
    for row, (spec, index, _) in zip(rows, items):  # where a reader finds the frames (labels.frames = reference)
        row["source"], row["sample_index"] = spec, int(index)
    t_label = time.perf_counter() - t1
    t2 = time.perf_counter()
    info = write_shard(out_path, rows, metadata=metadata)
    # the degenerate-training guards read these (tasks/guards.py): confident share, mean |flow| of the ensemble
    confident = sum(float(r["conf_fw"].mean()) for r in rows) / max(1, len(rows))
    flow_px = sum(float(np.hypot(r["flow_fw"][..., 0], r["flow_fw"][..., 1]).mean()) for r in rows) / max(1, len(rows))
    return dict(info, load_s=t_load, label_s=t_label, write_s=time.perf_counter() - t2,
                total_s=time.perf_counter() - t0,
                confident_fw=confident, flow_px=flow_px, members=len(members))
