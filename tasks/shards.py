"""Parquet pseudo-label shards: one row per image pair, tensors as Arrow's canonical ``arrow.fixed_shape_tensor``.

Columns (DESIGN §2 "Parquet shard"); H, W are one size per shard (fixed-shape tensors need one shape per column):

================  ===========================================  ==================================================
column            Arrow type                                   meaning
================  ===========================================  ==================================================
sample_id         string                                       the dataset's id of the pair
source            string                                       the dataset SPEC it came from
height, width     int32                                        H, W
img1_png          binary                                       PNG (8-bit RGB) of I1
img2_png          binary                                       PNG (8-bit RGB) of I2
flow_fw, flow_bw  fixed_shape_tensor(float32, [H, W, 2])       ensemble-mean pseudo flow, pixels, (u, v)
conf_fw, conf_bw  fixed_shape_tensor(uint8, [H, W])            confidence M = 1 − O of the fw-bw check, 0 or 1
spread_fw/_bw     fixed_shape_tensor(float32, [H, W])          ensemble spread (see :func:`flow_spread`), pixels
================  ===========================================  ==================================================

Images given as float arrays are quantised to 8 bits (``round(255·x)``); PNG itself is lossless, so uint8
images (or floats that are multiples of 1/255) round-trip exactly. Confidence is hard (0/1), as the paper's
fw-bw check gives. Key-value metadata: ``distillflow.format`` ("1"), ``distillflow.ensemble_fingerprint``,
``distillflow.config_hash``, ``distillflow.alpha1``, ``distillflow.alpha2``, ``distillflow.members`` (a JSON
list of checkpoint names), plus any other ``distillflow.<key>`` the writer was given. Plain pyarrow reads a
shard: ``pq.read_table(p).column("flow_fw").combine_chunks().to_numpy_ndarray()`` is an N×H×W×2 array.
Files carry Parquet page checksums, so a damaged data page is detected on read.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Iterator

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tasks.errors import DataError
from tasks.storage import RunFS, StorageNotFoundError, locate

FORMAT_VERSION = "1"
META_PREFIX = "distillflow."
REQUIRED_METADATA = ("ensemble_fingerprint", "config_hash", "alpha1", "alpha2", "members")
#: tensor columns: name -> (numpy dtype, trailing channel count or None for H×W)
TENSOR_COLUMNS = {
    "flow_fw": (np.float32, 2), "flow_bw": (np.float32, 2),
    "conf_fw": (np.uint8, None), "conf_bw": (np.uint8, None),
    "spread_fw": (np.float32, None), "spread_bw": (np.float32, None),
}
COLUMNS = ("sample_id", "source", "height", "width", "img1_png", "img2_png", *TENSOR_COLUMNS)


def shard_schema(height: int, width: int) -> pa.Schema:
    """The Arrow schema of a shard of H×W pairs (no metadata)."""
    fields = [pa.field("sample_id", pa.string(), nullable=False), pa.field("source", pa.string(), nullable=False),
              pa.field("height", pa.int32(), nullable=False), pa.field("width", pa.int32(), nullable=False),
              pa.field("img1_png", pa.binary(), nullable=False), pa.field("img2_png", pa.binary(), nullable=False)]
    for name, (dtype, channels) in TENSOR_COLUMNS.items():
        shape = (height, width, channels) if channels else (height, width)
        fields.append(pa.field(name, pa.fixed_shape_tensor(pa.from_numpy_dtype(dtype), shape), nullable=False))
    return pa.schema(fields)


def flow_spread(member_flows: np.ndarray) -> np.ndarray:
    """Per-pixel ensemble spread of N×H×W×2 member flows: sqrt(mean_i |w_i − w̄|²), H×W float32 (pixels)."""
    flows = np.asarray(member_flows, dtype=np.float32)
    if flows.ndim != 4 or flows.shape[-1] != 2:
        raise ValueError(f"member flows must be N×H×W×2, got shape {flows.shape}")
    mean = flows.mean(axis=0, keepdims=True)  # w̄ = (1/N) Σ_i w_i
    return np.sqrt(((flows - mean) ** 2).sum(axis=-1).mean(axis=0)).astype(np.float32)


# ---- images ------------------------------------------------------------------------------------------------------

def encode_png(image: np.ndarray, *, where: str = "image") -> bytes:
    """PNG bytes (8-bit RGB) of an H×W×3 uint8 image or float image in [0, 1] (quantised to round(255·x))."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{where} must be H×W×3 RGB, got shape {img.shape}")
    if img.dtype != np.uint8:
        if not np.issubdtype(img.dtype, np.floating):
            raise ValueError(f"{where} must be uint8 or float in [0, 1], got dtype {img.dtype}")
        if not np.isfinite(img).all() or img.min() < 0.0 or img.max() > 1.0:
            raise ValueError(f"{where} values must be finite and in [0, 1], got range "
                             f"[{np.nanmin(img):.4g}, {np.nanmax(img):.4g}]")
        img = np.rint(img.astype(np.float64) * 255.0).astype(np.uint8)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))  # cv2 writes BGR order
    if not ok:
        raise ValueError(f"{where}: PNG encoding failed for shape {img.shape}")
    return buf.tobytes()


