"""labeling: the ensemble labelling of one shard against the bare forward passes of its members."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import torch

from ..models import build_model
from ..tasks.config import to_dict
from ..tasks.data.datasets import open_dataset
from ..tasks.infer import to_tensor
from ..tasks.io.checkpoint import checkpoint_fingerprint, load_counts, save_checkpoint
from ..tasks.io.modelfile import DEFAULT_LEVELS, network_options
from ..tasks.labels.labeling import ShardLabeller, pairs_per_batch, plan_shards, shard_metadata
from ..tasks.labels.pseudo_label import forget_reused_members, label_samples, load_members
from ..tasks.labels.shards import flow_spread, tensor_values, write_shard
from ..tasks.runtime import predict_pair
from .harness import BenchSettings, demo_config, interleave, log, median, synthetic_spec

# ---------------------------------------------------------------------------------------------------------------
# labeling: the ensemble labelling of one shard against the bare forward passes of its members

def make_checkpoints(folder: str | Path, *, teachers: int, members_per_teacher: int, width: float,
                     arch: str = "irr_pwc", seed: int = 0, levels: int | None = None) -> list[str]:
    """Save ``teachers × members_per_teacher`` freshly built networks as real checkpoints (t<i>/ckpt-<k>.pt);
    ``levels``: the irr_pwc's pyramid levels (default: the demo preset's, so a demo config can start from them)."""
    if levels is None:
        levels = demo_config([]).model.levels if arch == "irr_pwc" else DEFAULT_LEVELS
    options = network_options({"levels": levels})
    paths = []
    for t in range(teachers):
        for k in range(members_per_teacher):
            torch.manual_seed(seed + 1000 * t + k)
            model = build_model(arch, width=width, **options)
            optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
            extra = {"arch": arch, "width": width, **options, "input_norm": "unit", "stage": "teacher",
                     "teacher": t, "step": k + 1}
            paths.append(save_checkpoint(Path(folder) / f"t{t}", k + 1, model=model, optimizer=optimizer,
                                         extra=extra, keep=members_per_teacher))
    return [str(p) for p in paths]


def read_flow_column(path: str | Path, column: str) -> np.ndarray:
    """A shard's tensor column as an N×… float ndarray in pixels: formats 2 and 3 store flows in 1/flow_scale px
    and spreads in 1/spread_scale px."""
    import pyarrow.parquet as pq

    table = pq.read_table(str(path))
    values = tensor_values(table, column)
    meta = table.schema.metadata or {}
    key = b"distillflow.flow_scale" if column.startswith("flow") else b"distillflow.spread_scale"
    if column.startswith("conf") or key not in meta:
        return values
    return values / float(meta[key])


#: the label payload: both flows, both confidences, both spreads
PAYLOAD_COLUMNS = ("flow_fw", "flow_bw", "conf_fw", "conf_bw", "spread_fw", "spread_bw")


def shard_bytes_per_pixel(path: str | Path) -> dict:
    """Bytes per pixel per pair of a shard: the label payload (its column chunks, compressed) and the whole file."""
    import pyarrow.parquet as pq

    meta = pq.read_metadata(str(path))
    table = pq.read_table(str(path), columns=["height", "width"])
    pixels = int(sum(h * w for h, w in zip(table.column("height").to_pylist(), table.column("width").to_pylist())))
    payload = 0
    for g in range(meta.num_row_groups):
        for c in range(meta.num_columns):
            chunk = meta.row_group(g).column(c)
            if chunk.path_in_schema.split(".")[0] in PAYLOAD_COLUMNS:
                payload += chunk.total_compressed_size
    return {"payload": payload / pixels, "shard": Path(path).stat().st_size / pixels}


def ensemble_like(flow: np.ndarray, rng: np.random.Generator, *, members: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Mean and spread of ``members`` noisy copies of ``flow`` (Gaussian noise blurred over σ = 2 px)."""
    copies = np.stack([flow + 3 * cv2.GaussianBlur(rng.normal(scale=0.6, size=flow.shape).astype(np.float32),
                                                   (0, 0), 2.0) for _ in range(members)])
    return copies.mean(axis=0), flow_spread(copies)


