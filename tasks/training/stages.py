"""The paper's stages as objectives for :func:`tasks.training.train.train`, and one function per stage to run it.

- teacher (stage 1): L1 = Lpho + 0.1·Lsmo with fw-bw occlusion masks, after a warm-up on all pixels;
- student (stage 2): variant 2, L2_2 = Ldis + 0.1·Lsmo on precomputed pseudo-labels seen through the challenging
  transformations; variant 1, L2_1 = Lpho + Locc + 0.1·Lsmo;
- fine-tuning: Lsup on standardised inputs; semi-supervised: GT pairs (repeated n2/n1 times) mixed with
  self-annotated pairs.
"""

from __future__ import annotations

import hashlib
from collections import Counter, OrderedDict
from functools import lru_cache
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ..config import FLOW_LEVELS, AugmentConfig, Config, FinetuneConfig, TransformConfig, config_hash
from ..data.batching import ConcatPairs, collate, item_rng, sample_indices
from ..data.datasets import open_dataset
from ..data.transforms import (
    ColorJitter,
    Compose,
    RandomAffine,
    RandomApply,
    RandomCrop,
    RandomDownscale,
    SuperpixelNoise,
    standard_augmentations,
)
from ..errors import ConfigError, DataError
from ..infer import FlowModel
from ..io.checkpoint import checkpoint_fingerprint, load_model_weights
from ..io.modelfile import DEFAULT_LEVELS, network_options
from ..io.storage import locate
from ..labels.shards import FrameReader, read_shard, shard_rows
from ..method import losses
from ..method.occlusion import fb_occlusion
from ..runtime import choose_device, predict_pair
from .curves import CurveOptions
from .resolve import (  # noqa: F401 (the real-frame rules, importable from here as before)
    CROP_FRACTION,
    CROP_MULTIPLE,
    MIN_CROP,
    pretrain_config,
    pretrain_on,
    real_data,
    relative_crop,
    resolve_real_defaults,
    smallest_frame,
    trained_start,
)
from .train import (
    ALONE,
    Progress,
    Replicas,
    TrainResult,
    build_stage_model,
    confidence_weighted_downsample,
    resize_to_at_least,
    seed_everything,
    train,
)


def stage_augmentations(crop: tuple[int, int], aug: AugmentConfig) -> Compose:
    """Stage 1 / fine-tuning augmentation of the config (flip, zoom-in affine, crop, colour)."""
    return standard_augmentations(crop, flip=aug.flip_prob, affine=aug.affine_prob, max_scale=aug.max_scale,
                                  max_rotation_deg=aug.max_rotation_deg, max_translation=aug.max_translation,
                                  color=aug.color_prob)


def open_training_data(specs: Sequence[str]) -> ConcatPairs:
    """All pairs of the given dataset SPECs, as one list."""
    return ConcatPairs([open_dataset(s) for s in specs])


def teacher_seed(cfg: Config, index: int) -> int:
    """Each teacher its own seed."""
    return cfg.seed * 1000 + index


# ---------------------------------------------------------------------------------------------------------------
# Stage 1: teacher

class TeacherObjective:
    """Unsupervised stage 1 on unlabelled pairs with the ordinary augmentations."""

    name = "teacher"
    input_norm = "unit"

    def __init__(self, cfg: Config, data: ConcatPairs, *, seed: int, replicas: Replicas = ALONE):
        self.cfg, self.data, self.seed, self.replicas = cfg, data, seed, replicas
        t = cfg.teacher
        self.crop = tuple(t.crop)
        self.augment = stage_augmentations(self.crop, t.augment)
        self.warmup_steps = t.warmup_steps

    def make_batch(self, step: int, *, slots: Sequence[int] | None = None) -> dict[str, torch.Tensor]:
        """The batch of ``step``, or only its global ``slots`` (one data-parallel replica's share)."""
        idx = sample_indices(step, batch_size=self.cfg.teacher.batch_size, n=len(self.data), seed=self.seed)
        items = []
        for slot in slots if slots is not None else range(len(idx)):
            s = self.data.images(idx[slot])
            d = resize_to_at_least({"img1": s.img1, "img2": s.img2}, self.crop)
            d = self.augment(d, item_rng(seed=self.seed, step=step, slot=slot))
            items.append({"img1": d["img1"], "img2": d["img2"]})
        return collate(items)

    def loss(self, model, batch, step):
        t = self.cfg.teacher
        fw, bw = predict_pair(model, batch["img1"], batch["img2"])
        # Warm-up: photometric loss on all pixels first, to avoid the trivial "everything occluded" solution.
        use_occ = t.occlusion and step >= self.warmup_steps
        after = step >= self.warmup_steps and t.level_weights_after_warmup is not None
        weights = t.level_weights_after_warmup if after else t.level_weights
        total, terms = losses.multiscale_teacher_loss(
            batch["img1"], batch["img2"], fw, bw, weights=weights, photometric=t.photometric,
            smooth_weight=t.smooth_weight, use_occlusion=use_occ, alpha1=self.cfg.alpha1, alpha2=self.cfg.alpha2,
            max_occluded=t.max_occluded if t.max_occluded < 1 else None, global_batch=self.replicas)
        return total, _scalars(dict(terms, flow_px=flow_px(fw[0])))


