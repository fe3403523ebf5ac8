"""Defaults on a user's frames: on real training data the teachers start from a synthetic pre-training
trained inside the run (RUN/pretrain) and the crops follow the frame size; synthetic data keep the presets as
they are."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import cv2
import numpy as np
import pytest

from distillflow.tasks.config import PRESETS, config_hash, load_config
from distillflow.tasks.errors import ConfigError
from distillflow.tasks.io import checkpoint as ckpt
from distillflow.tasks.training.stages import (
    pretrain_config,
    pretrain_on,
    relative_crop,
    resolve_real_defaults,
    teacher_stage_hash,
    train_teacher,
)
from tests.doc_helpers import doc_block

#: a pre-training small enough for a test: the demo recipe on 4 synthetic scenes
SMALL_PRETRAIN = "synthetic?split=train&n=4&size=64x96"


def _frames(folder: Path, *, h: int, w: int, n: int = 3) -> str:
    """``n`` frames of a texture moving 2 px right per frame; returns the frames: SPEC."""
    folder.mkdir(parents=True, exist_ok=True)
    texture = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 255, (h, w + 2 * n, 3)).astype(np.uint8),
                               (5, 5), 0)
    for k in range(n):
        cv2.imwrite(str(folder / f"frame{k:02d}.png"), texture[:, 2 * (n - k):2 * (n - k) + w])
    return f"frames:{folder}"


def _own(spec: str, *extra: str):
    return load_config(preset="tiny", overrides=[f"train_data={json.dumps([spec])}", *extra])


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_the_presets_resolve_to_themselves_without_a_pretraining(preset):
    cfg = load_config(preset=preset)
    resolved, lines = resolve_real_defaults(cfg)
    assert resolved == cfg and config_hash(resolved) == config_hash(cfg)
    if preset in ("tiny", "demo"):  # synthetic data: nothing chosen, nothing printed
        assert lines == [] and not pretrain_on(cfg)
    elif preset == "paper-sintel-train":  # step 2 of the Sintel protocol: each teacher from its own raw teacher
        assert not pretrain_on(cfg) and "teachers start from teacher.init_checkpoint" in lines[0]
        assert "t{index}" in lines[0]
    else:  # the paper presets' real frames keep the paper's crops and its training from scratch
        assert not pretrain_on(cfg) and "random init" in lines[0]


def test_the_pretraining_is_the_demo_teacher_recipe():
    demo = load_config(preset="demo")
    pre = pretrain_config(load_config(preset="demo", overrides=["train_data=['frames:/x']"]))
    # the same stage hash as the demo's teachers: the pre-training of a demo run on frames is the demo's t0
    assert teacher_stage_hash(pre) == teacher_stage_hash(demo)
    assert (pre.teacher.steps, pre.teacher.crop, pre.train_data) == (800, [64, 96], [demo.teacher.pretrain_data])


def test_real_frames_turn_the_pretraining_on_and_the_crops_relative(tmp_path):
    cfg = _own(_frames(tmp_path / "f", h=388, w=584))
    assert relative_crop((388, 584)) == (160, 224) and relative_crop((100, 120)) == (64, 96)
    resolved, lines = resolve_real_defaults(cfg)
    assert pretrain_on(resolved)
    for stage in (resolved.teacher, resolved.student):
        assert stage.crop == [160, 224]
        assert stage.batch_size == 1  # tiny: 2 × 64×96 pixels per step → one 160×224 crop
    assert lines[0].startswith("teachers start from a synthetic pre-training (20 steps, 64×96")
    assert "because the data are real frames and no teacher.init_checkpoint was given" in lines[0]
    assert "crops teacher 160×224, batch 1; student 160×224, batch 1 from frames of 388×584" in lines[1]
    assert resolve_real_defaults(resolved)[0] == resolved  # idempotent: a stage command re-resolves a run's config
    fixed, _ = resolve_real_defaults(_own(_frames(tmp_path / "f", h=388, w=584), "teacher.crop_rule=fixed"))
    assert fixed.teacher.crop == [64, 96] and fixed.student.crop == [160, 224]
    # the batch keeps the pixels per step: 4 × 64×96 over 64×128 crops of 200×280 frames = 3
    wide, _ = resolve_real_defaults(_own(_frames(tmp_path / "g", h=200, w=280), "teacher.batch_size=4"))
    assert (wide.teacher.crop, wide.teacher.batch_size) == ([64, 128], 3)


def test_a_user_init_checkpoint_turns_the_pretraining_off(tmp_path):
    spec = _frames(tmp_path / "f", h=120, w=160)
    given = _own(spec, "teacher.init_checkpoint=runs/demo/teachers/t0/ckpt-00000600.pt")
    assert not pretrain_on(given)
    assert resolve_real_defaults(given)[1][0] == \
        "teachers start from teacher.init_checkpoint runs/demo/teachers/t0/ckpt-00000600.pt"
    assert not pretrain_on(_own(spec, "teacher.pretrain=off"))
    assert pretrain_on(load_config(preset="tiny", overrides=["teacher.pretrain=on"]))  # on: synthetic data too
    with pytest.raises(ConfigError, match="teacher.pretrain"):
        _own(spec, "teacher.pretrain=on", "teacher.init_checkpoint=x.pt")
    with pytest.raises(ConfigError, match="teacher.crop_rule"):
        _own(spec, "teacher.crop_rule=half")


def test_the_teacher_stage_hash_depends_on_the_pretraining(tmp_path):
    cfg = _own(_frames(tmp_path / "f", h=120, w=160), f"teacher.pretrain_data={SMALL_PRETRAIN}")
    finals = []
    for steps in (1, 2):
        pre = pretrain_config(load_config(preset="tiny", overrides=[
            f"train_data={json.dumps(cfg.train_data)}", f"teacher.pretrain_data={SMALL_PRETRAIN}",
            f"teacher.pretrain_steps={steps}"]))
        train_teacher(pre, 0, tmp_path / f"pre{steps}")
        finals.append(str(ckpt.list_checkpoints(tmp_path / f"pre{steps}")[-1][1]))
    hashes = {teacher_stage_hash(cfg, init=f) for f in finals}
    assert len(hashes) == 2
    off = teacher_stage_hash(load_config(preset="tiny", overrides=[f"train_data={json.dumps(cfg.train_data)}",
                                                                   "teacher.pretrain=off"]))
    assert all(h.startswith(off + ":") for h in hashes)  # the teacher config, then the pre-training's sha256
    with pytest.raises(ConfigError, match="pre-training"):
        teacher_stage_hash(cfg)


@pytest.mark.slow
def test_the_pretraining_stage_resumes_and_is_reused(tmp_path, ray_session):
    from distillflow.orchestrator.driver import stage_pretrain
    from distillflow.orchestrator.progress import ProgressBoard
    from distillflow.orchestrator.rundir import RunDirectory

    cfg = _own(_frames(tmp_path / "f", h=120, w=160), f"teacher.pretrain_data={SMALL_PRETRAIN}",
               "teacher.pretrain_steps=21")  # the recipe checkpoints every 20 steps
    run = RunDirectory.open(tmp_path / "run", cfg)
    train_teacher(pretrain_config(cfg), 0, run.stage_dir("pretrain"), stop_after=20)  # stopped at step 20
    board = ProgressBoard(enabled=False)
    first = stage_pretrain(cfg, run, board)
    assert (first["status"], first["steps"]) == ("resumed", 21)
    assert stage_pretrain(cfg, run, board)["status"] == "reused"


@pytest.mark.slow
def test_the_run_says_what_it_chose_and_the_teachers_start_from_the_pretraining(tmp_path, ray_session, capsys):
    from distillflow.orchestrator.cli import main

    spec = _frames(tmp_path / "f", h=200, w=280)
    args = ["teachers", "--preset", "tiny", "--run-dir", str(tmp_path / "run"), "--data", spec, "--no-progress",
            "--set", "teacher.count=1", "--set", "teacher.steps=2", "--set", "teacher.pretrain_steps=2",
            "--set", f"teacher.pretrain_data={SMALL_PRETRAIN}"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert out.startswith("defaults: teachers start from a synthetic pre-training (2 steps, 64×96")
    assert "defaults: crops teacher 64×128, batch 2; student 64×128, batch 2 from frames of 200×280" in out
    final = str(ckpt.list_checkpoints(tmp_path / "run" / "pretrain")[-1][1])
    state = json.loads((tmp_path / "run" / "teachers" / "t0" / "state.json").read_text())
    cfg, _ = resolve_real_defaults(_own(spec, "teacher.count=1", "teacher.steps=2", "teacher.pretrain_steps=2",
                                        f"teacher.pretrain_data={SMALL_PRETRAIN}"))
    assert state["finished"] and state["config_hash"] == teacher_stage_hash(cfg, init=final)


def test_the_real_scene_recipe_resolves_to_its_own_settings(real_data):
    """docs/results.md's recipe (an init checkpoint, 160×224 crops, batch 2) keeps its config and so its table."""
    g = real_data / "middlebury" / "other-data-gray"
    specs = [f"frames:{g / s}" for s in ("Dimetrodon", "Grove2", "RubberWhale", "Urban2")]
    cfg = load_config(overrides=[f"train_data={json.dumps(specs)}", "teacher.init_checkpoint=t0.pt",
                                 "teacher.batch_size=2", "teacher.crop=[160, 224]", "student.batch_size=2",
                                 "student.crop=[160, 224]"])
    resolved, lines = resolve_real_defaults(cfg)
    assert resolved == cfg and not pretrain_on(cfg)
    assert "from frames of 388×584" in lines[1]