def label_rows(*, pairs: int, size: tuple[int, int], seed: int = 0) -> list[dict]:
    """Shard rows of ``pairs`` synthetic scenes with ensemble-like labels: the scenes' exact forward and backward
    flows plus smooth noise per member (10 members), their mean and spread, and 1 − the scenes' occlusion."""
    ds = open_dataset(f"synthetic?split=train&n={pairs}&size={size[0]}x{size[1]}")
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(pairs):
        s = ds[i]
        fw, spread_fw = ensemble_like(s.flow, rng)
        bw, spread_bw = ensemble_like(s.flow_bw if s.flow_bw is not None else -s.flow, rng)
        occ = s.occ if s.occ is not None else np.zeros(s.flow.shape[:2], bool)
        occ_bw = s.occ_bw if s.occ_bw is not None else occ
        rows.append({"sample_id": s.sample_id, "source": "synthetic", "sample_index": i, "img1": s.img1,
                     "img2": s.img2, "flow_fw": fw, "flow_bw": bw, "conf_fw": (~occ).astype(np.uint8),
                     "conf_bw": (~occ_bw).astype(np.uint8), "spread_fw": spread_fw, "spread_bw": spread_bw})
    return rows


def bench_labeling(settings: BenchSettings, *, device: torch.device, workdir: str | Path) -> tuple[dict, dict]:
    """Pairs/s of a labelling actor's work (tasks.labels.labeling.ShardLabeller), its overhead over the members' bare forward
    passes (here and at label_overhead_size), its checkpoint loads per member over the run, the shard's bytes
    per pixel (label payload and whole file) and the round trip through its quantisation grids. Returns (results,
    {"shards", "sha256", "members", "config"}) for the student benchmark.

    Rounds interleave: ``label`` (the next shard of a labeller that loaded its members once), ``load`` (loading
    the members afresh) and ``pure`` (the same forward passes on prepared tensors). A worker's first shard costs
    label + load.
    """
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
    # a labelling actor's work in this process: the ensemble loaded once, then shard after shard
    loads = Counter()
    before = load_counts(members)
    labeller = ShardLabeller(cfg_dict, members)
    loads.update({m: n - before[m] for m, n in load_counts(members).items()})

    def label() -> None:
        path = workdir / "labels" / f"part-{len(shards):05d}.parquet"
        start = load_counts(members)
        stats.append(labeller.label(items, str(path), metadata))
        loads.update({m: n - start[m] for m, n in load_counts(members).items()})
        shards.append(str(path))

    def load() -> None:
        # the loading a worker's first shard pays, timed on a separate copy: the labeller's own stays warm
        # (timed on the reused one, every other 'label' round ran on freshly built modules and paid their first-call
        # set-up, which a worker pays once, not per shard)
        load_members(members, device=device, reuse=False)

    log(f"labeling: {len(members)} members × {len(items)} pairs {settings.label_size[0]}x{settings.label_size[1]}, "
        f"{settings.repeats} rounds")
    times = interleave({"label": label, "load": load, "pure": pure}, repeats=settings.repeats, device=device)
    rounds = range(settings.repeats)
    # overhead = (labelling time − pure model time) / pure model time, per round, median
    overhead_small = median([(times["label"][i] - times["pure"][i]) / times["pure"][i] for i in rounds])
    first = median([(times["label"][i] + times["load"][i] - times["pure"][i]) / times["pure"][i] for i in rounds])

    # the round trip through the shard's grids (int16 at 1/64 px, uint8 at 1/16 px), read back with plain pyarrow
    few = samples[:2]
    rows = label_samples(loaded, few, device=device, alpha1=cfg.alpha1, alpha2=cfg.alpha2)
    roundtrip_path = workdir / "labels-roundtrip" / "part-00000.parquet"
    write_shard(str(roundtrip_path), rows, metadata=metadata)

    def max_error(path: str | Path, columns: tuple[str, ...], n: int) -> float:
        return max(float(np.abs(read_flow_column(path, c)[:n] - np.stack([r[c] for r in rows])).max())
                   for c in columns)

    flow_err = max_error(roundtrip_path, ("flow_fw", "flow_bw"), len(rows))
    spread_err = max_error(roundtrip_path, ("spread_fw", "spread_bw"), len(rows))
    relabel = max_error(shards[-1], ("flow_fw", "flow_bw"), len(few))
    # bytes per pixel on ensemble-like labels (the random-weight members above predict nearly constant flows, which
    # compress far better than a trained ensemble's), and on the labelled shard itself
    realistic = workdir / "labels-size" / "part-00000.parquet"
    write_shard(str(realistic), label_rows(pairs=settings.label_pairs, size=settings.label_size), metadata=metadata)
    sizes, labelled = shard_bytes_per_pixel(realistic), shard_bytes_per_pixel(shards[-1])
    last = stats[-1]
    results = {
        "members": len(members), "width": settings.label_width, "pairs": len(items),
        "size": list(settings.label_size),
        "pairs_per_s": len(items) / median(times["label"]),
        "label_shard_s": median(times["label"]), "pure_model_s": median(times["pure"]),
        "load_members_s": median(times["load"]),
        "overhead_at_label_size": overhead_small,
        "overhead_first_shard": first,
        # loads of each member over the len(shards)-shard run of one labeller (its construction included)
        "checkpoint_loads_per_member": float(max(loads.values())), "shards_labelled": len(shards),
        **overhead_at_size(settings, device=device, workdir=workdir / "overhead"),
        "write_s": last["write_s"],
        "bytes_per_pair": last["bytes"] / last["rows"],
        # bytes / (pairs · H · W) of ensemble-like labels: the payload (flows, confidences, spreads), the whole shard
        "payload_bytes_per_pixel": sizes["payload"],
        "bytes_per_pixel": sizes["shard"],
        "payload_bytes_per_pixel_random_members": labelled["payload"],
        "flow_roundtrip_max_error": flow_err,
        "spread_roundtrip_max_error": spread_err,
        "shard_vs_direct_max_abs_diff": relabel,
    }
    forget_reused_members()
    return results, {"shards": shards, "sha256": [s["sha256"] for s in stats], "members": members, "config": cfg}




