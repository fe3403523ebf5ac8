"""Typed configuration: dataclasses, presets, YAML files and ``key.path=value`` overrides, and the config hash."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError

PHOTOMETRIC = ("census", "ssim", "brightness", "brightness+ssim")
SCHEDULES = ("constant", "pwcnet_plus", "warmup_then_pwcnet_plus", "disrupted", "step", "one_cycle")
#: ``teacher.members``: which checkpoints of a teacher are its ensemble members
MEMBERS = ("last", "cycles")
CROP_RULES = ("auto", "fixed", "relative")
PRETRAIN = ("auto", "on", "off")
#: ``*.precision``: the dtype of the network's forward (tasks.training.train.AUTOCAST_DTYPES)
PRECISIONS = ("fp32", "bf16", "fp16")
DEVICES = ("auto", "cpu", "cuda")
#: a device name: one of DEVICES, or one CUDA device by index (``cuda:1``)
_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")
#: the networks of models.ARCHS (kept here so a config is checked without importing torch)
ARCHS = ("irr_pwc", "pwc", "flownets", "flownetc")
#: the field of ``teacher.init_checkpoint`` that stands for each teacher's index
INDEX_FIELD = "{index}"
_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


@dataclass
class ModelConfig:
    """Which network and how wide (``width`` multiplies every channel count)."""

    #: the flow network: irr_pwc (the paper's IRR-PWC backbone), pwc (PWC-Net), flownets or flownetc (the paper's
    #: framework generalisation)
    arch: str = "irr_pwc"
    #: channel multiplier of every layer (1.0 = the paper's feature pyramid 16/32/64/96/128/192 channels); smaller
    #: is faster and less accurate
    width: float = 1.0
    #: pyramid levels of irr_pwc: the decoder starts at level ``levels`` (1/2^levels resolution) and refines down to
    #: 1/4; 6 is the paper's (1/64, ±256 px of search at the coarsest level), fewer cost less and pad less on small
    #: frames (frames are padded to a multiple of 2^levels); 3 to 6
    levels: int = 6


@dataclass
class OptimConfig:
    """Adam with a learning-rate schedule (docs/architecture.md, "Learning-rate schedule"), and gradient clipping."""

    #: Adam's learning rate: the first peak of pwcnet_plus, the start of every disrupted cycle, the start of step
    #: (paper: 1e-4 for the unsupervised stages; fine-tuning's 1e-4 is ours, PWC-Net+'s fine-tuning starts at 5e-5)
    lr: float = 1e-4
    #: Adam's L2 weight decay (0 = none)
    weight_decay: float = 0.0
    #: learning-rate schedule: constant; pwcnet_plus (PWC-Net+'s published restarts, mmflow's pwcnet_plus_750k
    #: stretched to the stage's steps: 5 cycles peaking at lr × 1, 0.6, 0.4, 0.2, 0.1, each halved 10 times, the
    #: end annealed to lr / 10240); warmup_then_pwcnet_plus (ours, the paper presets: lr through the teacher's
    #: warm-up, then pwcnet_plus stretched over the steps after it, so the occlusion-aware phase starts at lr; a
    #: stage without a warm-up: pwcnet_plus); disrupted (an exponential decay to cycle_decay per cycle of
    #: cycle_steps, restarted at lr; the old paper reading); step (DDFlow's code: × cycle_decay every cycle_steps);
    #: one_cycle (ours, the short CPU presets: a linear rise from lr / 25 to lr over the first 30 % of the steps,
    #: then a cosine fall to lr / 10⁴, PyTorch's OneCycleLR defaults)
    schedule: str = "constant"
    #: disrupted and step schedules: length of one cycle in steps (DDFlow's code: 80k)
    cycle_steps: int = 100000
    #: disrupted: the factor the lr decays to (exponentially) over a cycle; step: the factor at each cycle's end
    #: (DDFlow: 0.5)
    cycle_decay: float = 0.5
    #: largest global L2 norm of the gradients per step (larger ones are scaled down; 0 = no clipping)
    grad_clip: float = 10.0
    #: consecutive non-finite steps tolerated before training stops with a NumericalError
    max_bad_steps: int = 5


@dataclass
class StageConfig:
    """Settings every training stage shares."""

    #: training steps (iterations) of this stage (paper: teachers 800k with the warm-up, student 600k, fine-tuning
    #: 1,000k)
    steps: int = 1000
    #: pairs per step: the global batch, split over ``workers`` (paper: 4)
    batch_size: int = 4
    #: training crop [height, width] in pixels; a smaller frame is upscaled to cover it first (paper: 320×896 on
    #: KITTI, 384×768 on Sintel)
    crop: list[int] = field(default_factory=lambda: [320, 896])
    #: how the teacher's and the student's crop is chosen (fine-tuning keeps ``crop``): fixed (``crop`` as given),
    #: relative (0.4 of each side of the smallest training frame, to a multiple of 32, at least 64×96, the batch
    #: scaled to keep batch_size·crop pixels per step), or auto (relative when the training data are real frames,
    #: any non-synthetic SPEC; fixed on synthetic data). The chosen crop and batch are what the run hashes
    crop_rule: str = "auto"
    #: steps between checkpoints (full state: model, optimiser, schedule, RNG, step); a stopped stage resumes
    #: from its newest valid one
    ckpt_every: int = 100
    #: checkpoints kept in the stage's folder (older ones are deleted); a teacher's last
    #: labels.members_per_teacher of them are its ensemble members (paper: 5) unless teacher.members=cycles
    keep: int = 5
    #: steps between progress updates (progress bar or log line, with the smoothed loss)
    log_every: int = 10
    optim: OptimConfig = field(default_factory=OptimConfig)
    #: CPUs of the Ray actor that runs this stage (of each worker when ``workers`` > 1); its torch threads follow
    num_cpus: float = 1.0
    #: GPUs of that actor (of each worker); a fraction shares a GPU, 0 = CPU only
    num_gpus: float = 0.0
    #: data-parallel workers (teacher and student): 1 = one actor; N > 1 = a Ray Train job of N DDP workers that
    #: split each step's ``batch_size`` samples (the global batch) in N equal shares (orchestrator/ddp.py)
    workers: int = 1
    #: processes building batches ahead of the step (0 = a thread of the training process; -1 = auto: 0 on CPU,
    #: num_cpus − 1 on a GPU); batches are the same with any number, so it is not part of the config hash
    loader_workers: int = -1
    #: the network's forward in fp32, bf16 or fp16 (autocast; fp16 with loss scaling, CUDA only); the warp grid,
    #: the flow accumulation, census, occlusion and the losses stay float32 either way
    precision: str = "fp32"

    def check_precision(self, name: str, *, device: str) -> None:
        """``precision`` fp16 needs CUDA (loss scaling): refused with ``device`` cpu, or in a pipeline stage whose
        actor gets no GPU (``num_gpus`` 0: Ray gives it the CPU whatever the node has)."""
        if self.precision != "fp16" or (device != "cpu" and self.num_gpus > 0):
            return
        why = "device = 'cpu'" if device == "cpu" else f"{name}.num_gpus = 0 (its Ray actor gets no GPU)"
        raise ConfigError(f"config value {name}.precision = 'fp16' needs a CUDA device (loss scaling), but {why}; "
                          f"set {name}.precision=bf16 (autocast works on CPU) or {name}.precision=fp32, or give the "
                          f"stage a GPU with --set {name}.num_gpus=1")


@dataclass
class AugmentConfig:
    """Geometric and colour augmentation of stage 1 and fine-tuning (the paper uses crop, scale, flip, rotation and
    translation "for both unsupervised and supervised training", milder on KITTI): a horizontal flip, then with
    ``affine_prob`` a zoom-in by up to 1 + ``max_scale`` with a rotation and translation about the centre (both
    frames, plus a small relative jitter of frame 2), then the crop, then colour jitter."""

    #: probability of a horizontal flip of the pair (the flow's x component negated)
    flip_prob: float = 0.5
    #: probability of the zoom-in affine (scale, rotation and translation about the centre, both frames)
    affine_prob: float = 0.5
    #: largest zoom-in of the affine: a scale drawn log-uniformly in [1, 1 + max_scale] (paper preset, KITTI: 0.1)
    max_scale: float = 0.15
    #: largest rotation of the affine in degrees (±; frame 2 turns up to half as much again) (paper preset, KITTI:
    #: 1.5)
    max_rotation_deg: float = 3.0
    #: largest shift of the affine, a fraction of the frame's width and height (±; frame 2 up to half as much
    #: again) (paper preset, KITTI: 0.02)
    max_translation: float = 0.03
    #: probability of a mild colour jitter (brightness 0.8–1.25×, contrast, saturation, hue, gamma; shared by both
    #: frames)
    color_prob: float = 1.0


#: the flows every network of models.ARCHS predicts: flows[0] at full resolution, then 1/4 … 1/64 (models/__init__)
FLOW_LEVELS = 6


def check_level_weights(where: str, weights: list[float]) -> None:
    """``*.level_weights``, finest first: one weight per flow level the networks predict, at least one > 0."""
    _check(1 <= len(weights) <= FLOW_LEVELS and all(w >= 0 for w in weights) and any(w > 0 for w in weights),
           where, weights, f"1 to {FLOW_LEVELS} weights >= 0 (the networks predict {FLOW_LEVELS} flow levels, "
                           f"finest first), at least one > 0, e.g. [1.0]")


def level_weights_key(weights: list[float]) -> list[float]:
    """``weights`` as they train: without trailing zeros (a level of weight 0 is skipped)."""
    out = [float(w) for w in weights]
    while len(out) > 1 and out[-1] == 0:
        out.pop()
    return out


@dataclass
class TeacherConfig(StageConfig):
    """Stage 1: N independent teachers, L1 = Lpho + 0.1·Lsmo after a warm-up on all pixels."""

    #: teachers trained independently, each with its own seed (paper: 2); a larger count on a run trains only the
    #: new ones (--teachers)
    count: int = 2
    #: photometric loss Lpho: census (the paper's: 7×7 soft census), ssim, brightness or brightness+ssim (the
    #: paper's ablation)
    photometric: str = "census"
    #: weight of the edge-aware smoothness term: L1 = Lpho + smooth_weight·Lsmo (paper: 0.1)
    smooth_weight: float = 0.1
    #: leave fw-bw occluded pixels out of Lpho after the warm-up (false: every pixel, the ablation's "no occlusion
    #: handling" row)
    occlusion: bool = True
    #: fraction of the steps trained with the photometric loss on all pixels (paper: 200k of 800k)
    warmup_fraction: float = 0.25
    #: a sample whose fw-bw check marks more than this share occluded gets no mask that step (collapse guard;
    #: 1.0 disables it)
    max_occluded: float = 0.5
    #: weights of the pyramid levels, finest first (flows[0] is the full-resolution flow). DDFlow's code (the
    #: paper does not say) computes every loss on the full-resolution flow only: [1.0]. More entries add coarser
    #: levels, up to the networks' 6, at least one > 0 (the student has its own key, student.level_weights)
    level_weights: list[float] = field(default_factory=lambda: [1.0])
    #: the level weights once the occlusion-aware phase starts (after the warm-up), finest first; ~ (null) =
    #: level_weights throughout. Ours: e.g. [1.0] keeps the coarse levels for the all-pixel warm-up, where they get a
    #: short teacher off zero flow, and puts the loss on the full-resolution flow after it, where coarse levels
    #: average an occluded pixel's motion with its neighbours'
    level_weights_after_warmup: list[float] | None = None
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    #: start every teacher from this checkpoint's weights (e.g. a teacher of the synthetic demo, then adapt it to
    #: your own frames) instead of a seeded random init; a local path or URI, checked like any checkpoint. A
    #: ``{index}`` in it is each teacher's own index: teacher i starts from its own checkpoint, e.g.
    #: RUN/teachers/t{index}/ckpt-00800000.pt continues another run's teachers independently (paper-sintel-train)
    init_checkpoint: str | None = None
    #: start every teacher from a synthetic pre-training trained inside the run (RUN/pretrain/, resumable like any
    #: stage): the demo preset's teacher recipe on pretrain_data. auto = on when the training data are real frames
    #: (any non-synthetic SPEC) and no init_checkpoint is given; on; off (a seeded random init)
    pretrain: str = "auto"
    #: steps of that pre-training (the demo's teacher t0 is made by 800)
    pretrain_steps: int = 800
    #: the synthetic dataset SPEC of the pre-training
    pretrain_data: str = "synthetic?split=train&n=200&size=64x96"
    #: which checkpoints are the teacher's labels.members_per_teacher ensemble members: last (its last ones, every
    #: ckpt_every steps) or cycles (ours, the paper presets: the checkpoint at the end of each of the schedule's last
    #: cycles, one annealed minimum each, as a snapshot ensemble; needs optim.schedule pwcnet_plus or
    #: warmup_then_pwcnet_plus; those checkpoints are written and kept beside the keep newest)
    members: str = "last"

    @property
    def warmup_steps(self) -> int:
        """The steps of the all-pixel warm-up: round(warmup_fraction · steps)."""
        return int(round(self.warmup_fraction * self.steps))

    def init_checkpoint_of(self, index: int) -> str | None:
        """Where teacher ``index`` starts: ``init_checkpoint`` with its ``{index}`` replaced (None: no checkpoint)."""
        if not self.init_checkpoint:
            return None
        return self.init_checkpoint.replace(INDEX_FIELD, str(index))

    @property
    def init_per_teacher(self) -> bool:
        """Whether each teacher starts from its own checkpoint (``{index}`` in ``init_checkpoint``)."""
        return bool(self.init_checkpoint) and INDEX_FIELD in self.init_checkpoint


@dataclass
class LabelConfig:
    """Pseudo-label fan-out: the last ``members_per_teacher`` checkpoints of every teacher, averaged."""

    #: the last N checkpoints of every teacher that form the ensemble: the pseudo flow is the average of their
    #: predictions, the confidence the fw-bw check of it (paper: 5, with 2 teachers 10 predictions); at most
    #: teacher.keep
    members_per_teacher: int = 5
    #: pairs per Parquet shard (a shard holds pairs of one image size)
    shard_size: int = 8
    #: labelling actors at most (each loads the ensemble once, then labels shard after shard; fewer when the shards
    #: or the cluster's room are fewer)
    max_in_flight: int = 2
    #: CPUs of each labelling actor
    num_cpus: float = 1.0
    #: GPUs of each labelling actor (a fraction such as 0.5 shares a GPU)
    num_gpus: float = 0.0
    #: ``embed``: the frames' PNG bytes in every shard (self-contained; object-store runs, the dataset not on every
    #: node); ``reference``: a row keeps the dataset SPEC, the pair's index and each frame's sha256 and the student
    #: reads the frames from the dataset (about 3.5 B/px less per pair; the dataset must be readable by the student)
    frames: str = "embed"


@dataclass
class TransformConfig:
    """The challenging transformations of stage 2 (DESIGN §1), each with its probability."""

    #: probability of superpixel noise: 8–16 SLIC superpixels of I2 filled with random noise, the teacher's labels
    #: kept (the student learns to hallucinate their motion)
    superpixel_prob: float = 0.5
    #: SLIC segments of I2 the noise picks from (ours: the paper says "several superpixels", no count)
    superpixel_segments: int = 200
    #: probability of the affine (scale, rotation, translation, as in Spatial Transformer Networks) of both frames
    #: and the teacher's flow and confidence (flow vectors transformed too)
    affine_prob: float = 0.5
    #: affine scale range: drawn log-uniformly in [1 − max_scale, 1 + max_scale]
    max_scale: float = 0.1
    #: affine rotation range in degrees (±)
    max_rotation_deg: float = 5.0
    #: affine shift range, a fraction of the frame's width and height (±)
    max_translation: float = 0.05
    #: probability of downscaling the pair and its labels before the crop
    downscale_prob: float = 0.2
    #: smallest downscale factor (ours: the paper gives no range): drawn in [min_downscale, 1]; without
    #: downscale_pad never below the crop size, which on frames little larger than the crop clamps it (KITTI's
    #: 375×1242 frames, 320×896 crops: ≥ 0.85)
    min_downscale: float = 0.7
    #: draw the whole [min_downscale, 1] range: a pair shrunk below the crop is centred on a crop-sized canvas whose
    #: border (outside the frame, reflected) carries no label, so the student really sees downsampled frames (the
    #: paper's "downsample I1 and I2"; the paper presets); false keeps every downscale at least the crop size
    downscale_pad: bool = False
    #: probability of the colour transformation (contrast, brightness over- and under-exposure, saturation, hue,
    #: gamma)
    color_prob: float = 0.8


@dataclass
class StudentConfig(StageConfig):
    """Stage 2: variant 2 (confidence view, default) or variant 1 (occlusion view), initialised from a teacher."""

    #: 2 = confidence view: L2 = Ldis + smooth_weight·Lsmo on the pseudo-labels (the paper's default); 1 =
    #: occlusion view: Lpho + Locc + smooth_weight·Lsmo
    variant: int = 2
    #: weight of the student's edge-aware smoothness term (paper: 0.1)
    smooth_weight: float = 0.1
    #: photometric loss of variant 1 (census, ssim, brightness, brightness+ssim); variant 2 has none
    photometric: str = "census"
    #: weights of the distillation loss per pyramid level, finest first, as teacher.level_weights (its own key: the
    #: student's levels need not follow the teachers'); coarser targets are confidence-weighted downsamplings of the
    #: pseudo-labels. [1.0] = the full-resolution flow only, as DDFlow's code. Variant 2 only (variant 1 reads
    #: none); trailing zero weights train and hash as if left out
    level_weights: list[float] = field(default_factory=lambda: [1.0])

    def check_level_weights(self) -> None:
        """``level_weights``: read by the confidence view only (variant 1 trains the full-resolution flow alone)."""
        check_level_weights("student.level_weights", self.level_weights)
        if self.variant == 1 and level_weights_key(self.level_weights) != [1.0]:
            raise ConfigError(f"config value student.level_weights = {self.level_weights} is not read by "
                              f"student.variant = 1 (the occlusion view trains the full-resolution flow only): drop "
                              f"it, or use student.variant=2")

    #: the teacher whose final weights start the student: teacher<i> with i < teacher.count
    init_from: str = "teacher0"
    #: variant 1: a sample whose fw-bw check marks more than this share occluded gets no occlusion mask in Lpho that
    #: step (the collapse guard of teacher.max_occluded; 1.0 disables it, as the paper presets)
    max_occluded: float = 0.5
    transforms: TransformConfig = field(default_factory=TransformConfig)
    #: MiB of decoded shard rows the reader keeps across epochs, per loader process (the training process, or each of
    #: its loader_workers); 0 = stream every shard each epoch (ShardStream). Rows are the same either way: unhashed
    cache_mb: float = 1024.0
    #: shards whose rows the student's input mixes in one seeded permutation, a shuffle window over the shards
    #: (ShardStream; a shard holds labels.shard_size consecutive pairs): each epoch permutes the shards and takes
    #: them this many at a time, so a batch draws from several shards (DDFlow shuffles through 5000 samples); each
    #: shard is still read once an epoch per reader, which holds this many + 1 shards open. 1 = shard after shard
    shuffle_shards: int = 8


@dataclass
class FinetuneConfig(StageConfig):
    """Optional supervised fine-tuning on labelled data, then semi-supervised distillation."""

    #: run supervised fine-tuning of the student after stage 2 (Lsup on valid ground-truth pixels; needs
    #: finetune.data)
    enabled: bool = False
    #: labelled dataset SPECs to fine-tune on, e.g. kitti2015:ROOT or sintel:ROOT?pass=clean
    data: list[str] = field(default_factory=list)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    #: after fine-tuning, self-annotate train_data with the fine-tuned model (flow and confidence) and train on it
    #: mixed with the labelled pairs (repeated n2/n1 times)
    semi_supervised: bool = False
    #: steps of that semi-supervised stage (paper: 600k)
    semi_steps: int = 1000
    #: MiB of decoded self-annotated shard rows the semi-supervised stage keeps across epochs, as student.cache_mb
    cache_mb: float = 1024.0


@dataclass
class RayConfig:
    """Where Ray runs: ``address`` joins a cluster (``auto`` under ``ray job submit``), else a local Ray."""

    #: Ray cluster to join: HOST:6379 or ray://HOST:10001; auto = RAY_ADDRESS (as under ray job submit), else the
    #: cluster `ray start` recorded on this machine, else a local Ray with all of this machine's CPUs and GPUs (one
    #: line says so); null = start a local Ray (or join RAY_ADDRESS when it is set) (--address)
    address: str | None = None
    #: CPUs of a local Ray (not used when joining a cluster); null = all of this machine's CPUs, as Ray detects
    #: them (--num-cpus)
    num_cpus: int | None = None
    #: GPUs of a local Ray; None = as many as Ray detects (0 hides them all)
    num_gpus: int | None = None
    #: a cluster that autoscales: how long a stage may wait for the nodes its resources need (0 = the cluster is
    #: fixed, a stage asking for more than any node has is an error at once; a local Ray this command started never
    #: waits). The paper preset waits 1800 s: cluster.yaml's GPU workers start on demand (min_workers 0)
    resource_wait_s: float = 0.0
    #: how often a stage is restarted after a failure before the command stops with the error: a stage actor's
    #: restarts (Ray's max_restarts) and a data-parallel group's (Ray Train's FailureConfig: failed workers, a worker
    #: group that cannot start within RAY_TRAIN_WORKER_GROUP_START_TIMEOUT_S, 60 s, and preemptions, each counted
    #: up to this); every restart resumes from the newest valid checkpoint. Never unbounded
    max_failures: int = 3
    #: a driver's lease on its run directory (RUN/lease.json, one writer at a time) is stale, and taken over by
    #: another driver, when its heartbeat (refreshed every quarter of this) is older than this many seconds; on the
    #: same host a lease whose process is gone is taken over at once
    lease_timeout_s: float = 60.0


@dataclass
class LoggingConfig:
    """Training curves (tasks/training/curves.py): every stage always writes ``metrics.jsonl`` in its folder; these add
    TensorBoard and validation during training. None of them changes the weights: not part of the config hash."""

    #: also write TensorBoard event files in each stage folder's tb/ (needs tensorboardX); a URI run directory gets
    #: them written locally and uploaded to tb/ at every checkpoint and at the end of the stage
    tensorboard: bool = False
    #: validate the current weights every this many steps in every training stage (0 = off), on logging.val_data;
    #: the means land in metrics.jsonl as val_epe_all, val_epe_noc, val_epe_occ, val_fl_all, val_occ_f1
    eval_every: int = 0
    #: the labelled dataset SPEC of that validation, required when eval_every > 0 (a held-out split, kept small: it
    #: runs inside the training loop), e.g. synthetic?split=train&n=8&size=64x96&seed=99
    val_data: str | None = None


@dataclass
class GuardConfig:
    """Degenerate-training guards (tasks/training/guards.py): a stage that ran without learning is named with its figure and
    what to try, in the log and the report. They read what the stages leave: not part of the config hash."""

    #: what a finding does: warn (a warning in the log and in report.json/report.md) or stop (the command ends with
    #: the finding after the stage; everything written stays, so the same command continues once settings change)
    on_degenerate: str = "warn"
    #: a teacher whose loss fell by no more than this share during its warm-up (means of the first and last fifth of
    #: its logged warm-up steps; judged with at least 10 of them) is not learning. 0 flags a flat or rising loss
    #: only: census losses fall a few % at most in a short warm-up even when the flow is learnt (the flow guard,
    #: min_flow_px, is the sharper test). Teachers with a trained start (teacher.init_checkpoint or the run's
    #: pre-training) are judged otherwise: their loss may stay flat while the flow adapts, so only a warm-up loss whose
    #: fitted slope is more than 3 standard errors above zero is named (guards.RISE_T)
    min_loss_drop: float = 0.0
    #: mean |flow| in pixels of the ensemble's pseudo-labels over the training frames below which the teachers
    #: predict no motion (a zero-flow model would follow)
    min_flow_px: float = 0.1
    #: a confident share of the pseudo-label pixels at most this, or at least 1 - this, is degenerate (a zero flow
    #: is confident everywhere)
    confident_margin: float = 0.001
    #: a student whose smoothed loss ends within this of the loss of an exact copy of its pseudo-labels (4·ψ(0) ≈ 0.63
    #: for the confidence view) reproduces them exactly, as (near) zero labels allow
    min_student_loss: float = 0.01
    #: a teacher whose collapse guard (teacher.max_occluded) dropped at least this share of its occlusion maps over
    #: the logged steps after the warm-up never ran the occlusion-aware phase: its forward and backward flows still
    #: disagree on most pixels, so every pixel counted as in the warm-up (judged with at least 5 such steps; a
    #: notice, never a stop; 1 = off)
    max_dropped_masks: float = 0.9


@dataclass
class Config:
    """The whole pipeline: teachers → labels → student → (finetune) → eval."""

    #: the preset the values start from: tiny, demo, paper, paper-sintel or paper-sintel-train (a config file and
    #: --set change it)
    preset: str = "demo"
    #: base seed: teacher i trains with seed·1000 + i, the student with seed·1000 + 500, fine-tuning + 600 and the
    #: semi-supervised stage + 700
    seed: int = 0
    #: where the stages compute: auto (CUDA when the stage's process sees a GPU, else CPU), cpu, cuda or cuda:N
    device: str = "auto"
    #: fw-bw occlusion check: p is occluded when |wf + ŵf|² ≥ alpha1·(|wf|² + |ŵf|²) + alpha2 (paper: 0.01)
    alpha1: float = 0.01
    #: the constant term of that check, in px² (paper: 0.5)
    alpha2: float = 0.5
    #: unlabelled training data of the teachers and the pseudo-labels: dataset SPECs KIND[:PATH][?key=value&...]
    #: (--data)
    train_data: list[str] = field(default_factory=lambda: ["synthetic?split=train"])
    #: labelled benchmarks `distillflow run` evaluates every model on, dataset SPECs (--eval)
    eval_data: list[str] = field(default_factory=lambda: ["synthetic?split=test"])
    #: [height, width] the benchmarks are evaluated at: both frames resized to it, the flow predicted there and
    #: resized back to each frame's native size with u scaled by W/w and v by H/h (the paper's test sizes: 384×1280
    #: KITTI, 448×1024 Sintel; tasks/evaluation/resize.py); [] = the native size (the network pads it to a multiple
    #: of 64). Metrics are always computed at the native size (distillflow eval --resize HxW)
    eval_size: list[int] = field(default_factory=list)
    model: ModelConfig = field(default_factory=ModelConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    labels: LabelConfig = field(default_factory=LabelConfig)
    student: StudentConfig = field(default_factory=StudentConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    ray: RayConfig = field(default_factory=RayConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    guards: GuardConfig = field(default_factory=GuardConfig)


# ---------------------------------------------------------------------------------------------------------------
# Presets

def _preset_tiny() -> dict:
    """The whole pipeline in about a minute on 2 cores (tests and CI)."""
    return {
        "train_data": ["synthetic?split=train&n=16&size=64x96"],
        "eval_data": ["synthetic?split=test&n=6&size=64x96"],
        "model": {"width": 0.25},
        "teacher": {"steps": 30, "batch_size": 2, "crop": [64, 96], "ckpt_every": 5, "log_every": 5,
                    "optim": {"lr": 3e-4}, "pretrain_steps": 20,
                    "pretrain_data": "synthetic?split=train&n=16&size=64x96"},
        "labels": {"shard_size": 4},
        "student": {"steps": 20, "batch_size": 2, "crop": [64, 96], "ckpt_every": 5, "log_every": 5,
                    "num_cpus": 2.0, "optim": {"lr": 3e-4}},
    }


def _preset_demo() -> dict:
    """About 14 minutes on 2 idle CPU cores (teachers ~6.8 min in parallel, labels ~0.8, student ~6.2, eval).

    Steps were chosen for the time bound (15 minutes): each stage's steps are what the 4-level network trains in the
    minutes the 6-level one took for 600 teacher and 1000 student steps. The transformations
    are the paper's kinds (DESIGN §1) with values of ours (the paper gives none); stronger ones (superpixel noise always on, twice-larger superpixels, 48×72 crops,
    lr 1e-3) were tried on a validation split (``synthetic?split=train&seed=99``, never the held-out test split)
    and changed the student's EPE-occ by under 1 %, so the defaults stay.
    """
    return {
        "train_data": ["synthetic?split=train&n=200&size=64x96"],
        "eval_data": ["synthetic?split=test&n=40&size=64x96"],
        # 4 pyramid levels (1/16 .. 1/4; ±64 px of search, the frames move ~3 px): a step costs 0.71× the 6-level
        # one (no padding of 96 columns to 128), so the same minutes buy 800 teacher and 1500 student steps
        # (docs/results.md, "Learning per CPU-minute")
        "model": {"width": 0.5, "levels": 4},
        # the ensemble is the last 5 checkpoints of each teacher: every 20 steps they span the last 10 % of the
        # 800-step schedule. The losses on 4 levels are what gets a teacher off zero flow within these steps
        # (full-resolution-only teachers of some seeds stay at zero flow); they are kept through a long all-pixel
        # warm-up (600 steps), and the occlusion-aware phase after it is on the full-resolution flow, where the
        # coarse levels no longer average occluded pixels with their neighbours ("Learning per CPU-minute")
        "teacher": {"steps": 800, "batch_size": 4, "crop": [64, 96], "ckpt_every": 20, "log_every": 10,
                    "warmup_fraction": 0.75, "optim": {"lr": 5e-4}, "level_weights": [1.0, 0.5, 0.25, 0.125],
                    "level_weights_after_warmup": [1.0]},
        "labels": {"shard_size": 25},
        # one cycle peaking at 2e-3 learns faster than a constant 5e-4 (the supervised bound: 2.27 -> 2.17 in the
        # same minutes) and ends annealed
        "student": {"steps": 1500, "batch_size": 4, "crop": [56, 80], "ckpt_every": 50, "log_every": 10,
                    "num_cpus": 2.0, "optim": {"lr": 2e-3, "schedule": "one_cycle"}},
    }


#: the learning rate the paper uses for every stage, "1e-4, disrupted as suggested by [PWC-Net+]": PWC-Net+'s
#: published restart schedule stretched to each stage's steps after the teacher's warm-up (held at 1e-4), annealed
#: at the end (docs/architecture.md, "Learning-rate schedule" and "Schedule reading (ours)")
_PAPER_OPTIM = {"lr": 1e-4, "schedule": "warmup_then_pwcnet_plus"}


def _preset_paper() -> dict:
    """The paper's KITTI pipeline (for GPU clusters), whole: Adam 1e-4 with PWC-Net+'s restarts, batch 4, 320×896
    crops; teachers 800k iterations (200k warm-up, no collapse guard: the warm-up does its job), student 600k; then
    (on: finetune.enabled, finetune.semi_supervised) supervised fine-tuning 1,000k on the official pairs and 600k
    with self-annotated raw data (§3.4, §4.1); milder geometric augmentation (KITTI). fp32 forward (torch's CUDA
    defaults: TF32 convolutions), the numerics the paper ran; bf16 (``--set teacher.precision=bf16 --set
    student.precision=bf16 --set finetune.precision=bf16``) is an option until a GPU run measures its EPE against
    fp32. The unsupervised student is evaluated as well as the fine-tuned model (``eval`` of every run)."""
    kitti_augment = {"max_scale": 0.1, "max_rotation_deg": 1.5, "max_translation": 0.02}
    # §4.1: the KITTI 2015 and 2012 multi-view extensions (both colour cameras), frames 9–12 of each scene left out;
    # KITTI 2012 in colour (colored_0) like every other frame the models see
    kitti = ["kitti2015:/data/kitti2015", "kitti2012:/data/kitti2012?color=1"]
    data = {
        "train_data": ["kitti-raw:/data/kitti2015-multiview", "kitti-raw:/data/kitti2012-multiview"],
        "eval_data": list(kitti),
        "eval_size": [384, 1280],  # §4.1: "During testing, we resize the images to 384 × 1280 for KITTI"
        "model": {"width": 1.0},
        "teacher": {"steps": 800000, "batch_size": 4, "crop": [320, 896], "ckpt_every": 5000, "log_every": 100,
                    "warmup_fraction": 0.25, "max_occluded": 1.0, "num_gpus": 1.0, "num_cpus": 4.0,
                    "augment": kitti_augment, "optim": dict(_PAPER_OPTIM), "crop_rule": "fixed", "pretrain": "off",
                    # the ensemble members: one per PWC-Net+ cycle end (320k, 440k, 560k, 680k, 800k), not the
                    # last five checkpoints, which all train at <= 4e-8 (docs/architecture.md)
                    "members": "cycles"},
        "labels": {"shard_size": 64, "max_in_flight": 8, "num_gpus": 0.5},
        # loader workers = num_cpus − 1 (auto on a GPU); batch 4 ÷ (~10 samples/s per core at 320×896 × ~0.1 s
        # a GPU step) = 4 workers, plus one for slack (README, "The rule for loader_workers")
        # cache_mb 0: the multi-view sets (~24k pairs, both cameras) decode to ~530 GB; kept rows save < 1 % of reading
        "student": {"steps": 600000, "batch_size": 4, "crop": [320, 896], "ckpt_every": 5000, "log_every": 100,
                    "num_gpus": 1.0, "num_cpus": 6.0, "cache_mb": 0, "optim": dict(_PAPER_OPTIM), "crop_rule": "fixed",
                    "max_occluded": 1.0, "transforms": {"downscale_pad": True}},
        "finetune": {"data": list(kitti), "steps": 1000000,
                     "semi_steps": 600000, "batch_size": 4, "crop": [320, 896], "ckpt_every": 5000,
                     "log_every": 100, "num_gpus": 1.0, "num_cpus": 4.0, "augment": kitti_augment,
                     "optim": dict(_PAPER_OPTIM), "enabled": True, "semi_supervised": True},
        "ray": {"address": "auto", "resource_wait_s": 1800.0},
    }
    # fp32 forward (the default precision): bf16 stays an option, unmeasured (step time and EPE) until a GPU run
    return data


def _preset_paper_sintel() -> dict:
    """The paper's Sintel protocol, step 1 (§4.1): as ``paper`` with 384×768 crops on the raw Sintel movie frames
    (145 scenes, 10,990 pairs, extracted by the user, one sub-folder per scene of frames:/data/sintel-raw):
    teachers, student, then supervised fine-tuning on the official training pairs (clean + final) from that student
    and the semi-supervised stage ("the former serves as initialization for supervised fine-tuning"); evaluated on
    the clean and final passes at 448×1024, with the default (stronger) geometric augmentation. Step 2, the paper's
    fair comparison with other unsupervised methods, is ``paper-sintel-train`` started from this run's teachers."""
    data = _preset_paper()
    data["train_data"] = ["frames:/data/sintel-raw"]
    data["eval_data"] = ["sintel:/data/sintel?pass=clean", "sintel:/data/sintel?pass=final"]
    data["eval_size"] = [448, 1024]  # §4.1: "... and 448 × 1024 for Sintel"
    for stage in ("teacher", "student", "finetune"):
        data[stage]["crop"] = [384, 768]
        data[stage].pop("augment", None)
    data["finetune"]["data"] = ["sintel:/data/sintel?pass=clean", "sintel:/data/sintel?pass=final"]
    return data


