"""Challenging transformations (DESIGN §1, stage 2 input) and ordinary augmentations, applied consistently.

Every transform is a callable ``t(sample, rng) -> sample`` on a dict of NumPy arrays and returns a new dict
(the input is not modified). Keys:

* ``img1``, ``img2`` — H×W×3 float32 in [0, 1] (required);
* ``flow_fw`` (I1 → I2, on frame 1's grid), ``flow_bw`` (I2 → I1, on frame 2's grid) — H×W×2 float32;
* ``conf_fw`` / ``occ_fw`` / ``valid`` (frame 1's grid) and ``conf_bw`` / ``occ_bw`` (frame 2's grid) — H×W,
  bool, integer 0/1 (treated as bool, dtype kept) or float (dtype kept); conf: 1 = confident, occ: 1 = occluded,
  valid: 1 = flow known. Masks stay binary through resampling, as the paper's M is 0/1: bool and integer masks by
  nearest neighbour, float masks bilinearly and then thresholded at 0.5.
* a sparse ``valid`` (any dtype, some pixel not 1, e.g. KITTI) switches frame 1's fields to nearest sampling, so
  every kept vector is an original measurement (transformed), never a blend with unknown pixels.

Other keys pass through when they are not arrays; an unknown array key raises ValueError (it would silently
stop matching the images). Randomness comes only from the ``np.random.Generator`` argument, so a seeded
generator reproduces the result.

Geometric transforms map frame 1 by an affine A1 and frame 2 by A2 (old pixel → new pixel) and transform the
flow *vectors*: the new forward flow at q is A2(p + wf(p)) − q with p = A1⁻¹ q, the new backward flow at q is
A1(p + wb(p)) − q with p = A2⁻¹ q.

Labels through a geometric transform (DistillFlow §3.4, Fig. 2a): the teacher saw the full frame, so a pixel whose
match leaves the *new* frame (a crop hallucinates that occlusion) keeps the teacher's flow *and its confidence*:
that supervised label is what teaches the student to predict motion out of the frame. Only a pixel whose own
source lies outside the teacher's frame (affine padding) loses it:

    conf'(q) = conf(A⁻¹q) · [A⁻¹q inside the old frame]        (confidence, and GT ``valid`` alike)
    occ'(q)  = occ(A⁻¹q)  ∨ [A⁻¹q outside the old frame]       (the teacher's own occlusion Oᵀ)

The student's occlusion Õ of the transformed pair (its fw-bw check counts a match outside the frame as occluded)
is what gains the out-of-frame pixels, so variant 1's O' = clip(Õ − Oᵀ, 0, 1) is non-zero exactly on the
hallucinated occlusions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import cv2
import numpy as np

from tasks import geometry as geo

Sample = dict[str, Any]
Transform = Callable[[Sample, np.random.Generator], Sample]

FRAME1_MASKS = ("conf_fw", "occ_fw", "valid")
FRAME2_MASKS = ("conf_bw", "occ_bw")
ARRAY_KEYS = ("img1", "img2", "flow_fw", "flow_bw") + FRAME1_MASKS + FRAME2_MASKS


# ----------------------------------------------------------------------------------------------- checks


def check_sample(sample: Sample) -> tuple[int, int]:
    """Validate keys and shapes of a sample dict; return its (H, W)."""
    for key in ("img1", "img2"):
        if key not in sample:
            raise ValueError(f"sample has no {key!r}; keys present: {sorted(sample)}")
    img1, img2 = sample["img1"], sample["img2"]
    if img1.ndim != 3 or img1.shape[2] != 3 or img1.shape != img2.shape:
        raise ValueError(f"img1 and img2 must both be H×W×3, got {img1.shape} and {img2.shape}")
    h, w = img1.shape[:2]
    for key, value in sample.items():
        if not isinstance(value, np.ndarray):
            continue
        if key not in ARRAY_KEYS:
            raise ValueError(f"sample array {key!r} {value.shape} is not one the transforms know; "
                             f"supported keys: {list(ARRAY_KEYS)}")
        want = (h, w, 2) if key.startswith("flow") else (h, w, 3) if key.startswith("img") else (h, w)
        if value.shape != want:
            raise ValueError(f"sample {key!r} has shape {value.shape}, expected {want} to match img1 {img1.shape}")
    return h, w


def to_sample_dict(sample: Any, *, conf_from_occ: bool = False) -> Sample:
    """Turn a :class:`tasks.sample.FlowSample` into a transform dict (``flow`` → ``flow_fw``, ``occ`` → ``occ_fw``)."""
    out: Sample = {"img1": sample.img1, "img2": sample.img2}
    for src, dst in (("flow", "flow_fw"), ("flow_bw", "flow_bw"), ("occ", "occ_fw"), ("occ_bw", "occ_bw"),
                     ("valid", "valid")):
        value = getattr(sample, src, None)
        if value is not None:
            out[dst] = value
    if conf_from_occ:
        for occ_key, conf_key in (("occ_fw", "conf_fw"), ("occ_bw", "conf_bw")):
            if occ_key in out:
                out[conf_key] = ~out.pop(occ_key).astype(bool)
    return out


def _pair_size(size: int | Sequence[int], name: str) -> tuple[int, int]:
    """(H, W) from an int or a pair of positive ints."""
    h, w = (size, size) if isinstance(size, (int, np.integer)) else tuple(size)
    if int(h) < 1 or int(w) < 1:
        raise ValueError(f"{name} must be positive, got {size!r}")
    return int(h), int(w)


def _range(value: Sequence[float] | float, name: str, *, symmetric: bool = False) -> tuple[float, float]:
    """A (lo, hi) range; a scalar means (−v, v) when ``symmetric`` else (v, v)."""
    if np.isscalar(value):
        lo, hi = (-float(value), float(value)) if symmetric else (float(value), float(value))
    else:
        lo, hi = (float(v) for v in value)
    if lo > hi:
        raise ValueError(f"{name} range must satisfy low ≤ high, got {value!r}")
    return lo, hi


# ----------------------------------------------------------------------------------------------- geometry core


def _integer_map(a: np.ndarray) -> bool:
    """True when ``a`` maps pixel centres onto pixel centres (±1 axis-aligned linear part, integer offset)."""
    lin, off = a[:, :2], a[:, 2]
    return bool(np.allclose(np.abs(lin), np.eye(2)) and np.allclose(off, np.rint(off)))


def _warp_image(img: np.ndarray, a: np.ndarray, out_hw: tuple[int, int], *, resize: bool) -> np.ndarray:
    """Resample an image onto the new grid: exact gather for integer maps, area resize, or bilinear warpAffine."""
    h2, w2 = out_hw
    h, w = img.shape[:2]
    if _integer_map(a):
        x, y = geo.apply_affine(geo.invert(a), *geo.pixel_grid(h2, w2))
        xi, yi = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
        if xi.min() >= 0 and yi.min() >= 0 and xi.max() < w and yi.max() < h:
            return np.ascontiguousarray(img[yi, xi], dtype=np.float32)
    if resize:
        return cv2.resize(img, (w2, h2), interpolation=cv2.INTER_AREA).astype(np.float32)
    out = cv2.warpAffine(img, a, (w2, h2), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _sample_mask(mask: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Resample a mask and keep it binary: nearest for bool, bilinear thresholded at 0.5 for float (dtype kept)."""
    if mask.dtype == bool:
        return geo.nearest_sample(mask, x, y)
    return (geo.bilinear_sample(mask.astype(np.float32), x, y, padding="border") >= 0.5).astype(np.float32)