def overhead_at_size(settings: BenchSettings, *, device: torch.device, workdir: str | Path) -> dict:
    """``overhead_vs_inference`` at ``label_overhead_size``: a labelling actor's time per shard (frames read, every
    member on every pair, average, confidence, quantisation, the shard written) over the members' bare forward
    passes on the same pairs, minus 1; the label_teachers × label_members_per_teacher members at
    label_overhead_width."""
    workdir = Path(workdir)
    size, width = settings.label_overhead_size, settings.label_overhead_width
    spec = synthetic_spec(n=settings.label_overhead_pairs, size=size)
    cfg = demo_config(["train_data=" + json.dumps([spec]), f"model.width={width}",
                        f"labels.shard_size={settings.label_overhead_pairs}"])
    members = make_checkpoints(workdir / "teachers", teachers=settings.label_teachers,
                               members_per_teacher=settings.label_members_per_teacher, width=width, seed=7)
    items = plan_shards(cfg.train_data, shard_size=settings.label_overhead_pairs)[0]
    metadata = shard_metadata(cfg, members, checkpoint_fingerprint(members))
    labeller = ShardLabeller(to_dict(cfg), members)
    dataset = open_dataset(spec)
    samples = [dataset[int(i)] for _, i, _ in items]
    batch = pairs_per_batch(device)
    tensors = [(torch.cat([to_tensor(s.img1, device) for s in samples[k:k + batch]]),
                torch.cat([to_tensor(s.img2, device) for s in samples[k:k + batch]]))
               for k in range(0, len(samples), batch)]

    def pure() -> None:
        with torch.no_grad():
            for a, b in tensors:
                for model, extra in labeller.ensemble:
                    predict_pair(model, a, b, input_norm=extra.get("input_norm", "unit"), both=True)

    count = iter(range(10**6))

    def label() -> None:
        labeller.label(items, str(workdir / "labels" / f"part-{next(count):05d}.parquet"), metadata)

    log(f"labeling: overhead at {size[0]}x{size[1]}, {len(members)} members × {len(items)} pairs, width {width}")
    times = interleave({"label": label, "pure": pure}, repeats=2, device=device)
    return {"overhead_size": list(size), "overhead_pairs": len(items), "overhead_width": width,
            "overhead_label_s_per_pair": median(times["label"]) / len(items),
            "overhead_pure_s_per_pair": median(times["pure"]) / len(items),
            # overhead = labelling time per pair / the members' bare inference time per pair − 1 (median of rounds)
            "overhead_vs_inference": median([(lt - pt) / pt for lt, pt in zip(times["label"], times["pure"])])}