#: where ``paper-sintel-train`` finds step 1's teachers: a ``paper-sintel`` run in runs/paper-sintel, each teacher
#: continued from its own final checkpoint (``{index}``: teacher i of step 1 → teacher i of step 2)
SINTEL_RAW_TEACHERS = "runs/paper-sintel/teachers/t{index}/ckpt-00800000.pt"


def _preset_paper_sintel_train() -> dict:
    """The paper's Sintel protocol, step 2, its fair comparison with other unsupervised methods (§4.1: "we first
    train our model on the raw dataset, then fine-tune on the official Sintel training dataset", the latter "used
    for a fair comparison"): unsupervised training on the official training frames (both passes, unlabelled), each
    teacher continued from its own ``paper-sintel`` teacher (independent, as the paper trains them; run
    ``distillflow run --preset paper-sintel --run-dir runs/paper-sintel`` first, or point teacher.init_checkpoint at
    another run's ``teachers/t{index}/ckpt-*.pt``), without a second warm-up on all pixels (they are trained: one
    would undo their occlusion handling) for the 600k iterations of stage 1 after the warm-up, then labels and the
    student. No supervised fine-tuning here: that starts from step 1's student."""
    data = _preset_paper_sintel()
    data["train_data"] = ["sintel:/data/sintel?pass=clean&frames=1", "sintel:/data/sintel?pass=final&frames=1"]
    data["teacher"].update(init_checkpoint=SINTEL_RAW_TEACHERS, warmup_fraction=0.0, steps=600000)
    data["finetune"].update(enabled=False, semi_supervised=False)
    return data


