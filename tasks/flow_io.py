"""File formats: Middlebury .flo, KITTI 16-bit PNG flow, PFM, images and masks (NumPy conventions, atomic writes)."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import cv2
import numpy as np

from tasks.errors import DataError
from tasks.io_atomic import atomic_write_bytes

#: first four bytes of a Middlebury .flo file, as a little-endian float32
FLO_MAGIC = 202021.25
#: largest side a .flo / PFM header may announce before we call it corrupt
MAX_SIDE = 1 << 16
#: KITTI stores flow as uint16: value = flow * 64 + 2^15
KITTI_OFFSET = 2.0**15
KITTI_SCALE = 64.0


def _read_bytes(path: str | os.PathLike, what: str) -> bytes:
    """All bytes of ``path``; a missing or unreadable file is a DataError naming it."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} file {path} does not exist (check the path or the dataset layout)")
    try:
        return path.read_bytes()
    except OSError as exc:
        raise DataError(f"cannot read {what} file {path}: {exc.strerror or exc} (check its permissions)") from exc


def _check_flow_shape(flow: np.ndarray) -> np.ndarray:
    """The flow as float32 H×W×2, or ValueError naming the shape."""
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be H×W×2, got shape {flow.shape}")
    return flow.astype(np.float32, copy=False)


# ---------------------------------------------------------------- Middlebury .flo


def read_flo(path: str | os.PathLike) -> np.ndarray:
    """Read a Middlebury .flo file into an H×W×2 float32 array (u, v)."""
    data = _read_bytes(path, ".flo flow")
    if len(data) < 12:
        raise DataError(f"{path} is not a .flo file: {len(data)} bytes, shorter than the 12-byte header")
    (magic,) = struct.unpack("<f", data[:4])
    if magic != np.float32(FLO_MAGIC):
        raise DataError(
            f"{path} is not a .flo file: magic number {magic!r}, expected {FLO_MAGIC} "
            "(the file is corrupt or in another format)"
        )
    width, height = struct.unpack("<ii", data[4:12])
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE):
        raise DataError(f"{path}: .flo header announces {width}×{height} pixels, not a sane size (corrupt file)")
    expected = 12 + 8 * width * height
    if len(data) != expected:
        state = "truncated" if len(data) < expected else "oversized"
        raise DataError(
            f"{path}: .flo file is {state}: {len(data)} bytes, expected {expected} for "
            f"{width}×{height}×2 float32 plus the 12-byte header (re-download or re-write it)"
        )
    return np.frombuffer(data, dtype="<f4", offset=12).reshape(height, width, 2).astype(np.float32)


def write_flo(path: str | os.PathLike, flow: np.ndarray) -> None:
    """Write an H×W×2 flow as a Middlebury .flo file (atomically)."""
    flow = _check_flow_shape(flow)
    height, width = flow.shape[:2]
    header = struct.pack("<fii", FLO_MAGIC, width, height)
    atomic_write_bytes(path, header + np.ascontiguousarray(flow, dtype="<f4").tobytes())


# ---------------------------------------------------------------- KITTI 16-bit PNG flow


def _decode_png(path: str | os.PathLike, what: str) -> np.ndarray:
    """Decode an image file with cv2.IMREAD_UNCHANGED (BGR order); DataError when missing or undecodable."""
    data = _read_bytes(path, what)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"cannot decode {what} file {path}: not a readable image (corrupt or unsupported format)")
    return img