def decode_png_uint8(data: bytes, *, where: str = "image") -> np.ndarray:
    """H×W×3 uint8 RGB of PNG bytes."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise DataError(f"{where}: not a decodable PNG ({len(data)} bytes); the shard is damaged, relabel it")
    return np.ascontiguousarray(img[:, :, ::-1])


def decode_png(data: bytes, *, where: str = "image") -> np.ndarray:
    """H×W×3 float32 RGB in [0, 1] of PNG bytes."""
    return decode_png_uint8(data, where=where).astype(np.float32) / np.float32(255.0)


# ---- writing -----------------------------------------------------------------------------------------------------

def _image_png(row: dict, key: str, where: str) -> tuple[bytes, tuple[int, int]]:
    """PNG bytes and (H, W) of a row's image, given as ``<key>`` (array) or ``<key>_png`` (bytes)."""
    if row.get(f"{key}_png") is not None:
        data = bytes(row[f"{key}_png"])
        return data, decode_png_uint8(data, where=f"{where} {key}_png").shape[:2]
    if row.get(key) is None:
        raise ValueError(f"{where} needs {key!r} (H×W×3 array) or {key + '_png'!r} (PNG bytes)")
    img = np.asarray(row[key])
    return encode_png(img, where=f"{where} {key}"), img.shape[:2]


def _tensor(row: dict, name: str, size: tuple[int, int], where: str) -> np.ndarray:
    """A row's tensor column value, shape-, value- and dtype-checked."""
    dtype, channels = TENSOR_COLUMNS[name]
    if row.get(name) is None:
        raise ValueError(f"{where} lacks {name!r}")
    arr = np.asarray(row[name])
    shape = (*size, channels) if channels else size
    if arr.shape != shape:
        raise ValueError(f"{where} {name} must have shape {shape}, got {arr.shape}")
    if dtype is np.uint8:
        if not np.isin(arr, (0, 1)).all():
            raise ValueError(f"{where} {name} must hold 0/1 (confidence of the fw-bw check), got values "
                             f"{np.unique(arr)[:8].tolist()}")
        return arr.astype(np.uint8)
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise ValueError(f"{where} {name} has {int((~np.isfinite(arr)).sum())} NaN/Inf values")
    if name.startswith("spread") and arr.min() < 0:
        raise ValueError(f"{where} {name} must be non-negative (a spread), min is {arr.min():.4g}")
    return arr


