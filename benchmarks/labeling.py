"""labeling: the ensemble labelling of one shard against the bare forward passes of its members."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from benchmarks.harness import (BenchSettings, demo_config, interleave, log, median, synthetic_spec)

# ---------------------------------------------------------------------------------------------------------------
# labeling: the ensemble labelling of one shard against the bare forward passes of its members

def make_checkpoints(folder: str | Path, *, teachers: int, members_per_teacher: int, width: float,
                     arch: str = "irr_pwc", seed: int = 0) -> list[str]:
    """Save ``teachers × members_per_teacher`` freshly built networks as real checkpoints (t<i>/ckpt-<k>.pt)."""
    from models import build_model
    from tasks.checkpoint import save_checkpoint

    paths = []
    for t in range(teachers):
        for k in range(members_per_teacher):
            torch.manual_seed(seed + 1000 * t + k)
            model = build_model(arch, width=width)
            optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
            extra = {"arch": arch, "width": width, "input_norm": "unit", "stage": "teacher", "teacher": t,
                     "step": k + 1}
            paths.append(save_checkpoint(Path(folder) / f"t{t}", k + 1, model=model, optimizer=optimizer,
                                         extra=extra, keep=members_per_teacher))
    return [str(p) for p in paths]


def read_flow_column(path: str | Path, column: str) -> np.ndarray:
    """A shard's tensor column as an N×… ndarray, read with plain pyarrow (no project code)."""
    import pyarrow.parquet as pq

    return pq.read_table(str(path)).column(column).combine_chunks().to_numpy_ndarray()


def bench_labeling(settings: BenchSettings, *, device: torch.device, workdir: str | Path) -> tuple[dict, dict]:
    """Pairs/s of tasks.labeling.label_shard, its overhead over the members' bare forward passes, shard bytes per
    pair and the float32 round trip. Returns (results, {"shards", "sha256", "members", "config"}) for the student
    benchmark.

    Rounds interleave: ``label`` (label_shard in a process that labelled before: members reused), ``load`` (loading
    the members afresh) and ``pure`` (the same forward passes on prepared tensors). A worker's first shard costs
    label + load.
    """
    from tasks.checkpoint import checkpoint_fingerprint
    from tasks.config import to_dict
    from tasks.datasets import open_dataset
    from tasks.infer import to_tensor
    from tasks.labeling import label_shard, plan_shards, shard_metadata
    from tasks.pseudo_label import forget_reused_members, label_samples, load_members
    from tasks.shards import write_shard
    from tasks.train import predict_pair

    workdir = Path(workdir)
    spec = synthetic_spec(n=settings.label_pairs, size=settings.label_size)
    cfg = demo_config(["train_data=" + json.dumps([spec]), f"model.width={settings.label_width}",
                        f"labels.shard_size={settings.label_pairs}",
                        f"labels.members_per_teacher={settings.label_members_per_teacher}"])
    cfg_dict = to_dict(cfg)
    members = make_checkpoints(workdir / "teachers", teachers=settings.label_teachers,
                               members_per_teacher=settings.label_members_per_teacher, width=settings.label_width)
    items = plan_shards(cfg.train_data, shard_size=settings.label_pairs)[0]
    metadata = shard_metadata(cfg, members, checkpoint_fingerprint(members))

    # the reference: the same forward passes (every member on every pair, fw + bw batched), nothing else
    loaded = load_members(members, device=device)
    dataset = open_dataset(spec)
    samples = [dataset[int(i)] for _, i, _ in items]
    tensors = [(to_tensor(s.img1, device), to_tensor(s.img2, device)) for s in samples]

    def pure() -> None:
        with torch.no_grad():
            for a, b in tensors:
                for model, extra in loaded:
                    predict_pair(model, a, b, input_norm=extra.get("input_norm", "unit"), both=True)

    shards: list[str] = []
    stats: list[dict] = []

    def label() -> None:
        path = workdir / "labels" / f"part-{len(shards):05d}.parquet"
        stats.append(label_shard(cfg_dict, members, items, str(path), metadata))
        shards.append(str(path))

    def load() -> None:
        # the loading a worker's first shard pays, timed on a separate copy: the copy label_shard reuses stays warm
        # (timed on the reused one, every other 'label' round ran on freshly built modules and paid their first-call
        # set-up, which a worker pays once, not per shard)
        load_members(members, device=device, reuse=False)

    log(f"labeling: {len(members)} members × {len(items)} pairs {settings.label_size[0]}x{settings.label_size[1]}, "
        f"{settings.repeats} rounds")
    times = interleave({"label": label, "load": load, "pure": pure}, repeats=settings.repeats, device=device)
    rounds = range(settings.repeats)
    # overhead = (labelling time − pure model time) / pure model time, per round, median
    overhead = median([(times["label"][i] - times["pure"][i]) / times["pure"][i] for i in rounds])
    first = median([(times["label"][i] + times["load"][i] - times["pure"][i]) / times["pure"][i] for i in rounds])

    # float32 round trip through Parquet, read back with plain pyarrow (two pairs are enough)
    few = samples[:2]
    rows = label_samples(loaded, few, device=device, alpha1=cfg.alpha1, alpha2=cfg.alpha2)
    roundtrip_path = workdir / "labels-roundtrip" / "part-00000.parquet"
    write_shard(str(roundtrip_path), rows, metadata=metadata)
    err = 0.0
    for column in ("flow_fw", "flow_bw", "spread_fw", "spread_bw"):
        stored = read_flow_column(roundtrip_path, column)
        err = max(err, float(np.abs(stored.astype(np.float64) - np.stack([r[column] for r in rows])).max()))
    relabel = max(float(np.abs(read_flow_column(shards[-1], c)[:len(few)] - np.stack([r[c] for r in rows])).max())
                  for c in ("flow_fw", "flow_bw"))
    last = stats[-1]
    results = {
        "members": len(members), "width": settings.label_width, "pairs": len(items),
        "size": list(settings.label_size),
        "pairs_per_s": len(items) / median(times["label"]),
        "label_shard_s": median(times["label"]), "pure_model_s": median(times["pure"]),
        "load_members_s": median(times["load"]),
        "overhead_vs_inference": overhead,
        "overhead_first_shard": first,
        "bytes_per_pair": last["bytes"] / last["rows"],
        "roundtrip_max_abs_err": err,
        "shard_vs_direct_max_abs_diff": relabel,
    }
    forget_reused_members()
    return results, {"shards": shards, "sha256": [s["sha256"] for s in stats], "members": members, "config": cfg}


