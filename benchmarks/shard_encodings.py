"""The measurement behind format 2's Parquet settings (docs/shard-format.md): bytes per pixel of each label column
under each compression / encoding, on labels shaped like an ensemble's: the synthetic scenes' exact forward and
backward flows plus per-member smooth noise (10 members), their mean, spread and the scenes' occlusion as confidence.

Run: ``python -m benchmarks.shard_encodings [--pairs 16 --size 128x192]`` (prints a table; a few minutes).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def ensemble_like(flow: np.ndarray, rng: np.random.Generator, *, members: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Mean and spread of ``members`` noisy copies of ``flow`` (Gaussian noise blurred over σ = 2 px)."""
    from tasks.shards import flow_spread

    copies = np.stack([flow + 3 * cv2.GaussianBlur(rng.normal(scale=0.6, size=flow.shape).astype(np.float32),
                                                   (0, 0), 2.0) for _ in range(members)])
    return copies.mean(axis=0), flow_spread(copies)


def label_rows(*, pairs: int, size: tuple[int, int], seed: int = 0) -> list[dict]:
    """Shard rows of ``pairs`` synthetic scenes with ensemble-like labels."""
    from tasks.datasets import open_dataset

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


def column_bytes(values: np.ndarray, **options) -> tuple[int, float]:
    """Bytes of one fixed-shape tensor column written alone with ``options`` and the write time (s)."""
    table = pa.table({"c": pa.FixedShapeTensorArray.from_numpy_ndarray(np.ascontiguousarray(values))})
    t0 = time.perf_counter()
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, write_page_checksum=True, **options)
    return sink.getvalue().size, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    """Print bytes per pixel per pair of each column under each setting, then of whole shards."""
    from tasks import shards

    p = argparse.ArgumentParser()
    p.add_argument("--pairs", type=int, default=16)
    p.add_argument("--size", default="128x192")
    args = p.parse_args(argv)
    size = tuple(int(v) for v in args.size.split("x"))
    rows = label_rows(pairs=args.pairs, size=size)
    pixels = args.pairs * size[0] * size[1]
    flows = np.stack([shards.quantize_flow(r["flow_fw"])[0] for r in rows])
    columns = {"flow float32": np.stack([r["flow_fw"] for r in rows]), "flow int16": flows,
               "spread uint8": np.stack([shards.quantize_spread(r["spread_fw"])[0] for r in rows]),
               "conf uint8": np.stack([r["conf_fw"] for r in rows])}
    bss = {"use_dictionary": False, "use_byte_stream_split": ["c.list.element"]}
    delta = {"use_dictionary": False, "column_encoding": {"c.list.element": "DELTA_BINARY_PACKED"}}
    encodings = {"dictionary": {}, "plain": {"use_dictionary": False}, "byte_stream_split": bss, "delta": delta}
    print(f"{args.pairs} pairs {size[0]}x{size[1]}: bytes per pixel per pair of one direction (write ms per pair)")
    for name, values in columns.items():
        for codec, level in (("zstd", 1), ("zstd", 3), ("zstd", 9), ("zstd", 19), ("lz4", None), ("snappy", None)):
            cells = []
            for enc, options in encodings.items():
                if enc != "dictionary" and not name.startswith("flow"):
                    continue
                try:
                    n, dt = column_bytes(values, compression=codec, compression_level=level, **options)
                    cells.append(f"{enc} {n / pixels:.3f} ({dt / args.pairs * 1e3:.1f})")
                except (pa.ArrowException, ValueError, OSError) as err:
                    cells.append(f"{enc} n/a ({str(err)[:40]})")
            print(f"  {name:13s} {codec}{level or '':<3} " + "  ".join(cells))
    bench = __import__("benchmarks.labeling", fromlist=["shard_bytes_per_pixel"])
    meta = {"ensemble_fingerprint": "0" * 64, "config_hash": "0", "alpha1": 0.01, "alpha2": 0.5, "members": []}
    for version, frames in (("1", "embed"), ("2", "embed"), ("2", "reference")):
        path = f"/tmp/shard-encodings-{version}-{frames}.parquet"
        shards.write_shard(path, rows, metadata=dict(meta, frames=frames), version=version)
        sizes = bench.shard_bytes_per_pixel(path)
        print(f"format {version} frames {frames:9s}: payload {sizes['payload']:.2f} B/px, shard {sizes['shard']:.2f}"
              f" B/px per pair")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