def _prepare(index: int, row: dict) -> dict:
    """A checked row: ids, PNG bytes, size and the tensor arrays."""
    where = f"shard row {index} ({row.get('sample_id', '?')!r})"
    for key in ("sample_id", "source"):
        if not isinstance(row.get(key), str):
            raise ValueError(f"{where}: {key!r} must be a string, got {type(row.get(key)).__name__}")
    flow = row.get("flow_fw")
    if flow is None or np.ndim(flow) != 3:
        raise ValueError(f"{where}: flow_fw must be an H×W×2 array, got shape {np.shape(flow)}")
    size = tuple(int(v) for v in np.shape(flow)[:2])
    img1, size1 = _image_png(row, "img1", where)
    img2, size2 = _image_png(row, "img2", where)
    if tuple(size1) != size or tuple(size2) != size:
        raise ValueError(f"{where}: images are {size1[0]}×{size1[1]} and {size2[0]}×{size2[1]}, flow is "
                         f"{size[0]}×{size[1]}; all must share one size")
    for key, value in (("height", size[0]), ("width", size[1])):
        if row.get(key) is not None and int(row[key]) != value:
            raise ValueError(f"{where}: {key} {row[key]} does not match the arrays' {value}")
    out = {"sample_id": row["sample_id"], "source": row["source"], "size": size, "img1_png": img1, "img2_png": img2}
    for name in TENSOR_COLUMNS:
        out[name] = _tensor(row, name, size, where)
    return out


def _encode_metadata(metadata: dict) -> dict[bytes, bytes]:
    """``distillflow.*`` key-value metadata (strings as is, numbers/lists as JSON)."""
    meta = {(k[len(META_PREFIX):] if k.startswith(META_PREFIX) else k): v for k, v in metadata.items()}
    missing = [k for k in REQUIRED_METADATA if meta.get(k) is None]
    if missing:
        raise ValueError(f"shard metadata lacks {missing}; give {list(REQUIRED_METADATA)}")
    if str(meta.get("format", FORMAT_VERSION)) != FORMAT_VERSION:
        raise ValueError(f"shard metadata format must be {FORMAT_VERSION!r}, got {meta['format']!r}")
    members = meta["members"]
    if isinstance(members, str):  # already JSON-encoded, as the key-value metadata stores it
        try:
            members = json.loads(members)
        except ValueError:
            members = None
    if not isinstance(members, (list, tuple)) or not all(isinstance(m, str) for m in members):
        raise ValueError(f"shard metadata 'members' must be a list of checkpoint names, got {members!r}")
    meta["members"] = list(members)
    for key in ("alpha1", "alpha2"):
        meta[key] = float(meta[key])
    meta["format"] = FORMAT_VERSION
    encoded = {}
    for key, value in meta.items():
        text = value if isinstance(value, str) else json.dumps(value)
        encoded[(META_PREFIX + key).encode()] = text.encode()
    return encoded


def write_shard(path: str | os.PathLike, rows: list[dict], *, metadata: dict, fs: RunFS | None = None,
                compression: str = "zstd") -> dict:
    """Write one Parquet shard atomically; returns ``{"path", "sha256", "rows", "bytes", "height", "width"}``.

    ``rows``: dicts with ``sample_id``, ``source``, ``img1``/``img2`` (H×W×3 uint8 or float [0, 1]) or
    ``img1_png``/``img2_png`` (bytes), ``flow_fw``/``flow_bw`` (H×W×2), ``conf_fw``/``conf_bw`` (H×W, 0/1 or
    bool), ``spread_fw``/``spread_bw`` (H×W). ``path`` is a local path or URI, or a location on ``fs``.
    """
    if not rows:
        raise ValueError("write_shard needs at least one row (a shard of zero pairs has no tensor shape)")
    encoded_meta = _encode_metadata(metadata)
    prepared = [_prepare(i, row) for i, row in enumerate(rows)]
    by_size: dict[tuple[int, int], list[int]] = {}
    for i, row in enumerate(prepared):
        by_size.setdefault(row["size"], []).append(i)
    if len(by_size) > 1:
        listed = "; ".join(f"{h}×{w} (rows {', '.join(map(str, idx[:6]))}{', …' if len(idx) > 6 else ''})"
                           for (h, w), idx in by_size.items())
        raise ValueError(f"a shard holds pairs of one size (fixed-shape tensor columns), got {listed}; "
                         f"group the pairs by size and write one shard per size")
    (height, width), = by_size
    schema = shard_schema(height, width).with_metadata(encoded_meta)
    n = len(prepared)
    arrays = [
        pa.array([r["sample_id"] for r in prepared], pa.string()),
        pa.array([r["source"] for r in prepared], pa.string()),
        pa.array([height] * n, pa.int32()),
        pa.array([width] * n, pa.int32()),
        pa.array([r["img1_png"] for r in prepared], pa.binary()),
        pa.array([r["img2_png"] for r in prepared], pa.binary()),
    ]
    for name in TENSOR_COLUMNS:
        stacked = np.ascontiguousarray(np.stack([r[name] for r in prepared]))
        arrays.append(pa.FixedShapeTensorArray.from_numpy_ndarray(stacked))
    table = pa.Table.from_arrays(arrays, schema=schema)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression=compression, write_page_checksum=True)
    data = sink.getvalue().to_pybytes()
    fs, location = locate(path, fs)
    fs.write_bytes_atomic(location, data)
    return {"path": location, "sha256": hashlib.sha256(data).hexdigest(), "rows": n, "bytes": len(data),
            "height": height, "width": width}