PRESETS = {"tiny": _preset_tiny, "demo": _preset_demo, "paper": _preset_paper,
           "paper-sintel": _preset_paper_sintel, "paper-sintel-train": _preset_paper_sintel_train}


# ---------------------------------------------------------------------------------------------------------------
# Building, merging and validating

def _deep_merge(base: dict, update: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def _integral(value: Any, where: str) -> int | None:
    """The int a float or a numeric string (``1e5``: YAML 1.1 reads it as a string) stands for when it is a whole
    number; None when ``value`` is no number; ConfigError for a number with a fraction or out of range."""
    if isinstance(value, str) and _NUMBER.fullmatch(value.strip()):
        value = float(value)
    if not isinstance(value, float):
        return None
    if not math.isfinite(value) or not value.is_integer():
        raise ConfigError(f"config value {where} = {value!r} is not a whole number; it takes an int (100000 and "
                          f"1e5 both work). Fix it in the config file or the --set override.")
    return int(value)


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotated type ``tp`` (ints may stand for floats); raise ConfigError if not."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", object)):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], where)
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config value {where} = {value!r} should be a list of {_type_name(item_tp)}; "
                              f"write it as [a, b] in YAML or on the command line")
        return [_coerce(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value)]
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        number = _integral(value, where)  # 1e5 or 2.0e3: a whole number written in float notation
        if number is not None:
            return number
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str) and _NUMBER.fullmatch(value.strip()):
            return float(value)  # YAML 1.1 reads '1e-4' (no dot) as a string
    elif tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, bool):
            return "on" if value else "off"  # YAML 1.1 reads on/off (yes/no) as booleans: teacher.pretrain=off
    else:
        return value
    raise ConfigError(f"config value {where} = {value!r} has the wrong type: expected {_type_name(tp)}, "
                      f"got {type(value).__name__}. Fix it in the config file or the --set override.")