def _and(mask: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Confident/valid only where ``ok`` (keeps bool or float dtype)."""
    return mask & ok if mask.dtype == bool else (mask * ok).astype(np.float32)


def _or(mask: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """Occluded also where ``bad`` (keeps bool or float dtype)."""
    return mask | bad if mask.dtype == bool else np.maximum(mask, bad).astype(np.float32)


def _direction(sample: Sample, out: Sample, *, flow_key: str, mask_keys: Sequence[str], a_src: np.ndarray,
               a_dst: np.ndarray, in_hw: tuple[int, int], out_hw: tuple[int, int], sparse: bool) -> None:
    """Transform one direction's flow and masks: new flow(q) = A_dst(p + w(p)) − A_src(p), p = A_src⁻¹ q."""
    h, w = in_hw
    h2, w2 = out_hw
    qx, qy = geo.pixel_grid(h2, w2)
    px, py = geo.apply_affine(geo.invert(a_src), qx, qy)
    src_ok = geo.in_frame(px, py, h, w)
    if sparse:  # every kept sparse GT vector is an original measurement, moved to its nearest new pixel
        px, py = np.clip(np.rint(px), 0, w - 1), np.clip(np.rint(py), 0, h - 1)
    flow = sample.get(flow_key)
    if flow is not None:
        if sparse:
            wv = geo.nearest_sample(flow.astype(np.float32), px, py).astype(np.float64)
        else:
            wv = geo.bilinear_sample(flow, px, py, padding="border").astype(np.float64)
        tx, ty = px + wv[..., 0], py + wv[..., 1]  # p + w(p), old coordinates of the other frame
        nx, ny = geo.apply_affine(a_dst, tx, ty)  # A_dst(p + w(p))
        sx, sy = geo.apply_affine(a_src, px, py)  # A_src(p) (= q for dense flow)
        out[flow_key] = np.stack([nx - sx, ny - sy], axis=-1).astype(np.float32)
    for key in mask_keys:
        if key not in sample:
            continue
        mask = sample[key]
        integer = np.issubdtype(mask.dtype, np.integer)  # e.g. uint8 0/1 from a shard: handled as bool
        m = _sample_mask(mask != 0 if integer else mask, px, py)
        # conf'/valid' = m(A⁻¹q)·[A⁻¹q in the old frame]; occ' = m(A⁻¹q) ∨ [A⁻¹q outside]; never the match (§3.4)
        m = _or(m, ~src_ok) if key.startswith("occ") else _and(m, src_ok)
        out[key] = m.astype(mask.dtype) if integer else m


def warp_sample(sample: Sample, a1: np.ndarray, a2: np.ndarray, out_hw: tuple[int, int], *,
                resize: bool = False) -> Sample:
    """Apply affine ``a1`` to frame 1 and ``a2`` to frame 2 (old → new pixel, 2×3), output size ``out_hw``.

    Images are resampled (area resize when ``resize``, else bilinear with reflected borders, exact for
    integer maps); flow vectors, confidence and occlusion follow the rule of the module docstring.
    """
    h, w = check_sample(sample)
    out = dict(sample)
    out["img1"] = _warp_image(sample["img1"], a1, out_hw, resize=resize)
    out["img2"] = _warp_image(sample["img2"], a2, out_hw, resize=resize)
    valid = sample.get("valid")
    sparse = valid is not None and not bool(np.all(valid >= 1))  # bool, 0/1 integer or float valid alike
    _direction(sample, out, flow_key="flow_fw", mask_keys=FRAME1_MASKS, a_src=a1, a_dst=a2, in_hw=(h, w),
               out_hw=out_hw, sparse=sparse)
    _direction(sample, out, flow_key="flow_bw", mask_keys=FRAME2_MASKS, a_src=a2, a_dst=a1, in_hw=(h, w),
               out_hw=out_hw, sparse=False)
    return out


# ----------------------------------------------------------------------------------------------- transforms


class Compose:
    """Apply transforms in order with the same generator."""

    def __init__(self, transforms: Sequence[Transform]) -> None:
        self.transforms = list(transforms)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        for t in self.transforms:
            sample = t(sample, rng)
        return sample

    def __repr__(self) -> str:
        return f"Compose({self.transforms!r})"


@dataclass
class RandomApply:
    """Apply ``transform`` with probability ``p`` (one draw from the generator every call, applied or not)."""

    transform: Transform
    p: float = 0.5

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"RandomApply probability must be in [0, 1], got {self.p!r}")
        return self.transform(sample, rng) if rng.random() < self.p else dict(sample)