def flow_px(flow: torch.Tensor) -> torch.Tensor:
    """Mean |w| in pixels of a B×2×H×W flow, detached: the degenerate-training guards' collapse figure."""
    return torch.linalg.vector_norm(flow.detach(), dim=1).mean()


def student_loss_floor(cfg: Config) -> float | None:
    """The loss of a student that copies its pseudo-labels exactly and predicts a smooth (zero) flow: Ldis of a
    perfect copy is ψ(0) per component, direction and level, so L2_2 >= 2·2·ψ(0)·Σ level weights; None for the
    occlusion view (its photometric term has no such floor)."""
    if cfg.student.variant != 2:
        return None
    levels = sum(cfg.student.level_weights[:FLOW_LEVELS])
    return float(2 * 2 * losses.robust(torch.zeros(())) * levels)


def _scalars(terms: dict) -> dict:
    """The scalar terms for the log, detached and left on the device (train() reads them only when it logs)."""
    return {k: v.detach() if torch.is_tensor(v) else float(v) for k, v in terms.items()
            if (torch.is_tensor(v) and v.numel() == 1) or isinstance(v, (int, float))}


def teacher_stage_hash(cfg: Config, *, init: str | Path | None = None, index: int = 0) -> str:
    """What a finished teacher must have been trained with to be reused: the teacher config and, when the teachers
    start from ``teacher.init_checkpoint`` or the run's synthetic pre-training, that checkpoint's content (its
    sha256), not only its path. ``init``: where that checkpoint is read (a run's pinned copy of the init checkpoint,
    or the pre-training's final checkpoint, required when it is on; default the configured path of teacher
    ``index``)."""
    base = config_hash(cfg, section="teacher")
    if not trained_start(cfg):
        return base
    start = init or cfg.teacher.init_checkpoint_of(index)
    if not start:
        raise ConfigError("teacher.pretrain is on (auto turns it on for real training frames without a "
                          "teacher.init_checkpoint), so a teacher starts from the run's synthetic pre-training: pass "
                          "init= its final checkpoint (RUN/pretrain), give teacher.init_checkpoint, or set "
                          "teacher.pretrain=off for a seeded random init")
    return f"{base}:{checkpoint_fingerprint([start])[:16]}"


def load_init_weights(cfg: Config, path: str | Path) -> dict:
    """The model weights of a verified checkpoint to start a stage from; its network must be the config's."""
    state, extra = load_model_weights(path)
    want = (cfg.model.arch, float(cfg.model.width), cfg.model.levels)
    got = (extra.get("arch", want[0]), float(extra.get("width", want[1])),
           network_options(extra).get("levels", DEFAULT_LEVELS))
    if got != want:
        raise ConfigError(f"checkpoint {path} holds a {got[0]} of width {got[1]:g} with {got[2]} pyramid levels, "
                          f"this config trains a {want[0]} of width {want[1]:g} with {want[2]}; set model.arch / "
                          f"model.width / model.levels to the checkpoint's, or start from another checkpoint")
    return state