def _from_dict(cls: type, data: dict, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"config section {where or '<top>'} should be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown config key(s) {', '.join((where + '.' if where else '') + k for k in unknown)}; "
                          f"known keys here: {', '.join(sorted(names))}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        tp = hints[f.name]
        key = f"{where}.{f.name}" if where else f.name
        if dataclasses.is_dataclass(tp):
            kwargs[f.name] = _from_dict(tp, data[f.name], key)
        else:
            kwargs[f.name] = _coerce(data[f.name], tp, key)
    return cls(**kwargs)


def _check(cond: bool, where: str, value: Any, rule: str) -> None:
    if not cond:
        raise ConfigError(f"config value {where} = {value!r} is out of range: {rule}")


def validate(cfg: Config) -> Config:
    """Range checks that a type check cannot do; raise ConfigError naming the key."""
    _check(cfg.preset in PRESETS, "preset", cfg.preset, f"one of {', '.join(PRESETS)}")
    _check(bool(_DEVICE.fullmatch(cfg.device)), "device", cfg.device, f"one of {', '.join(DEVICES)} or cuda:N")
    _check(0 <= cfg.alpha1 < 1, "alpha1", cfg.alpha1, "0 <= alpha1 < 1 (paper: 0.01)")
    _check(cfg.alpha2 >= 0, "alpha2", cfg.alpha2, "alpha2 >= 0 (paper: 0.5)")
    _check(len(cfg.train_data) > 0, "train_data", cfg.train_data, "at least one dataset SPEC")
    _check(cfg.eval_size == [] or (len(cfg.eval_size) == 2 and min(cfg.eval_size) >= 1), "eval_size",
           cfg.eval_size, "[height, width] in pixels, e.g. [384, 1280], or [] for the native size")
    _check(cfg.model.arch in ARCHS, "model.arch", cfg.model.arch, f"one of {', '.join(ARCHS)}")
    _check(0 < cfg.model.width <= 16 and math.isfinite(cfg.model.width), "model.width", cfg.model.width,
           "a channel multiplier in (0, 16], e.g. 0.25, 0.5 or 1.0")
    _check(cfg.model.levels in range(3, 7), "model.levels", cfg.model.levels, "3, 4, 5 or 6 (the paper's)")
    _check(cfg.model.levels == 6 or cfg.model.arch == "irr_pwc", "model.levels", cfg.model.levels,
           f"6 for model.arch {cfg.model.arch!r} (fewer levels are an irr_pwc option)")
    for name in ("teacher", "student", "finetune"):
        stage: StageConfig = getattr(cfg, name)
        _check(stage.steps >= 1, f"{name}.steps", stage.steps, "at least 1")
        _check(stage.batch_size >= 1, f"{name}.batch_size", stage.batch_size, "at least 1")
        _check(len(stage.crop) == 2 and min(stage.crop) >= 32, f"{name}.crop", stage.crop,
               "[height, width], each at least 32 pixels")
        _check(stage.ckpt_every >= 1, f"{name}.ckpt_every", stage.ckpt_every, "at least 1")
        _check(stage.keep >= 1, f"{name}.keep", stage.keep, "at least 1")
        _check(stage.log_every >= 1, f"{name}.log_every", stage.log_every, "at least 1")
        _check(stage.optim.lr > 0, f"{name}.optim.lr", stage.optim.lr, "lr > 0")
        _check(stage.optim.schedule in SCHEDULES, f"{name}.optim.schedule", stage.optim.schedule,
               f"one of {', '.join(SCHEDULES)}")
        _check(stage.optim.grad_clip >= 0, f"{name}.optim.grad_clip", stage.optim.grad_clip, ">= 0 (0 = off)")
        _check(stage.optim.max_bad_steps >= 1, f"{name}.optim.max_bad_steps", stage.optim.max_bad_steps, ">= 1")
        _check(stage.optim.cycle_steps >= 1, f"{name}.optim.cycle_steps", stage.optim.cycle_steps, ">= 1")
        _check(stage.num_cpus > 0, f"{name}.num_cpus", stage.num_cpus, "> 0")
        _check(stage.num_gpus >= 0, f"{name}.num_gpus", stage.num_gpus, ">= 0")
        _check(stage.workers >= 1 and stage.batch_size % stage.workers == 0, f"{name}.workers", stage.workers,
               f"at least 1 and a divisor of {name}.batch_size = {stage.batch_size} (the global batch is split "
               f"in equal shares)")
        _check(stage.crop_rule in CROP_RULES, f"{name}.crop_rule", stage.crop_rule,
               f"one of {', '.join(CROP_RULES)}")
        _check(stage.loader_workers >= -1, f"{name}.loader_workers", stage.loader_workers,
               ">= 0 worker processes, or -1 for auto (0 on CPU, num_cpus − 1 on a GPU)")
        _check(stage.precision in PRECISIONS, f"{name}.precision", stage.precision,
               f"one of {', '.join(PRECISIONS)} (fp16 on CUDA only)")
        if cfg.device == "cpu":
            stage.check_precision(name, device="cpu")
    _check(cfg.student.shuffle_shards >= 1, "student.shuffle_shards", cfg.student.shuffle_shards,
           "at least 1 shard (1 = shard after shard, each shard's rows permuted within it)")
    for name in ("student", "finetune"):
        cache_mb = getattr(cfg, name).cache_mb
        _check(cache_mb >= 0, f"{name}.cache_mb", cache_mb, ">= 0 MiB (0 = read every shard anew each epoch)")
    _check(cfg.finetune.workers == 1, "finetune.workers", cfg.finetune.workers,
           "1 (fine-tuning runs in one actor; teacher.workers and student.workers can be larger)")
    t = cfg.teacher
    _check(t.count >= 1, "teacher.count", t.count, "at least 1")
    _check(t.photometric in PHOTOMETRIC, "teacher.photometric", t.photometric, f"one of {', '.join(PHOTOMETRIC)}")
    _check(0 <= t.warmup_fraction < 1, "teacher.warmup_fraction", t.warmup_fraction, "0 <= fraction < 1")
    _check(0 < t.max_occluded <= 1, "teacher.max_occluded", t.max_occluded, "a share in (0, 1]; 1 = no guard")
    check_level_weights("teacher.level_weights", t.level_weights)
    if t.level_weights_after_warmup is not None:
        check_level_weights("teacher.level_weights_after_warmup", t.level_weights_after_warmup)
    cfg.student.check_level_weights()
    _check(t.keep >= 1, "teacher.keep", t.keep, "at least 1")
    _check(t.pretrain in PRETRAIN, "teacher.pretrain", t.pretrain, f"one of {', '.join(PRETRAIN)}")
    _check(not (t.pretrain == "on" and t.init_checkpoint), "teacher.pretrain", t.pretrain,
           "not 'on' together with teacher.init_checkpoint (the teachers start from one of them): drop one")
    _check(t.pretrain_steps >= 1, "teacher.pretrain_steps", t.pretrain_steps, "at least 1")
    for name in ("teacher", "finetune"):
        aug: AugmentConfig = getattr(cfg, name).augment
        for key in ("flip_prob", "affine_prob", "color_prob"):
            _check(0 <= getattr(aug, key) <= 1, f"{name}.augment.{key}", getattr(aug, key), "a probability in [0, 1]")
        _check(0 <= aug.max_scale <= 1, f"{name}.augment.max_scale", aug.max_scale, "in [0, 1]")
        _check(0 <= aug.max_rotation_deg <= 45, f"{name}.augment.max_rotation_deg", aug.max_rotation_deg,
               "degrees in [0, 45]")
        _check(0 <= aug.max_translation <= 0.5, f"{name}.augment.max_translation", aug.max_translation,
               "a fraction of the frame in [0, 0.5]")
    s = cfg.student
    _check(s.variant in (1, 2), "student.variant", s.variant, "1 (occlusion view) or 2 (confidence view)")
    _check(s.photometric in PHOTOMETRIC, "student.photometric", s.photometric, f"one of {', '.join(PHOTOMETRIC)}")
    _check(0 < s.max_occluded <= 1, "student.max_occluded", s.max_occluded, "a share in (0, 1]; 1 = no guard")
    tr = s.transforms
    for key in ("superpixel_prob", "affine_prob", "downscale_prob", "color_prob"):
        _check(0 <= getattr(tr, key) <= 1, f"student.transforms.{key}", getattr(tr, key), "a probability in [0, 1]")
    _check(0 < tr.min_downscale <= 1, "student.transforms.min_downscale", tr.min_downscale, "in (0, 1]")
    lb = cfg.labels
    _check(lb.members_per_teacher >= 1, "labels.members_per_teacher", lb.members_per_teacher, "at least 1")
    _check(t.members in MEMBERS, "teacher.members", t.members, f"one of {', '.join(MEMBERS)}")
    if t.members == "last":
        _check(lb.members_per_teacher <= t.keep, "labels.members_per_teacher", lb.members_per_teacher,
               f"at most teacher.keep = {t.keep} (only that many checkpoints are kept)")
    else:
        _check(t.optim.schedule in ("pwcnet_plus", "warmup_then_pwcnet_plus"), "teacher.members", t.members,
               f"'last' with teacher.optim.schedule = {t.optim.schedule} ('cycles' takes a member at the end of "
               f"each PWC-Net+ cycle: set teacher.optim.schedule=warmup_then_pwcnet_plus or pwcnet_plus)")
        after = t.steps - (t.warmup_steps if t.optim.schedule == "warmup_then_pwcnet_plus" else 0)
        _check(lb.members_per_teacher <= 5 and after >= 5, "labels.members_per_teacher", lb.members_per_teacher,
               f"at most 5 with teacher.members=cycles (PWC-Net+ has 5 cycles), over at least 5 steps after the "
               f"warm-up (teacher.steps = {t.steps})")
    _check(lb.shard_size >= 1, "labels.shard_size", lb.shard_size, "at least 1")
    _check(lb.max_in_flight >= 1, "labels.max_in_flight", lb.max_in_flight, "at least 1")
    _check(lb.frames in ("embed", "reference"), "labels.frames", lb.frames, "'embed' or 'reference'")
    _check(cfg.ray.num_cpus is None or cfg.ray.num_cpus >= 1, "ray.num_cpus", cfg.ray.num_cpus,
           "at least 1, or null for all of the machine's CPUs")
    _check(cfg.ray.num_gpus is None or cfg.ray.num_gpus >= 0, "ray.num_gpus", cfg.ray.num_gpus,
           ">= 0, or null to detect the GPUs")
    _check(cfg.ray.resource_wait_s >= 0, "ray.resource_wait_s", cfg.ray.resource_wait_s, ">= 0 seconds")
    _check(cfg.ray.lease_timeout_s > 0, "ray.lease_timeout_s", cfg.ray.lease_timeout_s,
           "> 0 seconds (a heartbeat older than this is stale; default 60)")
    _check(cfg.ray.max_failures >= 0, "ray.max_failures", cfg.ray.max_failures,
           ">= 0 restarts (0 = a failure stops the command at once)")
    _validate_logging(cfg.logging)
    _validate_guards(cfg.guards)
    if cfg.finetune.enabled:
        _check(len(cfg.finetune.data) > 0, "finetune.data", cfg.finetune.data,
               "labelled dataset SPECs when finetune.enabled is true")
    return cfg


def _validate_logging(lg: LoggingConfig) -> None:
    """The ``logging`` section: a validation interval >= 0, and a dataset to validate on when it is on."""
    _check(lg.eval_every >= 0, "logging.eval_every", lg.eval_every, ">= 0 steps (0 = no validation during training)")
    if lg.val_data is not None and not lg.val_data.strip():
        raise ConfigError("config value logging.val_data = '' is empty: give a labelled dataset SPEC such as "
                          "synthetic?split=train&n=8&size=64x96&seed=99, or null")
    if lg.eval_every > 0 and lg.val_data is None:
        raise ConfigError(f"config value logging.eval_every = {lg.eval_every} validates during training, but "
                          f"logging.val_data is not set: give the labelled dataset SPEC to validate on, e.g. "
                          f"--set 'logging.val_data=synthetic?split=train&n=8&size=64x96&seed=99' (a held-out "
                          f"split, not the eval_data test set), or set logging.eval_every=0")


def _validate_guards(g: GuardConfig) -> None:
    """The ``guards`` section: an action and thresholds in range."""
    _check(g.on_degenerate in ("warn", "stop"), "guards.on_degenerate", g.on_degenerate, "warn or stop")
    _check(0 <= g.min_loss_drop < 1, "guards.min_loss_drop", g.min_loss_drop, "a share in [0, 1), e.g. 0.01")
    _check(g.min_flow_px >= 0, "guards.min_flow_px", g.min_flow_px, ">= 0 pixels (0 = off)")
    _check(0 <= g.confident_margin < 0.5, "guards.confident_margin", g.confident_margin, "a share in [0, 0.5)")
    _check(g.min_student_loss >= 0, "guards.min_student_loss", g.min_student_loss, ">= 0 (0 = off)")
    _check(0 < g.max_dropped_masks <= 1, "guards.max_dropped_masks", g.max_dropped_masks,
           "a share in (0, 1], e.g. 0.9 (1 = off)")


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``a.b.c=value``; the value is parsed as YAML (so ``3``, ``1e-4``, ``[64, 96]``, ``true`` work)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} should look like key.path=value, e.g. teacher.steps=100")
    key, raw = text.split("=", 1)
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"override {text!r}: cannot parse the value {raw!r} ({exc})") from None
    return key.strip().split("."), value