# ---- reading -----------------------------------------------------------------------------------------------------

def _open_input(fs: RunFS, location: str):
    """A random-access pyarrow file of a shard, DataError when it does not exist."""
    if not fs.is_file(location):
        raise DataError(f"shard {location} does not exist; run the labelling stage to write it")
    return fs.filesystem.open_input_file(fs.fs_path(location))


def read_shard(path: str | os.PathLike, *, fs: RunFS | None = None, columns: list[str] | None = None) -> pa.Table:
    """The shard as a pyarrow Table (page checksums verified); DataError naming the file when unreadable."""
    fs, location = locate(path, fs)
    with _open_input(fs, location) as source:
        try:
            return pq.read_table(source, columns=columns, page_checksum_verification=True)
        except (pa.ArrowException, OSError) as err:
            raise DataError(f"shard {location} cannot be read as Parquet ({err}); it is damaged or truncated — "
                            f"delete it and rerun the labelling stage to rewrite it") from err


def _decode_metadata(raw: dict[bytes, bytes] | None) -> dict:
    """The ``distillflow.*`` metadata with typed alpha1/alpha2 (float) and members (list)."""
    meta = {}
    for key, value in (raw or {}).items():
        key = key.decode("utf-8", "replace")
        if key.startswith(META_PREFIX):
            meta[key[len(META_PREFIX):]] = value.decode("utf-8", "replace")
    for key in ("alpha1", "alpha2"):
        if key in meta:
            try:
                meta[key] = float(meta[key])
            except ValueError:
                pass
    if "members" in meta:
        try:
            meta["members"] = json.loads(meta["members"])
        except ValueError:
            pass
    return meta


def shard_metadata(path: str | os.PathLike, *, fs: RunFS | None = None) -> dict:
    """The shard's ``distillflow.*`` metadata (prefix stripped) plus ``rows``, read from the footer only."""
    fs, location = locate(path, fs)
    with _open_input(fs, location) as source:
        try:
            footer = pq.read_metadata(source)
        except (pa.ArrowException, OSError) as err:
            raise DataError(f"shard {location} has no readable Parquet footer ({err}); delete it and rerun the "
                            f"labelling stage") from err
    meta = _decode_metadata(footer.metadata)
    meta["rows"] = footer.num_rows
    return meta


def _tensor_ndarray(column: pa.Array, name: str) -> np.ndarray:
    """N×shape ndarray of a fixed-shape tensor column."""
    if not isinstance(column.type, pa.FixedShapeTensorType):
        raise DataError(f"shard column {name} is {column.type}, expected arrow.fixed_shape_tensor")
    return column.to_numpy_ndarray()