def model_extra(cfg: Config) -> dict:
    """What every checkpoint of a stage says about its network: arch, width and the fw-bw check's α1, α2 (its
    model.pt keeps them, so a shipped model's confidence mask is the run's)."""
    return {"arch": cfg.model.arch, "width": cfg.model.width, **network_options({"levels": cfg.model.levels}),
            "alpha1": cfg.alpha1, "alpha2": cfg.alpha2}


def train_teacher(cfg: Config, index: int, out_dir: str | Path, *, init: str | Path | None = None,
                  on_progress: Callable[[Progress], None] | None = None, stop_after: int | None = None,
                  warn: Callable[[str], None] | None = None, replicas: Replicas = ALONE) -> TrainResult:
    """Train (or resume) teacher ``index`` into ``out_dir``; ``init``: where ``teacher.init_checkpoint`` is read
    (a run's pinned copy of it; default the configured path); ``replicas``: this process's data-parallel share."""
    seed = teacher_seed(cfg, index)
    seed_everything(seed)
    model = build_stage_model(cfg)
    data = open_training_data(cfg.train_data)
    objective = TeacherObjective(cfg, data, seed=seed, replicas=replicas)
    source = init or cfg.teacher.init_checkpoint_of(index)
    extra = {**model_extra(cfg), "config_hash": teacher_stage_hash(cfg, init=source),
             "teacher": index, "seed": seed,
             "init_from": cfg.teacher.init_checkpoint_of(index) or (source and str(source))}
    init_state = load_init_weights(cfg, source) if source else None
    return train(objective, model, cfg.teacher, out_dir=out_dir, seed=seed, device=choose_device(cfg.device),
                 extra=extra, init_state=init_state, on_progress=on_progress, stop_after=stop_after, warn=warn,
                 replicas=replicas, curves=CurveOptions.of(cfg, predictor=FlowModel))


# ---------------------------------------------------------------------------------------------------------------
# Stage 2: student, reading the pseudo-label shards

class _Shard:
    """One shard as a reader holds it: its parsed table (until every row is decoded, when kept), the rows it keeps
    decoded (a kept shard's, by row number) and whether the budget was asked about it yet."""

    __slots__ = ("table", "rows", "kept", "asked")

    def __init__(self, table) -> None:
        self.table, self.rows, self.kept, self.asked = table, {}, False, False