def _nest(path: list[str], value: Any) -> dict:
    out: dict = {}
    cur = out
    for part in path[:-1]:
        cur = cur.setdefault(part, {})
    cur[path[-1]] = value
    return out


def load_config(*, preset: str | None = None, file: str | Path | None = None,
                overrides: list[str] | None = None, file_data: dict | None = None) -> Config:
    """Defaults ← preset ← YAML file (or ``file_data``, a config already read, e.g. a remote run's config.yaml)
    ← overrides, type-checked and range-checked."""
    data: dict = {}
    if file_data is not None and file is not None:
        raise ValueError("load_config takes a file or file_data, not both")
    file_data = read_config_file(file) if file is not None else dict(file_data or {})
    name = preset or file_data.get("preset") or "demo"
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    data = _deep_merge(PRESETS[name](), file_data)
    data["preset"] = name
    for text in overrides or []:
        path_parts, value = parse_override(text)
        data = _deep_merge(data, _nest(path_parts, value))
    return validate(_from_dict(Config, data, ""))


def read_config_file(file: str | Path) -> dict:
    """The mapping of sections in a YAML config file (``--config``); ConfigError naming the file otherwise."""
    path = Path(file)
    if path.is_dir():
        raise ConfigError(f"config file {path} is a folder, not a file; pass a YAML file to --config")
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist; pass an existing YAML file to --config")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError:
        raise ConfigError(f"config file {path} is not a text file (not UTF-8): --config takes a YAML file such "
                          f"as a run's config.yaml") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} should hold a mapping of sections, got {type(data).__name__}")
    return data