@dataclass
class RandomCrop:
    """Crop the same random H×W window from both frames (flow vectors and confidence unchanged, even where a
    match leaves the window: the hallucinated occlusions the student learns)."""

    size: int | tuple[int, int]

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        h, w = check_sample(sample)
        ch, cw = _pair_size(self.size, "crop size")
        if ch > h or cw > w:
            raise ValueError(f"crop size {(ch, cw)} is larger than the image {sample['img1'].shape}")
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        a = geo.translation(-x0, -y0)
        return warp_sample(sample, a, a, (ch, cw))


@dataclass
class RandomFlip:
    """Mirror both frames horizontally / vertically with the given probabilities (flow signs follow)."""

    horizontal: float = 0.5
    vertical: float = 0.0

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        h, w = check_sample(sample)
        fx = rng.random() < self.horizontal
        fy = rng.random() < self.vertical
        if not (fx or fy):
            return dict(sample)
        # x' = W − 1 − x (horizontal), y' = H − 1 − y (vertical)
        a = np.array([[-1.0 if fx else 1.0, 0.0, w - 1.0 if fx else 0.0],
                      [0.0, -1.0 if fy else 1.0, h - 1.0 if fy else 0.0]])
        return warp_sample(sample, a, a, (h, w))


@dataclass
class RandomDownscale:
    """Resize both frames by one random factor in ``scale`` (≤ 1 shrinks; never below ``min_size``)."""

    scale: tuple[float, float] = (0.6, 1.0)
    min_size: int | tuple[int, int] | None = None

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        h, w = check_sample(sample)
        lo, hi = _range(self.scale, "downscale")
        if lo <= 0:
            raise ValueError(f"downscale factors must be > 0, got {self.scale!r}")
        if self.min_size is not None:
            mh, mw = _pair_size(self.min_size, "min_size")
            lo = min(max(lo, mh / h, mw / w), max(hi, 1.0))  # never shrink below the crop; never upscale for it
            hi = max(hi, lo)
        s = float(rng.uniform(lo, hi))
        out_hw = (max(1, int(round(h * s))), max(1, int(round(w * s))))
        if self.min_size is not None:
            out_hw = (max(out_hw[0], min(mh, h)), max(out_hw[1], min(mw, w)))
        if out_hw == (h, w):
            return dict(sample)
        a = geo.resize_affine((h, w), out_hw)
        return warp_sample(sample, a, a, out_hw, resize=True)