def _recipe_overrides() -> list[str]:
    """The ``--set`` values of docs/results.md's real-scene command (the block that trains on the dev scenes)."""
    block = doc_block("docs/results.md", "bash", where=lambda b: "runs/middlebury-600" in b,
                      what="running the real-scene recipe (runs/middlebury-600)")
    words = shlex.split(block.replace("\\\n", " "))
    return [words[i + 1] for i, w in enumerate(words) if w == "--set"]


def test_the_real_scene_recipe_anneals_every_member_and_the_student():
    """docs/results.md's recipe ends each stage annealed: every ensemble member (a teacher's last ``keep``
    checkpoints) and the student's final checkpoint follow at least ckpt_every steps at a tenth of the peak, and
    the peak holds for most of each stage (the measurement behind it is in that section)."""
    from distillflow.tasks.training.schedule import lr_factor

    sets = [s for s in _recipe_overrides() if not s.startswith("teacher.init_checkpoint")]
    cfg = load_config(overrides=sets)
    for stage, members in ((cfg.teacher, cfg.labels.members_per_teacher), (cfg.student, 1)):
        factors = [lr_factor(stage.optim, steps=stage.steps, step=s) for s in range(stage.steps)]
        assert sum(f == 1.0 for f in factors) >= 0.8 * stage.steps, stage.optim
        first_member = stage.steps - (members - 1) * stage.ckpt_every  # the step of the oldest member's checkpoint
        assert all(f <= 0.1 for f in factors[first_member - stage.ckpt_every:]), (stage.optim, first_member)
