"""The one resolve step: a loaded config → the config that runs, with a Decision (key, value, rule) for every value
a data-dependent rule decides. ``distillflow config``, ``run --plan-for``, ``run --dry-run``, ``run`` and ``ablate``
all call :func:`resolve` (through orchestrator/settings.py ``resolve_command``), so what they print is what runs.

The rules: ``crop_rule`` (relative crops from the smallest training frame, read from the files' headers; decided at
run time where the frames cannot be read here) and ``teacher.pretrain`` (auto: a synthetic pre-training on real
frames). A value the user set (``--set``, ``--config``, a run directory's config.yaml) is never replaced by a rule:
auto decides only what was left to it. A rule a value breaks that only a run can meet (fp16 where a stage gets no
GPU) fails here, before Ray starts or the run directory exists. No torch, so ``distillflow config`` stays fast.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from ..config import PRESETS, Config, from_dict, to_dict
from ..data.datasets import PairDataset, open_dataset, parse_spec
from ..errors import ConfigError, DataError
from ..io.flow_io import image_size

#: the relative crop rule: this share of each side of the smallest training frame, rounded to a multiple of
#: CROP_MULTIPLE (the networks' five stride-2 levels), at least MIN_CROP
CROP_FRACTION, CROP_MULTIPLE, MIN_CROP = 0.4, 32, (64, 96)


def real_data(specs: Sequence[str]) -> bool:
    """True when any training SPEC is real frames (frames:, video:, kitti*, sintel, middlebury, chairs, ...), i.e.
    not the embedded synthetic scenes."""
    return any(parse_spec(s).kind != "synthetic" for s in specs)


def relative_crops(rule: str, *, real: bool) -> bool:
    """Whether a stage's ``crop_rule`` gives crops relative to the frames: relative, or auto on real frames."""
    return rule == "relative" or (rule == "auto" and real)


def pretrain_on(cfg: Config) -> bool:
    """Whether the teachers start from the run's synthetic pre-training (``teacher.pretrain``; auto: on for real
    training frames when no ``teacher.init_checkpoint`` is given)."""
    t = cfg.teacher
    if t.pretrain == "auto":
        return real_data(cfg.train_data) and not t.init_checkpoint
    return t.pretrain == "on"


def trained_start(cfg: Config) -> bool:
    """Whether the teachers start from trained weights: ``teacher.init_checkpoint`` or the run's pre-training."""
    return bool(cfg.teacher.init_checkpoint) or pretrain_on(cfg)


def pretrain_config(cfg: Config) -> Config:
    """The config of the synthetic pre-training: the demo preset's teacher recipe (its t0: 64×96 crops, batch 4,
    lr 5e-4, a warm-up of 0.75 on 4 levels, then full resolution) for ``teacher.pretrain_steps`` steps on
    ``teacher.pretrain_data``, one teacher from the seeded random init of teacher 0, with this run's network, seed
    and the teachers' resources."""
    t = cfg.teacher
    data = to_dict(cfg)
    data["train_data"] = [t.pretrain_data]
    teacher = dict(PRESETS["demo"]()["teacher"], steps=t.pretrain_steps, count=1, pretrain="off", crop_rule="fixed")
    teacher.update({k: getattr(t, k) for k in ("keep", "num_cpus", "num_gpus", "workers", "loader_workers")})
    data["teacher"] = teacher
    return from_dict(data)


def smallest_frame(specs: Sequence[str]) -> tuple[int, int]:
    """(H, W): the smallest height and the smallest width of the training frames, from the files' headers (a
    generated or decoded dataset: its announced size, else its first pair)."""
    sizes = []
    for spec in specs:
        dataset = open_dataset(spec)
        if isinstance(dataset, PairDataset):
            sizes += [image_size(e.img1) for e in dataset.entries]
        elif getattr(dataset, "size", None) is not None:
            sizes.append(tuple(dataset.size))
        else:
            sizes.append(dataset.images(0).img1.shape[:2])
    return min(h for h, _ in sizes), min(w for _, w in sizes)


def relative_crop(frame: tuple[int, int]) -> tuple[int, int]:
    """The relative crop of a frame (H, W): round(CROP_FRACTION·side / CROP_MULTIPLE)·CROP_MULTIPLE per side, at
    least MIN_CROP (388×584 → 160×224)."""
    return tuple(max(low, CROP_MULTIPLE * round(CROP_FRACTION * side / CROP_MULTIPLE))
                 for side, low in zip(frame, MIN_CROP))