def given_keys(*, file_data: dict | None = None, overrides: list[str] = (), file_source: str = "--config") -> dict:
    """{dotted key: where it was set} of every value a user gave (a config file's keys, then the ``--set``
    overrides): the values no auto rule may replace (tasks/training/resolve.py)."""
    given: dict[str, str] = {}

    def leaves(data: dict, prefix: str, source: str) -> None:
        for key, value in data.items():
            path = f"{prefix}{key}"
            if isinstance(value, dict) and value:
                leaves(value, path + ".", source)
            else:
                given[path] = source

    leaves(file_data or {}, "", file_source)
    for text in overrides:
        path, value = parse_override(text)
        leaves(_nest(path, value), "", "--set")
    return given


def to_dict(cfg: Config) -> dict:
    """Plain nested dict (YAML/JSON-able)."""
    return dataclasses.asdict(cfg)


def from_dict(data: dict) -> Config:
    """Inverse of :func:`to_dict`, with the same checks as :func:`load_config`."""
    return validate(_from_dict(Config, data, ""))


def dump_yaml(cfg: Config) -> str:
    """The resolved config as YAML text."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


#: keys that do not change what is trained: where it runs, what it is evaluated on, how many teachers (adding one
#: trains only the new one), resources
_UNHASHED = {("ray",), ("eval_data",), ("eval_size",), ("teacher", "count"), ("device",)}
#: what is logged and validated during training never changes the weights (tests/test_curves.py proves it bitwise)
_UNHASHED |= {("logging",)}
#: the guards judge what the stages left; they change no weight
_UNHASHED |= {("guards",)}
for _stage in ("teacher", "student", "finetune"):
    _UNHASHED |= {(_stage, "num_cpus"), (_stage, "num_gpus"), (_stage, "log_every"), (_stage, "workers"),
                  (_stage, "loader_workers")}
_UNHASHED |= {("student", "cache_mb"), ("finetune", "cache_mb")}
#: the rules are resolved before hashing: the crop and batch they choose are hashed, and the pre-training's final
#: checkpoint enters the teacher stage hash by its sha256 (as teacher.init_checkpoint does)
_UNHASHED |= {(s, "crop_rule") for s in ("teacher", "student", "finetune")}
_UNHASHED |= {("teacher", k) for k in ("pretrain", "pretrain_steps", "pretrain_data")}
_UNHASHED |= {("labels", "num_cpus"), ("labels", "num_gpus"), ("labels", "max_in_flight")}
#: where the frames are stored does not change what is trained (by reference, their sha256 is checked on reading); the
#: labelling stage relabels shards whose frames mode differs from labels.frames
_UNHASHED |= {("labels", "frames")}


#: keys hashed only away from their default, so that run directories made before they existed keep their hash
_HASHED_UNLESS_DEFAULT = {(_stage, "precision"): "fp32" for _stage in ("teacher", "student", "finetune")}
_HASHED_UNLESS_DEFAULT[("student", "level_weights")] = [1.0]
#: the order students were trained in before the shuffle window existed (shard after shard): hashed unless that
_HASHED_UNLESS_DEFAULT[("student", "shuffle_shards")] = 1
_HASHED_UNLESS_DEFAULT[("teacher", "members")] = "last"
_HASHED_UNLESS_DEFAULT[("model", "levels")] = 6
_HASHED_UNLESS_DEFAULT[("teacher", "level_weights_after_warmup")] = None


#: keys hashed as they train (``level_weights_key``: trailing zero weights dropped), so a value that trains the same
#: keeps the run's hash
_HASHED_AS = {("student", "level_weights"): level_weights_key}


def _strip(data: dict, prefix: tuple = ()) -> dict:
    out = {}
    for key, value in data.items():
        path = prefix + (key,)
        value = _HASHED_AS[path](value) if path in _HASHED_AS else value
        if path in _UNHASHED or _HASHED_UNLESS_DEFAULT.get(path, object()) == value:
            continue
        out[key] = _strip(value, path) if isinstance(value, dict) else value
    return out


def config_hash(cfg: Config, *, section: str | None = None) -> str:
    """sha256 (16 hex) of what determines the results; ``section`` narrows it (e.g. 'teacher' for stage 1)."""
    data = _strip(to_dict(cfg))
    if section is not None:
        keep = {"seed", "alpha1", "alpha2", "model", "train_data", section}
        data = {k: v for k, v in data.items() if k in keep}
    blob = json.dumps(data, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
