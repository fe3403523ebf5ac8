"""Typed config: presets, YAML files, overrides, range checks and the hash that guards resumption."""

from __future__ import annotations

import pytest

from distillflow.tasks.config import PRESETS, config_hash, dump_yaml, from_dict, load_config, to_dict
from distillflow.tasks.errors import ConfigError


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_load_and_round_trip(preset):
    cfg = load_config(preset=preset)
    assert cfg.preset == preset
    assert from_dict(to_dict(cfg)) == cfg


def test_file_then_overrides_take_precedence(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("preset: tiny\nteacher:\n  steps: 11\n  optim:\n    lr: 0.001\n")
    cfg = load_config(file=path, overrides=["teacher.steps=13", "student.crop=[64, 80]", "model.width=0.5"])
    assert cfg.preset == "tiny"
    assert cfg.teacher.steps == 13
    assert cfg.teacher.optim.lr == pytest.approx(1e-3)
    assert cfg.student.crop == [64, 80]
    assert cfg.model.width == 0.5
    # the preset's other values survive the partial file
    assert cfg.teacher.batch_size == PRESETS["tiny"]()["teacher"]["batch_size"]


@pytest.mark.parametrize("override, words", [
    ("teacher.steps=abc", ["teacher.steps", "expected int"]),
    ("teacher.stepz=3", ["unknown config key", "teacher.stepz", "steps"]),
    ("teacher.steps=0", ["teacher.steps", "at least 1"]),
    ("student.variant=3", ["student.variant", "1 (occlusion view) or 2"]),
    ("teacher.photometric=ncc", ["teacher.photometric", "census"]),
    ("labels.members_per_teacher=9", ["members_per_teacher", "teacher.keep"]),
    ("teacher.crop=[16, 16]", ["teacher.crop", "at least 32"]),
    ("model.width=true", ["model.width", "expected float"]),
    ("model.levels=2", ["model.levels", "3, 4, 5 or 6"]),
    ("nonsense", ["key.path=value"]),
])
def test_bad_values_name_the_key(override, words):
    with pytest.raises(ConfigError) as info:
        load_config(preset="tiny", overrides=[override])
    for w in words:
        assert w in str(info.value)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(file=tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("teacher: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(file=bad)
    with pytest.raises(ConfigError, match="unknown preset"):
        load_config(preset="huge")


def test_hash_ignores_where_it_runs_but_not_what_it_trains():
    base = load_config(preset="tiny")
    same = load_config(preset="tiny", overrides=["ray.num_cpus=8", "teacher.count=3", "teacher.num_cpus=2",
                                                 "eval_data=[\"synthetic?split=test&n=2\"]"])
    assert config_hash(base) == config_hash(same)
    other = load_config(preset="tiny", overrides=["teacher.steps=31"])
    assert config_hash(base) != config_hash(other)
    assert config_hash(base, section="teacher") != config_hash(other, section="teacher")
    # a student-only change leaves the teachers' hash alone, so finished teachers are reused
    student = load_config(preset="tiny", overrides=["student.steps=99"])
    assert config_hash(base, section="teacher") == config_hash(student, section="teacher")
    assert config_hash(base, section="student") != config_hash(student, section="student")


def test_dump_yaml_reloads(tmp_path):
    cfg = load_config(preset="demo", overrides=["seed=3"])
    path = tmp_path / "resolved.yaml"
    path.write_text(dump_yaml(cfg))
    assert load_config(file=path) == cfg


def test_exponent_without_dot_is_a_float(tmp_path):
    # YAML 1.1 reads 1e-4 as a string; users write learning rates that way
    cfg = load_config(preset="tiny", overrides=["teacher.optim.lr=1e-3"])
    assert cfg.teacher.optim.lr == pytest.approx(1e-3)
    path = tmp_path / "c.yaml"
    path.write_text("student:\n  optim:\n    lr: 2e-4\n")
    assert load_config(file=path).student.optim.lr == pytest.approx(2e-4)
    with pytest.raises(ConfigError, match="expected float"):
        load_config(preset="tiny", overrides=["teacher.optim.lr=fast"])


def test_paper_presets_carry_the_papers_settings():
    kitti, sintel = load_config(preset="paper"), load_config(preset="paper-sintel")
    for cfg in (kitti, sintel):
        for stage in (cfg.teacher, cfg.student, cfg.finetune):
            # PWC-Net+'s cycles after the teacher's warm-up (ours: docs/architecture.md, "Schedule reading (ours)")
            assert stage.optim.schedule == "warmup_then_pwcnet_plus" and stage.optim.lr == 1e-4 and stage.batch_size == 4
        assert cfg.teacher.members == "cycles"
        assert cfg.teacher.max_occluded == 1.0  # no collapse guard: the 200k warm-up does its job
        assert (cfg.teacher.steps, cfg.student.steps, cfg.finetune.steps, cfg.finetune.semi_steps) == \
            (800000, 600000, 1000000, 600000)
        assert cfg.teacher.level_weights == [1.0]  # every loss on the full-resolution flow, as DDFlow
    assert kitti.teacher.crop == [320, 896] and sintel.teacher.crop == [384, 768] == sintel.student.crop
    # milder geometric augmentation on KITTI than on Sintel
    assert kitti.teacher.augment.max_scale < sintel.teacher.augment.max_scale
    assert kitti.teacher.augment.max_rotation_deg < sintel.teacher.augment.max_rotation_deg
    assert all(s.startswith("sintel:") for s in sintel.eval_data + sintel.finetune.data)
    assert sintel.train_data == ["frames:/data/sintel-raw"]  # the raw movie frames (test_protocols.py: recipes)


def test_augment_ranges_are_checked():
    with pytest.raises(ConfigError, match=r"teacher\.augment\.affine_prob"):
        load_config(preset="tiny", overrides=["teacher.augment.affine_prob=1.5"])
    with pytest.raises(ConfigError, match=r"finetune\.augment\.max_rotation_deg"):
        load_config(preset="tiny", overrides=["finetune.augment.max_rotation_deg=90"])