#: the stages whose crop and batch follow ``crop_rule`` (fine-tuning keeps its ``crop``)
RULED_STAGES = ("teacher", "student")
#: the keys the crop rule decides in each of them
CROP_KEYS = ("crop", "batch_size")


@dataclass(frozen=True)
class Decision:
    """One value of the resolved config and the rule that set it; ``value`` None: decided at run time."""

    key: str
    value: Any
    rule: str

    def text(self) -> str:
        """``key = value (rule)``, or ``key: decided at run time: rule``."""
        if self.value is None:
            return f"{self.key}: decided at run time: {self.rule}"
        return f"{self.key} = {json.dumps(self.value)} ({self.rule})"


@dataclass(frozen=True)
class Resolution:
    """The config that runs, the decisions of its data-dependent keys, and the summary lines a run prints
    (``defaults: …``) and keeps in its report."""

    config: Config
    decisions: tuple[Decision, ...]
    lines: tuple[str, ...]

    def plan(self) -> list[str]:
        """One line per decision: which value came from which rule; none where no rule had anything to decide (no
        summary line: synthetic data, fixed crops, no pre-training), as every command prints it."""
        return [d.text() for d in self.decisions] if self.lines else []


def check_run_rules(cfg: Config) -> None:
    """The rules a value breaks only in a pipeline run, checked before Ray or the run directory exist: a stage's
    precision (fp16 needs the GPU its actor is given; StageConfig.check_precision)."""
    for name in ("teacher", "student", "finetune"):
        if name != "finetune" or cfg.finetune.enabled:
            getattr(cfg, name).check_precision(name, device=cfg.device)


def _read_frame(specs: Sequence[str], *, required: bool) -> tuple[tuple[int, int] | None, str]:
    """(the smallest frame, "") from the headers, or (None, why not) where they cannot be read and not ``required``."""
    try:
        return smallest_frame(specs), ""
    except (DataError, ConfigError, OSError) as exc:
        if required:
            raise
        return None, f"the frames are not readable here: {exc}"