def shard_rows(table: pa.Table | str | os.PathLike, *, decode_images: bool = True) -> Iterator[dict]:
    """Rows of a shard as dicts of NumPy arrays: images H×W×3 float32 [0, 1], flows H×W×2, conf H×W bool."""
    if not isinstance(table, pa.Table):
        table = read_shard(table)
    for batch in table.to_batches():
        ids = batch.column("sample_id").to_pylist()
        sources = batch.column("source").to_pylist()
        heights = batch.column("height").to_pylist()
        widths = batch.column("width").to_pylist()
        pngs = {k: batch.column(k).to_pylist() for k in ("img1_png", "img2_png")}
        tensors = {name: _tensor_ndarray(batch.column(name), name) for name in TENSOR_COLUMNS
                   if name in batch.schema.names}
        for j, sample_id in enumerate(ids):
            row = {"sample_id": sample_id, "source": sources[j], "height": heights[j], "width": widths[j]}
            for key in ("img1", "img2"):
                data = pngs[f"{key}_png"][j]
                row[key if decode_images else f"{key}_png"] = (
                    decode_png(data, where=f"shard row {sample_id!r} {key}_png") if decode_images else data)
            for name, values in tensors.items():
                value = values[j]
                row[name] = value.astype(bool) if name.startswith("conf") else np.array(value, copy=True)
            yield row


# ---- validation --------------------------------------------------------------------------------------------------

def _schema_problems(schema: pa.Schema, heights: list[int], widths: list[int]) -> list[str]:
    """Differences between a file's schema and the shard schema of its height/width."""
    names = [f.name for f in schema]
    if names != list(COLUMNS):
        return [f"schema mismatch: columns {names}, expected {list(COLUMNS)}"]
    sizes = set(zip(heights, widths))
    if len(sizes) != 1:
        return [f"schema mismatch: rows have sizes {sorted(sizes)}, a shard holds one size"]
    (height, width), = sizes
    expected = shard_schema(height, width)
    return [f"schema mismatch: column {f.name} is {f.type}, expected {e.type}"
            for f, e in zip(schema, expected) if not f.type.equals(e.type)]


def validate_shard(path: str | os.PathLike, *, expected_sha256: str | None = None,
                   expected_fingerprint: str | None = None, fs: RunFS | None = None) -> list[str]:
    """Problems of a shard (empty list = good): missing, unreadable, sha256, metadata, fingerprint, schema."""
    fs, location = locate(path, fs)
    try:
        data = fs.read_bytes(location)
    except StorageNotFoundError:
        return [f"{location}: missing"]
    problems = []
    digest = hashlib.sha256(data).hexdigest()
    if expected_sha256 is not None and digest != expected_sha256.lower():
        problems.append(f"sha256 mismatch: file has {digest[:16]}…, expected {expected_sha256[:16]}…")
    try:
        table = pq.read_table(pa.BufferReader(data), page_checksum_verification=True)
    except (pa.ArrowException, OSError) as err:
        return problems + [f"unreadable: {err}"]
    meta = _decode_metadata(table.schema.metadata)
    if meta.get("format") != FORMAT_VERSION:
        problems.append(f"format mismatch: distillflow.format is {meta.get('format')!r}, expected "
                        f"{FORMAT_VERSION!r}")
    missing = [k for k in REQUIRED_METADATA if k not in meta]
    if missing:
        problems.append(f"metadata lacks {['distillflow.' + k for k in missing]}")
    if expected_fingerprint is not None and meta.get("ensemble_fingerprint") != expected_fingerprint:
        problems.append(f"fingerprint mismatch: shard was labelled by ensemble "
                        f"{str(meta.get('ensemble_fingerprint'))[:16]}…, expected {expected_fingerprint[:16]}…")
    if table.num_rows == 0:
        problems.append("no rows")
    elif set(COLUMNS) <= set(table.schema.names):
        problems += _schema_problems(table.schema, table.column("height").to_pylist(),
                                     table.column("width").to_pylist())
    else:
        problems.append(f"schema mismatch: columns {table.schema.names}, expected {list(COLUMNS)}")
    return problems