class ShardStream:
    """The rows of a list of shards in a seeded shuffle through a window of shards, as a shuffle buffer would mix
    them (DDFlow's input shuffles through 5000 samples; the shards are runs of consecutive pairs of one video).

    Epoch ``e`` permutes the shards (seeded by ``(seed, e)``) and cuts the permutation into *windows* of
    ``shuffle_shards`` consecutive shards (the last one may be shorter); the epoch's stream is the windows one after
    another, each the rows of its shards in one seeded permutation of all of them (seeded by ``(seed, e)`` and the
    window's shards). So a batch draws its rows from up to ``shuffle_shards`` shards, every row comes once an epoch,
    and sample ``k`` of the run is a pure function of ``(seed, k)`` (:meth:`locate`): a resumed run, any number of
    loader workers and data-parallel replicas (which take disjoint slots of each step) see the same rows.
    ``shuffle_shards = 1`` is the shard-blocked order (each shard's rows permuted within it).

    A row is decoded when it is first asked for, not with the rest of its shard: a loader worker (each holds its own
    copy of the stream) decodes only the rows of the steps it builds, and a data-parallel replica only those of its
    slots, so every row is decoded once per epoch in all, whatever the number of workers (each of them reads and
    sha256-checks the shard's bytes it uses rows of). A worker that owns the steps of one window
    (:meth:`group`, the loader's spans) reads each of its shards once an epoch. Decoded shards are *kept* (across
    epochs: never read or decoded again) while their decoded size fits ``cache_mb``; the shards beyond it stream
    through the reader's *open* shards, the ``max(window, shuffle_shards + 1)`` most recently read (a window and the
    next one's first shard, for a batch that straddles them), read once an epoch, each decoded row handed out and
    not held (a row comes once an epoch). Memory is therefore bounded by ``cache_mb`` plus the parsed (encoded)
    tables of ``max(window, shuffle_shards + 1)`` shards, about ``(shuffle_shards + 1) × rows per shard`` encoded
    rows, plus the rows of the batches in flight. An epoch visits every shard once, so a budget that holds a
    fraction ``f`` of the data saves ``f`` of the reading (a plain LRU over a cyclic scan larger than itself would
    save nothing). A kept shard holds its parsed table (uncounted in ``cache_mb``) until this reader has decoded all
    its rows. Rows are read-only arrays: a transform that wrote into one would change later epochs.
    """

    def __init__(self, shard_paths: Sequence[str | Path], *, seed: int, cache_mb: float = 0.0, window: int = 2,
                 shuffle_shards: int = 1, sha256: Sequence[str] | None = None):
        import pyarrow.parquet as pq

        if not shard_paths:
            raise DataError("no pseudo-label shards to train the student on; run `distillflow label` first")
        if cache_mb < 0 or window < 1 or shuffle_shards < 1:
            raise ValueError(f"need cache_mb >= 0, window >= 1 and shuffle_shards >= 1, got cache_mb={cache_mb}, "
                             f"window={window}, shuffle_shards={shuffle_shards}")
        self.paths = [str(p) for p in shard_paths]
        if sha256 is not None and len(sha256) != len(self.paths):
            raise ValueError(f"got {len(sha256)} sha256 values for {len(self.paths)} shards")
        #: the sha256 the label manifest recorded per shard: each shard is checked against it whenever it is read
        self.sha256 = [str(h).lower() for h in sha256] if sha256 is not None else None
        self.counts = [pq.ParquetFile(p).metadata.num_rows for p in self.paths]
        self.n = int(sum(self.counts))
        if self.n == 0:
            raise DataError(f"the pseudo-label shards {self.paths} hold no rows; relabel with `distillflow label`")
        self.seed = seed
        self.cache_bytes = int(cache_mb * 2**20)
        #: shards whose rows are mixed in one permutation (the shuffle window)
        self.shuffle_shards = min(int(shuffle_shards), len(self.paths))
        #: shards a reader holds open at once: a whole shuffle window and the next one's first shard
        self.window = max(window, self.shuffle_shards + 1)
        self._reset()

    def _reset(self) -> None:
        self._kept: dict[int, _Shard] = {}  # shards whose decoded rows are held for the whole run (within cache_bytes)
        self.kept_bytes = 0
        self._window: OrderedDict[int, _Shard] = OrderedDict()  # the most recently read of the others
        self._frames = None  # one FrameReader for the stream (frames by reference: its datasets stay open)
        self._plans: OrderedDict[tuple[int, int], tuple] = OrderedDict()  # the last windows' row permutations
        #: shards read (bytes, sha256, Parquet) so far, and rows decoded so far (the same again when not kept)
        self.reads = self.decodes = 0
        #: rows decoded per (epoch, shard): 1 × the shard's rows per epoch at most, in all of a run's readers
        self.decoded: Counter = Counter()

    def __len__(self) -> int:
        return self.n

    def __getstate__(self) -> dict:
        """Pickled (to a loader worker) without its decoded rows, opened datasets and cached plans."""
        state = dict(self.__dict__)
        for key in ("_kept", "kept_bytes", "_window", "_frames", "_plans", "reads", "decodes", "decoded"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._reset()

    def counters(self) -> dict:
        """This reader's reads, decodes and rows decoded per (epoch, shard), to be summed over a run's readers."""
        return {"reads": self.reads, "decodes": self.decodes, "decoded": dict(self.decoded)}

    def _epoch_plan(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        """The epoch's shard permutation and where each of its windows starts in the epoch's stream (and ends: the
        last entry is the epoch's length)."""
        return _epoch_windows(tuple(self.counts), self.seed, epoch, self.shuffle_shards)

    def _window_plan(self, epoch: int, window: int) -> tuple[np.ndarray, np.ndarray]:
        """(shard, row) of every position of window ``window`` of ``epoch``, in its seeded permutation."""
        key = (epoch, window)
        if key in self._plans:
            return self._plans[key]
        order, _ = self._epoch_plan(epoch)
        shards = [int(i) for i in order[window * self.shuffle_shards:(window + 1) * self.shuffle_shards]]
        pool_shard = np.concatenate([np.full(self.counts[i], i, dtype=np.int64) for i in shards])
        pool_row = np.concatenate([np.arange(self.counts[i], dtype=np.int64) for i in shards])
        # seeded by the window's shards: one shard alone is permuted as the shard-blocked order always was
        perm = np.random.default_rng([self.seed, epoch, *shards, 32452843]).permutation(len(pool_row))
        self._plans[key] = plan = (pool_shard[perm], pool_row[perm])
        while len(self._plans) > 4:
            self._plans.popitem(last=False)
        return plan

    def group(self, k: int) -> tuple[int, int]:
        """(epoch, window) of sample ``k``: a loader worker that owns the steps of one window reads its shards once."""
        epoch, pos = divmod(k, self.n)
        _, starts = self._epoch_plan(epoch)
        return epoch, int(np.searchsorted(starts, pos, side="right") - 1)

    def _shard(self, shard: int) -> _Shard:
        """The shard's entry, read (bytes, sha256, Parquet; no row decoded) into the window when not held."""
        if shard in self._kept:
            return self._kept[shard]
        if shard in self._window:
            self._window.move_to_end(shard)
            return self._window[shard]
        entry = _Shard(self._read(shard) if self.sha256 else read_shard(self.paths[shard]))
        self.reads += 1
        self._window[shard] = entry
        while len(self._window) > self.window:
            self._window.popitem(last=False)
        return entry

    def _row(self, shard: int, index: int, *, epoch: int) -> dict:
        """Row ``index`` of ``shard``, decoded now unless kept."""
        entry = self._shard(shard)
        row = entry.rows.get(index)
        if row is not None:
            return row
        self._frames = self._frames or FrameReader()
        row, = shard_rows(entry.table, frames=self._frames, rows=[index])
        size = 0
        for value in row.values():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
                size += value.nbytes
        self.decodes += 1
        self.decoded[(epoch, shard)] += 1
        if not entry.asked:
            entry.asked = True
            self._keep_if_it_fits(shard, entry, size * self.counts[shard])  # a shard's rows are of one size
        if entry.kept:
            entry.rows[index] = row
            if len(entry.rows) == self.counts[shard]:
                entry.table = None  # every row decoded and kept: the table is not needed again
        return row

    def _keep_if_it_fits(self, shard: int, entry: _Shard, size: int) -> None:
        """Move a shard from the window to the kept ones when its decoded ``size`` fits the budget."""
        if self.kept_bytes + size > self.cache_bytes:
            return
        entry.kept = True
        self.kept_bytes += size
        self._kept[shard] = self._window.pop(shard)

    def _read(self, shard: int):
        """The shard's table, parsed from the very bytes whose sha256 was checked (no window for a swap between
        the check and the read); DataError when they differ from the manifest's."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        fs, location = locate(self.paths[shard])
        data = fs.read_bytes(location)
        digest = hashlib.sha256(data).hexdigest()
        if digest != self.sha256[shard]:
            raise DataError(f"pseudo-label shard {location} changed since it was labelled: its sha256 is "
                            f"{digest[:16]}…, the label manifest records {self.sha256[shard][:16]}…; the student does "
                            f"not train on it. Rerun `distillflow run` (or `distillflow label`) to recompute it")
        try:
            return pq.read_table(pa.BufferReader(data), page_checksum_verification=True)
        except (pa.ArrowException, OSError) as err:
            raise DataError(f"shard {location} cannot be read as Parquet ({err}); rerun `distillflow label`") from err

    def locate(self, k: int) -> tuple[int, int, int, int]:
        """(epoch, window, shard, row number inside the shard) of sample ``k`` of the endless stream."""
        epoch, window = self.group(k)
        _, starts = self._epoch_plan(epoch)
        shards, rows = self._window_plan(epoch, window)
        at = k - epoch * self.n - int(starts[window])
        return epoch, window, int(shards[at]), int(rows[at])

    def row(self, k: int) -> dict:
        """Row ``k`` of the endless stream (sample k of the run)."""
        epoch, _, shard, index = self.locate(k)
        return self._row(shard, index, epoch=epoch)


@lru_cache(maxsize=8)
def _epoch_windows(counts: tuple[int, ...], seed: int, epoch: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The shard permutation of ``epoch`` and the starts of its windows of ``size`` shards (then the epoch's end)."""
    order = np.random.default_rng([seed, epoch, 15485863]).permutation(len(counts))
    rows = np.array([counts[i] for i in order], dtype=np.int64)
    ends = np.cumsum(rows)[size - 1::size]
    if len(ends) == 0 or ends[-1] != rows.sum():
        ends = np.append(ends, rows.sum())
    return order, np.concatenate([[0], ends])


def student_transforms(crop: tuple[int, int], tc: TransformConfig) -> Compose:
    """The challenging transformations of the config: affine → downscale → crop → colour → superpixel noise."""
    steps = []
    if tc.affine_prob > 0:
        steps.append(RandomApply(RandomAffine(scale=(1 - tc.max_scale, 1 + tc.max_scale),
                                              rotation=tc.max_rotation_deg, translation=tc.max_translation),
                                 p=tc.affine_prob))
    if tc.downscale_prob > 0:
        steps.append(RandomApply(RandomDownscale(scale=(tc.min_downscale, 1.0), min_size=crop, pad=tc.downscale_pad),
                                 p=tc.downscale_prob))
    steps.append(RandomCrop(crop))
    if tc.color_prob > 0:
        steps.append(RandomApply(ColorJitter(), p=tc.color_prob))
    if tc.superpixel_prob > 0:
        steps.append(RandomApply(SuperpixelNoise(n_segments=tc.superpixel_segments), p=tc.superpixel_prob))
    return Compose(steps)


class StudentObjective:
    """Stage 2 on the shards: variant 2 (confidence view) or variant 1 (occlusion view)."""

    name = "student"
    input_norm = "unit"

    def __init__(self, cfg: Config, stream: ShardStream, *, seed: int, replicas: Replicas = ALONE):
        self.cfg, self.stream, self.seed, self.replicas = cfg, stream, seed, replicas
        s = cfg.student
        self.crop = tuple(s.crop)
        self.transform = student_transforms(self.crop, s.transforms)

    def make_batch(self, step: int, *, slots: Sequence[int] | None = None) -> dict[str, torch.Tensor]:
        """The batch of ``step``, or only its global ``slots`` (one data-parallel replica's share)."""
        b = self.cfg.student.batch_size
        items = []
        for slot in slots if slots is not None else range(b):
            row = self.stream.row(step * b + slot)
            # the teacher's binary confidence M goes through the transforms as bool (nearest, stays 0/1)
            d = {k: row[k] for k in ("img1", "img2", "flow_fw", "flow_bw", "conf_fw", "conf_bw")}
            d = resize_to_at_least(d, self.crop)
            d = self.transform(d, item_rng(seed=self.seed, step=step, slot=slot))
            items.append({k: d[k] for k in ("img1", "img2", "flow_fw", "flow_bw", "conf_fw", "conf_bw")})
        return collate(items)

    def step_group(self, step: int, *, slots: Sequence[int] | None = None) -> tuple[int, int]:
        """(epoch, shuffle window) of the first sample of ``step`` (of its first of ``slots``): the loader workers
        own the steps of one window (tasks.data.batching.SpanLoader), so each shard is read by one of them an
        epoch."""
        first = slots[0] if slots is not None else 0
        return self.stream.group(step * self.cfg.student.batch_size + first)

    def loss(self, model, batch, step):
        s = self.cfg.student
        img1, img2 = batch["img1"], batch["img2"]
        fw, bw = predict_pair(model, img1, img2)
        smooth = losses.smoothness_loss(fw[0], img1) + losses.smoothness_loss(bw[0], img2)
        if s.variant == 2:
            # L2_2 = Ldis + 0.1·Lsmo, Ldis = Σ_k λ_k·Σψ(wᵀ − w̃)·Mᵀ/ΣMᵀ, both directions, λ = student.level_weights
            # (DDFlow's code: [1.0], the full resolution only); ΣM over the global batch of a data-parallel step
            dis = s.level_weights[0] * (
                losses.distillation_loss(fw[0], batch["flow_fw"], batch["conf_fw"], global_batch=self.replicas)
                + losses.distillation_loss(bw[0], batch["flow_bw"], batch["conf_bw"], global_batch=self.replicas))
            # coarser levels: confidence-weighted targets, w_k = area(w·M)/area(M), never averages over unconfident
            # pixels (a level of weight 0 is skipped; validate() allows no more weights than the networks' levels)
            for level, weight in enumerate(s.level_weights[1:], start=1):
                if weight == 0 or level >= len(fw):
                    continue
                size = tuple(fw[level].shape[-2:])
                target_fw, conf_fw = confidence_weighted_downsample(batch["flow_fw"], batch["conf_fw"], size)
                target_bw, conf_bw = confidence_weighted_downsample(batch["flow_bw"], batch["conf_bw"], size)
                dis = dis + weight * (losses.distillation_loss(fw[level], target_fw, conf_fw, global_batch=self.replicas)
                                      + losses.distillation_loss(bw[level], target_bw, conf_bw,
                                                                 global_batch=self.replicas))
            total = dis + s.smooth_weight * smooth
            return total, _scalars({"dis": dis, "smooth": smooth, "flow_px": flow_px(fw[0])})
        # Variant 1: L2_1 = Lpho + Locc + 0.1·Lsmo; Locc over O' = clip(Õ − Oᵀ, 0, 1)
        pho_total, terms = losses.teacher_loss(img1, img2, fw[0], bw[0], photometric=s.photometric,
                                               smooth_weight=0.0, use_occlusion=True,
                                               alpha1=self.cfg.alpha1, alpha2=self.cfg.alpha2,
                                               max_occluded=s.max_occluded if s.max_occluded < 1 else None,
                                               global_batch=self.replicas)
        occ_fw, occ_bw = fb_occlusion(fw[0].detach(), bw[0].detach(), alpha1=self.cfg.alpha1,
                                      alpha2=self.cfg.alpha2)
        occ_loss = (losses.occlusion_distillation_loss(fw[0], batch["flow_fw"], occ_fw, 1 - batch["conf_fw"],
                                                       global_batch=self.replicas)
                    + losses.occlusion_distillation_loss(bw[0], batch["flow_bw"], occ_bw, 1 - batch["conf_bw"],
                                                         global_batch=self.replicas))
        total = pho_total + occ_loss + s.smooth_weight * smooth
        return total, _scalars({"pho": pho_total, "occ": occ_loss, "smooth": smooth, "flow_px": flow_px(fw[0])})


def train_student(cfg: Config, shard_paths: Sequence[str | Path], init_checkpoint: str | Path | None,
                  out_dir: str | Path, *, stage_hash: str | None = None, on_progress: Callable[[Progress], None] | None = None,
                  stop_after: int | None = None, warn: Callable[[str], None] | None = None,
                  shard_sha256: Sequence[str] | None = None, replicas: Replicas = ALONE) -> TrainResult:
    """Train (or resume) the student from the shards, starting from a teacher checkpoint's weights.

    ``shard_sha256`` (the label manifest's hashes): every shard read is checked against it (DataError if changed).
    ``replicas``: this process's data-parallel share.
    """
    seed = cfg.seed * 1000 + 500
    seed_everything(seed)
    model = build_stage_model(cfg)
    init_state = load_init_weights(cfg, init_checkpoint) if init_checkpoint else None
    stream = ShardStream(shard_paths, seed=seed, sha256=shard_sha256, cache_mb=cfg.student.cache_mb,
                         shuffle_shards=cfg.student.shuffle_shards)
    objective = StudentObjective(cfg, stream, seed=seed, replicas=replicas)
    extra = {**model_extra(cfg),
             "config_hash": stage_hash or config_hash(cfg, section="student"),
             "seed": seed, "init_from": str(init_checkpoint) if init_checkpoint else None}
    return train(objective, model, cfg.student, out_dir=out_dir, seed=seed, device=choose_device(cfg.device),
                 extra=extra, init_state=init_state, on_progress=on_progress, stop_after=stop_after, warn=warn,
                 replicas=replicas, curves=CurveOptions.of(cfg, predictor=FlowModel))


# ---------------------------------------------------------------------------------------------------------------
# Supervised fine-tuning and semi-supervised distillation

class SupervisedObjective:
    """Lsup = Σψ(w_gt − w)·V/ΣV on standardised inputs; optional self-annotated rows weighted by their confidence.

    The labelled pairs are repeated ``repeat`` times in the mix (n2/n1 of the paper) when self-annotated rows are
    given, so both sources carry similar weight.
    """

    name = "finetune"
    input_norm = "standardize"

    def __init__(self, stage: FinetuneConfig, labelled: ConcatPairs, *, seed: int,
                 self_annotated: ShardStream | None = None):
        self.stage, self.labelled, self.seed, self.extra = stage, labelled, seed, self_annotated
        self.crop = tuple(stage.crop)
        self.augment = stage_augmentations(self.crop, stage.augment)
        n1 = len(labelled)
        n2 = len(self_annotated) if self_annotated is not None else 0
        self.repeat = max(1, round(n2 / n1)) if n2 else 1
        self.n = n1 * self.repeat + n2

    def _item(self, index: int, rng: np.random.Generator) -> dict:
        n_gt = len(self.labelled) * self.repeat
        if index < n_gt:
            s = self.labelled[index % len(self.labelled)]
            if s.flow is None:
                raise DataError(f"sample {s.sample_id} of the fine-tuning data has no ground-truth flow; "
                                f"fine-tuning needs labelled data (middlebury:, sintel:, kitti2015:, chairs:, ...)")
            valid = s.valid if s.valid is not None else np.isfinite(s.flow).all(axis=2)
            d = {"img1": s.img1, "img2": s.img2, "flow_fw": np.nan_to_num(s.flow), "valid": valid.astype(np.float32)}
        else:
            row = self.extra.row(index - n_gt)
            d = {"img1": row["img1"], "img2": row["img2"], "flow_fw": row["flow_fw"],
                 "valid": row["conf_fw"].astype(np.float32)}
        d = resize_to_at_least(d, self.crop)
        d = self.augment(d, rng)
        return {k: d[k] for k in ("img1", "img2", "flow_fw", "valid")}

    def make_batch(self, step: int) -> dict[str, torch.Tensor]:
        idx = sample_indices(step, batch_size=self.stage.batch_size, n=self.n, seed=self.seed)
        return collate([self._item(i, item_rng(seed=self.seed, step=step, slot=j)) for j, i in enumerate(idx)])

    def loss(self, model, batch, step):
        fw, _ = predict_pair(model, batch["img1"], batch["img2"], input_norm=self.input_norm, both=False)
        sup = losses.supervised_loss(fw[0], batch["flow_fw"], batch["valid"])
        return sup, _scalars({"sup": sup})


def train_finetune(cfg: Config, init_checkpoint: str | Path | None, out_dir: str | Path, *,
                   self_annotated: Sequence[str | Path] | None = None, stage_hash: str | None = None,
                   on_progress: Callable[[Progress], None] | None = None, stop_after: int | None = None,
                   warn: Callable[[str], None] | None = None) -> TrainResult:
    """Supervised fine-tuning on ``cfg.finetune.data`` (plus self-annotated shards for the semi-supervised stage),
    from ``init_checkpoint``'s weights, or from the seeded random init when it is None (a network trained on
    ground truth alone, as benchmarks/learning.py's supervised bound)."""
    seed = cfg.seed * 1000 + (700 if self_annotated else 600)
    seed_everything(seed)
    model = build_stage_model(cfg)
    init_state = load_init_weights(cfg, init_checkpoint) if init_checkpoint is not None else None
    stream = ShardStream(self_annotated, seed=seed, cache_mb=cfg.finetune.cache_mb) if self_annotated else None
    objective = SupervisedObjective(cfg.finetune, open_training_data(cfg.finetune.data), seed=seed,
                                    self_annotated=stream)
    stage = cfg.finetune
    if self_annotated:
        import dataclasses

        stage = dataclasses.replace(stage, steps=cfg.finetune.semi_steps)
        objective.name = "semi"
    extra = {**model_extra(cfg),
             "config_hash": stage_hash or config_hash(cfg, section="finetune"), "seed": seed}
    return train(objective, model, stage, out_dir=out_dir, seed=seed, device=choose_device(cfg.device),
                 extra=extra, init_state=init_state, on_progress=on_progress, stop_after=stop_after, warn=warn,
                 curves=CurveOptions.of(cfg, predictor=FlowModel))