@dataclass
class RandomAffine:
    """6-parameter affine (as in Spatial Transformer Networks) on both frames, plus a small per-frame jitter.

    A1 = T(t) R(θ) S(s·√a, s/√a) about the image centre with log-uniform scale ``s``, stretch ``a``, rotation
    θ (degrees) and translation t (fraction of W, H); A2 = J ∘ A1 with J drawn from the ``relative_*`` ranges,
    so frame 2 moves slightly with respect to frame 1 and the flow changes accordingly.
    """

    scale: tuple[float, float] = (0.9, 1.3)
    stretch: tuple[float, float] = (0.95, 1.05)
    rotation: float = 10.0
    translation: float = 0.05
    relative_scale: tuple[float, float] = (0.97, 1.03)
    relative_rotation: float = 1.5
    relative_translation: float = 0.02

    def _draw(self, rng: np.random.Generator, h: int, w: int, *, scale, stretch, rotation, translation) -> np.ndarray:
        """One similarity-plus-stretch matrix about the image centre."""
        slo, shi = _range(scale, "scale")
        alo, ahi = _range(stretch, "stretch")
        if slo <= 0 or alo <= 0:
            raise ValueError(f"scale and stretch must be > 0, got {scale!r} and {stretch!r}")
        s = float(np.exp(rng.uniform(np.log(slo), np.log(shi))))
        a = float(np.exp(rng.uniform(np.log(alo), np.log(ahi))))
        theta = np.deg2rad(rng.uniform(*_range(rotation, "rotation", symmetric=True)))
        tlo, thi = _range(translation, "translation", symmetric=True)
        shift = (rng.uniform(tlo, thi) * w, rng.uniform(tlo, thi) * h)
        center = ((w - 1) / 2.0, (h - 1) / 2.0)
        return geo.similarity(scale=(s * np.sqrt(a), s / np.sqrt(a)), rotation=theta, center=center, shift=shift)

    def matrices(self, rng: np.random.Generator, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        """Draw (A1, A2) for an H×W pair."""
        a1 = self._draw(rng, h, w, scale=self.scale, stretch=self.stretch, rotation=self.rotation,
                        translation=self.translation)
        jitter = self._draw(rng, h, w, scale=self.relative_scale, stretch=(1.0, 1.0),
                            rotation=self.relative_rotation, translation=self.relative_translation)
        return a1, geo.compose(jitter, a1)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        h, w = check_sample(sample)
        a1, a2 = self.matrices(rng, h, w)
        return warp_sample(sample, a1, a2, (h, w))


# YIQ colour space, for hue rotation about the grey axis
_RGB2YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ2RGB = np.linalg.inv(_RGB2YIQ)
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


@dataclass
class ColorJitter:
    """Photometric changes with the same parameters for both frames (flow untouched), plus a small per-frame jitter.

    brightness is a multiplicative exposure factor (< 1 under-, > 1 over-exposure, clipped), contrast scales
    around the pair's mean grey, saturation around each pixel's grey, hue rotates chroma by a fraction of a turn,
    gamma is applied as I^γ. ``per_frame`` adds an independent brightness factor 1 ± per_frame to each frame.
    A ``None`` disables that change.
    """

    brightness: tuple[float, float] | None = (0.6, 1.5)
    contrast: tuple[float, float] | None = (0.7, 1.3)
    saturation: tuple[float, float] | None = (0.5, 1.5)
    hue: float | None = 0.08
    gamma: tuple[float, float] | None = (0.7, 1.5)
    per_frame: float = 0.02

    def params(self, rng: np.random.Generator) -> dict[str, float]:
        """Draw the shared parameters (identity values where disabled)."""
        def draw(rng_range, default, *, log=True):
            if rng_range is None:
                return default
            lo, hi = _range(rng_range, "colour")
            return float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if log else float(rng.uniform(lo, hi))
        return {
            "gamma": draw(self.gamma, 1.0), "brightness": draw(self.brightness, 1.0),
            "contrast": draw(self.contrast, 1.0), "saturation": draw(self.saturation, 1.0),
            "hue": 0.0 if self.hue is None else float(rng.uniform(-self.hue, self.hue)),
        }

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        check_sample(sample)
        p = self.params(rng)
        extra = [1.0 + float(rng.uniform(-self.per_frame, self.per_frame)) for _ in range(2)]
        imgs = [np.clip(sample[k].astype(np.float32), 0.0, 1.0) ** p["gamma"] for k in ("img1", "img2")]
        mean_grey = float(np.mean([img @ _LUMA for img in imgs]))
        c, s = np.cos(2 * np.pi * p["hue"]), np.sin(2 * np.pi * p["hue"])
        rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        hue_mat = (_YIQ2RGB @ rot @ _RGB2YIQ).astype(np.float32)
        out = dict(sample)
        for key, img, e in zip(("img1", "img2"), imgs, extra):
            img = img * (p["brightness"] * e)
            img = mean_grey + p["contrast"] * (img - mean_grey)
            grey = (img @ _LUMA)[..., None]
            img = grey + p["saturation"] * (img - grey)
            if p["hue"]:
                img = img @ hue_mat.T
            out[key] = np.clip(img, 0.0, 1.0).astype(np.float32)
        return out


@dataclass
class SuperpixelNoise:
    """Fill 8–16 random SLIC superpixels (~200 segments) of I2 with uniform noise; I1, flow and masks unchanged.

    The teacher's flow and confidence are kept on purpose: the teacher saw the clean I2, so its label stays
    right, and the student must predict the motion of those pixels without seeing them (a hallucinated
    occlusion, caught by variant 1's O' = clip(Õ − Oᵀ, 0, 1)).
    """

    n_segments: int = 200
    n_min: int = 8
    n_max: int = 16
    compactness: float = 10.0

    def segment_mask(self, img2: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The H×W bool mask of the chosen segments (draws from ``rng`` exactly as ``__call__`` does)."""
        from skimage.segmentation import slic

        if not 1 <= self.n_min <= self.n_max:
            raise ValueError(f"need 1 ≤ n_min ≤ n_max, got n_min={self.n_min}, n_max={self.n_max}")
        segments = slic(img2.astype(np.float64), n_segments=self.n_segments, compactness=self.compactness,
                        start_label=0, channel_axis=-1)
        labels = np.unique(segments)
        k = min(int(rng.integers(self.n_min, self.n_max + 1)), labels.size)
        chosen = rng.choice(labels, size=k, replace=False)
        return np.isin(segments, chosen)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        check_sample(sample)
        img2 = sample["img2"]
        mask = self.segment_mask(img2, rng)
        noise = rng.random(img2.shape, dtype=np.float32)
        out = dict(sample)
        out["img2"] = np.where(mask[..., None], noise, img2).astype(np.float32)
        return out


def hallucinated_occlusion(occ_student: np.ndarray, occ_teacher: np.ndarray) -> np.ndarray:
    """O' = clip(Õ − Oᵀ, 0, 1): pixels occluded for the student but not for the teacher (DESIGN variant 1)."""
    if occ_student.shape != occ_teacher.shape:
        raise ValueError(f"occ_student {occ_student.shape} and occ_teacher {occ_teacher.shape} must match")
    diff = occ_student.astype(np.float32) - occ_teacher.astype(np.float32)  # Õ − Oᵀ
    return np.clip(diff, 0.0, 1.0)


# ----------------------------------------------------------------------------------------------- builders


def challenging_transforms(crop_size: int | tuple[int, int], *, affine: bool = True,
                           downscale: tuple[float, float] | None = (0.7, 1.0), color: bool = True,
                           superpixels: bool = True, n_segments: int = 200, n_min: int = 8,
                           n_max: int = 16) -> Compose:
    """Stage-2 input: affine → downscale → crop → colour → superpixel noise on I2 (DESIGN §1)."""
    steps: list[Transform] = []
    if affine:
        steps.append(RandomAffine())
    if downscale is not None:
        steps.append(RandomDownscale(scale=downscale, min_size=crop_size))
    steps.append(RandomCrop(crop_size))
    if color:
        steps.append(ColorJitter())
    if superpixels:
        steps.append(SuperpixelNoise(n_segments=n_segments, n_min=n_min, n_max=n_max))
    return Compose(steps)


def standard_augmentations(crop_size: int | tuple[int, int], *, flip: float = 0.5, affine: float = 0.0,
                           max_scale: float = 0.15, max_rotation_deg: float = 3.0, max_translation: float = 0.03,
                           color: float = 1.0) -> Compose:
    """Stage 1 / supervised training: horizontal flip, a zoom-in affine (scale, rotation, translation) with
    probability ``affine``, random crop, mild colour jitter (the paper augments both kinds of training)."""
    steps: list[Transform] = []
    if flip > 0:
        steps.append(RandomFlip(horizontal=flip, vertical=0.0))
    if affine > 0:
        # zoom in (scale ≥ 1) so that little of the output samples outside the frame
        steps.append(RandomApply(RandomAffine(scale=(1.0, 1.0 + max_scale), stretch=(1.0, 1.0),
                                              rotation=max_rotation_deg, translation=max_translation,
                                              relative_scale=(0.99, 1.01), relative_rotation=0.5 * max_rotation_deg,
                                              relative_translation=0.5 * max_translation), p=affine))
    steps.append(RandomCrop(crop_size))
    if color > 0:
        steps.append(RandomApply(ColorJitter(brightness=(0.8, 1.25), contrast=(0.8, 1.2), saturation=(0.8, 1.2),
                                             hue=0.03, gamma=(0.9, 1.1), per_frame=0.01), p=color))
    return Compose(steps)