def read_kitti_flow(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI flow PNG: ``(flow H×W×2 float32, valid H×W bool)``; invalid pixels get flow 0."""
    raw = _decode_png(path, "KITTI flow PNG")
    if raw.ndim != 3 or raw.shape[2] != 3:
        channels = 1 if raw.ndim == 2 else raw.shape[2]
        raise DataError(
            f"{path} is a {channels}-channel image, but a KITTI flow PNG has 3 channels (u, v, valid): "
            "pass the flow_occ/flow_noc file, not an image or mask"
        )
    if raw.dtype != np.uint16:
        bits = raw.dtype.itemsize * 8
        raise DataError(
            f"{path} is a {bits}-bit PNG, but KITTI flow is stored as a 16-bit PNG "
            "((value - 2^15)/64): pass the flow_occ/flow_noc file, not an image or a flow picture"
        )
    bgr = raw.astype(np.float32)
    # on disk R, G = u, v and B = valid; cv2 decodes to B, G, R
    flow = np.stack([bgr[..., 2], bgr[..., 1]], axis=-1)
    flow = (flow - KITTI_OFFSET) / KITTI_SCALE  # flow = (value − 2^15) / 64
    valid = raw[..., 0] > 0
    flow[~valid] = 0.0
    return flow.astype(np.float32), valid


def write_kitti_flow(path: str | os.PathLike, flow: np.ndarray, valid: np.ndarray | None = None) -> None:
    """Write flow as a KITTI 16-bit PNG (1/64 px resolution, ±512 px range); ``valid`` defaults to all pixels."""
    flow = _check_flow_shape(flow)
    height, width = flow.shape[:2]
    if valid is None:
        valid = np.isfinite(flow).all(axis=-1)
    valid = np.asarray(valid, dtype=bool)
    if valid.shape != (height, width):
        raise ValueError(f"valid must be H×W = {(height, width)}, got shape {valid.shape}")
    finite = np.where(np.isfinite(flow), flow, 0.0)
    encoded = np.clip(np.rint(finite * KITTI_SCALE + KITTI_OFFSET), 0, 65535).astype(np.uint16)
    encoded[~valid] = int(KITTI_OFFSET)
    bgr = np.stack([valid.astype(np.uint16), encoded[..., 1], encoded[..., 0]], axis=-1)
    _write_encoded(path, bgr, ".png")


# ---------------------------------------------------------------- PFM


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file ('PF' → H×W×3, 'Pf' → H×W) as float32, top row first."""
    data = _read_bytes(path, "PFM")
    fields: list[bytes] = []
    pos = 0
    # header: identifier, "width height", scale — whitespace separated, each ending in one whitespace byte
    while len(fields) < 4 and pos < len(data):
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        end = pos
        while end < len(data) and not data[end : end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end + 1
    if len(fields) < 4 or fields[0] not in (b"PF", b"Pf"):
        raise DataError(f"{path} is not a PFM file: header must start with 'PF' or 'Pf' (got {data[:16]!r})")
    try:
        width, height, scale = int(fields[1]), int(fields[2]), float(fields[3])
    except ValueError as exc:
        raise DataError(f"{path}: malformed PFM header {b' '.join(fields)!r} (expected 'PF|Pf W H scale')") from exc
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE) or scale == 0:
        raise DataError(f"{path}: PFM header announces {width}×{height}, scale {scale}: not sane (corrupt file)")
    channels = 3 if fields[0] == b"PF" else 1
    expected = 4 * width * height * channels
    if len(data) - pos != expected:
        state = "truncated" if len(data) - pos < expected else "oversized"
        raise DataError(
            f"{path}: PFM file is {state}: {len(data) - pos} data bytes, expected {expected} for "
            f"{width}×{height}×{channels} float32"
        )
    dtype = "<f4" if scale < 0 else ">f4"  # negative scale = little endian
    arr = np.frombuffer(data, dtype=dtype, offset=pos).reshape(height, width, channels)
    arr = arr[::-1].astype(np.float32)  # rows are stored bottom-to-top
    return arr[..., 0] if channels == 1 else arr


def write_pfm(path: str | os.PathLike, array: np.ndarray, *, scale: float = 1.0) -> None:
    """Write H×W ('Pf') or H×W×3 ('PF') float data as little-endian PFM; H×W×2 flow gets a zero third channel."""
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 3 and arr.shape[2] == 2:
        arr = np.concatenate([arr, np.zeros_like(arr[..., :1])], axis=-1)
    if arr.ndim == 2:
        ident = b"Pf"
    elif arr.ndim == 3 and arr.shape[2] == 3:
        ident = b"PF"
    else:
        raise ValueError(f"PFM holds H×W or H×W×3 (or H×W×2 flow), got shape {arr.shape}")
    if scale <= 0:
        raise ValueError(f"scale must be positive (the sign encodes endianness), got {scale}")
    height, width = arr.shape[:2]
    header = b"%s\n%d %d\n%s\n" % (ident, width, height, repr(-float(scale)).encode())
    body = np.ascontiguousarray(arr[::-1], dtype="<f4").tobytes()
    atomic_write_bytes(path, header + body)


# ---------------------------------------------------------------- images and masks


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an 8- or 16-bit image as H×W×3 float32 RGB in [0, 1]; grey is promoted to 3 channels."""
    img = _decode_png(path, "image")
    if img.dtype == np.uint8:
        scale = 255.0
    elif img.dtype == np.uint16:
        scale = 65535.0
    elif img.dtype == np.float32:
        scale = 1.0
    else:
        raise DataError(f"{path}: unsupported image sample type {img.dtype} (use an 8- or 16-bit image)")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    elif img.shape[2] == 1:
        img = np.repeat(img, 3, axis=-1)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise DataError(f"{path}: image has {img.shape[2]} channels, expected 1, 3 or 4")
    return np.clip(img.astype(np.float32) / scale, 0.0, 1.0)


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a mask PNG (e.g. Sintel occlusions/invalid: 255 = set) as H×W bool."""
    img = _decode_png(path, "mask")
    if img.ndim == 3:
        img = img[..., 0]
    threshold = 32767 if img.dtype == np.uint16 else 127
    return img > threshold


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an RGB (H×W×3) or grey (H×W) image; float is taken as [0, 1], uint8/uint16 as is. Format from suffix."""
    img = np.asarray(image)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3)):
        raise ValueError(f"image must be H×W or H×W×3, got shape {img.shape}")
    if img.dtype.kind == "f":
        img = np.clip(np.rint(np.nan_to_num(img) * 255.0), 0, 255).astype(np.uint8)
    elif img.dtype == np.bool_:
        img = img.astype(np.uint8) * 255
    elif img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"image dtype must be float, bool, uint8 or uint16, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    suffix = Path(path).suffix.lower() or ".png"
    _write_encoded(path, img, suffix)


def _write_encoded(path: str | os.PathLike, img: np.ndarray, suffix: str) -> None:
    """Encode ``img`` (cv2 channel order) with the codec for ``suffix`` and write it atomically."""
    try:
        ok, buf = cv2.imencode(suffix, img)
    except cv2.error:
        ok = False
    if not ok:
        raise DataError(f"cannot encode an image as {suffix!r} for {path} (use .png, .jpg, .ppm, .bmp or .tif)")
    atomic_write_bytes(path, buf.tobytes())
