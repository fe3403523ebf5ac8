"""``model.levels``: an irr_pwc with fewer pyramid levels trains, writes its depth into every checkpoint and
model.pt, loads back as the same network, is refused where it does not fit, and leaves the paper's 6-level runs'
hashes alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from distillflow.tasks.config import config_hash, load_config
from distillflow.tasks.errors import ConfigError
from distillflow.tasks.export import export_checkpoint
from distillflow.tasks.infer import load_model, read_model
from distillflow.tasks.training.stages import load_init_weights, train_teacher

TINY = ["train_data=[\"synthetic?split=train&n=4&size=64x96\"]", "teacher.steps=3", "teacher.ckpt_every=3",
        "teacher.batch_size=2", "device=cpu"]


def test_levels_is_hashed_only_when_it_is_not_the_papers_six():
    base = load_config(preset="tiny")
    assert config_hash(load_config(preset="tiny", overrides=["model.levels=6"])) == config_hash(base)
    four = load_config(preset="tiny", overrides=["model.levels=4"])
    assert config_hash(four, section="teacher") != config_hash(base, section="teacher")


def test_levels_other_than_six_need_irr_pwc():
    with pytest.raises(ConfigError, match="model.levels"):
        load_config(preset="tiny", overrides=["model.arch=pwc", "model.levels=4"])


def test_a_four_level_teacher_round_trips_through_its_checkpoint_and_model_file(tmp_path):
    cfg = load_config(preset="tiny", overrides=TINY + ["model.levels=4"])
    result = train_teacher(cfg, 0, tmp_path / "t0")
    assert result.finished
    _, info = read_model(tmp_path / "t0")  # the stage's model.pt
    assert info["levels"] == 4
    model = load_model(tmp_path / "t0", device="cpu")
    assert model.module.network.multiple == 16
    exported = export_checkpoint(result.checkpoints[-1], tmp_path / "exported.pt")
    again = load_model(exported, device="cpu")
    img = np.random.default_rng(0).random((56, 80, 3), dtype=np.float32)
    a = model.predict(img, img)
    b = again.predict(img, img)
    assert a.shape == (56, 80, 2)
    np.testing.assert_array_equal(a, b)
    # a 6-level config cannot start from it, and says which depth the checkpoint holds
    with pytest.raises(ConfigError, match="4 pyramid levels"):
        load_init_weights(load_config(preset="tiny", overrides=TINY), result.checkpoints[-1])
    assert torch.load(tmp_path / "exported.pt", weights_only=True)["levels"] == 4