def resolve(cfg: Config, *, given: Mapping[str, str] | None = None, frame: tuple[int, int] | None = None,
            require_frames: bool = True) -> Resolution:
    """The config that runs (idempotent) and its decisions. ``given``: {dotted key: where the user set it}
    (tasks.config.given_keys), the values no rule replaces; ``frame``: the :func:`smallest_frame` of
    ``cfg.train_data`` when the caller has it (read from the headers otherwise); ``require_frames`` False: frames
    that cannot be read leave the crops "decided at run time" instead of failing."""
    given = dict(given or {})
    check_run_rules(cfg)
    real = real_data(cfg.train_data)
    decisions: list[Decision] = []
    chosen, parts, kept, later = {}, [], [], ""
    for name in RULED_STAGES:
        stage = getattr(cfg, name)
        keys = {k: f"{name}.{k}" for k in CROP_KEYS}
        source = {k: given.get(key, f"preset {cfg.preset}") for k, key in keys.items()}
        if not relative_crops(stage.crop_rule, real=real):
            why = "crop_rule fixed" if stage.crop_rule == "fixed" else "crop_rule auto: synthetic data"
            decisions += [Decision(key, getattr(stage, k), f"{source[k]}; {why}") for k, key in keys.items()]
            continue
        how = "auto (real frames)" if stage.crop_rule == "auto" else "relative"
        if keys["crop"] in given:  # the user's crop: the rule chooses nothing, the batch keeps its value
            decisions += [Decision(key, getattr(stage, k), f"{source[k]}; crop_rule {how} replaces no value the "
                                                           f"user set") for k, key in keys.items()]
            kept.append(f"{name} {stage.crop[0]}×{stage.crop[1]}, batch {stage.batch_size}")
            continue
        if frame is None and not later:
            frame, later = _read_frame(cfg.train_data, required=require_frames)
        user_batch = keys["batch_size"] in given
        if frame is None:
            rule = (f"crop_rule {how}: {CROP_FRACTION:g} of each side of the smallest training frame, to a "
                    f"multiple of {CROP_MULTIPLE} ({later})")
            decisions.append(Decision(keys["crop"], None, rule))
            decisions.append(Decision(keys["batch_size"], stage.batch_size, f"{source['batch_size']}; crop_rule "
                                                                            f"{how} replaces no value the user set")
                             if user_batch else Decision(keys["batch_size"], None, f"crop_rule {how}: with "
                                                                                     f"{keys['crop']}, keeping the "
                                                                                     f"pixels per step"))
            continue
        crop = relative_crop(frame)
        if user_batch:
            batch, why = stage.batch_size, f"{source['batch_size']}; crop_rule {how} replaces no value the user set"
        else:  # keep the pixels per step: batch_size·crop_h·crop_w, in whole shares of the data-parallel workers
            shares = max(1, round(stage.batch_size * stage.crop[0] * stage.crop[1] / (crop[0] * crop[1]
                                                                                     * stage.workers)))
            batch = shares * stage.workers
            why = (f"crop_rule {how}: keeping the pixels per step of {source['batch_size']}'s {stage.batch_size} × "
                   f"{stage.crop[0]}×{stage.crop[1]}")
        chosen[name] = dataclasses.replace(stage, crop=list(crop), batch_size=batch)
        decisions.append(Decision(keys["crop"], list(crop), f"crop_rule {how}: {CROP_FRACTION:g} of each side of "
                                                            f"the smallest frame {frame[0]}×{frame[1]}, to a "
                                                            f"multiple of {CROP_MULTIPLE}"))
        decisions.append(Decision(keys["batch_size"], batch, why))
        parts.append(f"{name} {crop[0]}×{crop[1]}, batch {batch}" + (" (the batch as set)" if user_batch else ""))
    lines = []
    if parts:
        cfg = dataclasses.replace(cfg, **chosen)
        lines.append(f"crops {'; '.join(parts)} from frames of {frame[0]}×{frame[1]} (crop_rule "
                     f"{'auto: the data are real frames' if real else 'relative'}: {CROP_FRACTION:g} of each side, "
                     f"to a multiple of {CROP_MULTIPLE}, the batch keeping the pixels per step)")
    if kept:
        lines.append(f"crops {'; '.join(kept)} as set: the crop rule decides only what was left to it")
    if later:
        lines.append(f"crops decided at run time, from the smallest training frame ({later})")
    decision, line = _pretrain_decision(cfg, given=given, real=real)
    decisions.append(decision)
    if line:
        lines.insert(0, line)
    return Resolution(cfg, tuple(decisions), tuple(lines))


def _pretrain_decision(cfg: Config, *, given: Mapping[str, str], real: bool) -> tuple[Decision, str]:
    """The decision of ``teacher.pretrain`` (on or off as it runs) and its summary line ("" on synthetic data)."""
    t = cfg.teacher
    source = given.get("teacher.pretrain", f"preset {cfg.preset}")
    on = pretrain_on(cfg)
    if t.pretrain == "auto":
        why = ("the data are real frames and no teacher.init_checkpoint was given" if on else
               "teacher.init_checkpoint is given" if t.init_checkpoint else "synthetic data")
        rule = f"{source}; auto: {why}"
    else:
        rule = source
    decision = Decision("teacher.pretrain", "on" if on else "off", rule)
    if on:
        pre = pretrain_config(cfg).teacher
        why = ("because the data are real frames and no teacher.init_checkpoint was given"
               if t.pretrain == "auto" else "(teacher.pretrain=on)")
        return decision, (f"teachers start from a synthetic pre-training ({pre.steps} steps, {pre.crop[0]}×"
                          f"{pre.crop[1]}, {t.pretrain_data}, in RUN/pretrain) {why}")
    if not real:
        return decision, ""
    return decision, (f"teachers start from teacher.init_checkpoint {t.init_checkpoint}" if t.init_checkpoint else
                      "teachers start from a random init (teacher.pretrain=off) on real frames")


def resolve_real_defaults(cfg: Config, *, frame: tuple[int, int] | None = None,
                          given: Mapping[str, str] | None = None) -> tuple[Config, list[str]]:
    """:func:`resolve`'s config and summary lines (the API of before the one resolve step)."""
    resolution = resolve(cfg, frame=frame, given=given)
    return resolution.config, list(resolution.lines)
