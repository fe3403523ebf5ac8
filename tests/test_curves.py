"""Training curves: metrics.jsonl of every stage (fields, steps, resume after a stop or a kill, object stores),
TensorBoard events, validation during training, that none of it changes the weights, and the curves picture."""

from __future__ import annotations

import json
import struct
import sys
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from distillflow.orchestrator.report import render_markdown
from distillflow.orchestrator.rundir import RunDirectory
from distillflow.tasks.config import config_hash, load_config
from distillflow.tasks.errors import ConfigError
from distillflow.tasks.infer import FlowModel
from distillflow.tasks.io import checkpoint as ckpt
from distillflow.tasks.io.storage import RunFS
from distillflow.tasks.training import curves
from distillflow.tasks.training.stages import train_finetune, train_teacher
from distillflow.tasks.training.train import Replicas

#: 8 teacher steps of batch 2 on CPU (bitwise resumes), a line every 2 steps, a checkpoint every 2
TINY = ["train_data=[\"synthetic?split=train&n=6&size=64x96\"]", "teacher.steps=8", "teacher.ckpt_every=2",
        "teacher.log_every=2", "teacher.batch_size=2", "device=cpu"]
VAL = "logging.val_data=synthetic?split=train&n=2&size=64x96&seed=99"


def tiny_cfg(*extra: str):
    return load_config(preset="tiny", overrides=[*TINY, *extra])


def lines_of(folder) -> list[dict]:
    return curves.read_metrics(RunFS.open(folder))


def without_timing(lines: list[dict]) -> list[dict]:
    return [{k: v for k, v in line.items() if k not in curves.TIMING_FIELDS} for line in lines]


def event_scalars(folder: Path) -> dict[str, list[int]]:
    """{tag: [steps]} of every scalar in the TensorBoard event files of ``folder`` (TFRecord framing read here)."""
    from tensorboardX.proto.event_pb2 import Event

    found: dict[str, list[int]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            event = Event.FromString(data[pos + 12:pos + 12 + length])
            pos += 12 + length + 4
            for value in event.summary.value:
                found.setdefault(value.tag, []).append(event.step)
    return found


def test_a_tiny_teacher_writes_one_line_per_log_step_with_every_field(tmp_path):
    cfg = tiny_cfg("teacher.log_every=3")
    train_teacher(cfg, 0, tmp_path / "t0")
    lines = lines_of(tmp_path / "t0")
    assert [line["step"] for line in lines] == [3, 6, 8]  # every log_every steps and the last one
    for line in lines:
        assert {"step", "time", "lr", "loss", "loss_ema", "terms", "samples_per_s", "data_wait_share"} <= set(line)
        assert "cuda_mem_mb" not in line and not any(k.startswith("val_") for k in line)  # CPU, no validation
        assert line["lr"] == pytest.approx(3e-4) and np.isfinite(line["loss"]) and np.isfinite(line["loss_ema"])
        assert {"photometric", "smoothness"} <= set(line["terms"]) and all(np.isfinite(list(line["terms"].values())))
        assert line["samples_per_s"] > 0 and 0 <= line["data_wait_share"] <= 1
    state = json.loads((tmp_path / "t0" / "state.json").read_text())
    assert state["loss"] == pytest.approx(lines[-1]["loss_ema"])  # the same EMA the progress log shows


def test_resume_after_a_stop_or_a_kill_gives_the_uninterrupted_file(tmp_path, monkeypatch):
    """Stopped after 3 steps (checkpoint 2, lines 2 written at the end of the call), or killed after 5 (the end of
    the call never comes: only the lines flushed with checkpoint 4 are on disk) with checkpoint 4 then lost: each
    resumed run's file has every step once, equal to the uninterrupted run's but for the timing fields (validation
    included: the same weights give the same EPE)."""
    cfg = tiny_cfg("logging.eval_every=4", VAL)
    train_teacher(cfg, 0, tmp_path / "whole")
    whole = without_timing(lines_of(tmp_path / "whole"))
    assert [line["step"] for line in whole] == [2, 4, 6, 8]

    train_teacher(cfg, 0, tmp_path / "stopped", stop_after=3)
    assert [line["step"] for line in lines_of(tmp_path / "stopped")] == [2]
    assert train_teacher(cfg, 0, tmp_path / "stopped").resumed_from == 2
    assert without_timing(lines_of(tmp_path / "stopped")) == whole

    with monkeypatch.context() as m:  # a kill: nothing runs at the end of the call
        m.setattr(curves.StageCurves, "close", lambda self, failed=False: None)
        train_teacher(cfg, 0, tmp_path / "killed", stop_after=5)
    assert [line["step"] for line in lines_of(tmp_path / "killed")] == [2, 4]
    newest = tmp_path / "killed" / ckpt.checkpoint_name(4)
    newest.unlink()  # lost: the resume starts from step 2, and the file's line 4 is redone
    assert train_teacher(cfg, 0, tmp_path / "killed").resumed_from == 2
    assert without_timing(lines_of(tmp_path / "killed")) == whole


def test_an_object_store_stage_folder_gets_the_same_file_and_its_tensorboard_events(tmp_path):
    """mock:// (as s3://: no append, no rename): stopped and resumed, the file equals a local uninterrupted run's;
    the event files written locally are uploaded to STAGE/tb/."""
    cfg = tiny_cfg("logging.tensorboard=true")
    train_teacher(cfg, 0, tmp_path / "local")
    root = f"mock://curves-{uuid.uuid4().hex[:8]}/t0"
    train_teacher(cfg, 0, root, stop_after=3)
    train_teacher(cfg, 0, root)
    assert without_timing(lines_of(root)) == without_timing(lines_of(tmp_path / "local"))
    fs = RunFS.open(root)
    uploaded = [n for n in fs.listdir("tb") if n.startswith("events.out.tfevents.")]
    assert len(uploaded) == 2  # one event file per call
    for name in uploaded:
        (tmp_path / "copy").mkdir(exist_ok=True)
        (tmp_path / "copy" / name).write_bytes(fs.read_bytes(f"tb/{name}"))
    assert sorted(set(event_scalars(tmp_path / "copy")["train/loss"])) == [2, 4, 6, 8]


def test_tensorboard_events_appear_in_the_stage_folder_when_on(tmp_path):
    train_teacher(tiny_cfg(), 0, tmp_path / "off")
    assert not (tmp_path / "off" / "tb").exists()
    train_teacher(tiny_cfg("logging.tensorboard=true", "logging.eval_every=4", VAL), 0, tmp_path / "on")
    tags = event_scalars(tmp_path / "on" / "tb")
    assert tags["train/loss"] == tags["train/lr"] == [2, 4, 6, 8]
    assert tags["terms/photometric"] == [2, 4, 6, 8] and tags["val/epe_all"] == [4, 8]


def test_tensorboard_without_a_writer_package_is_a_config_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    with pytest.raises(ConfigError, match=r"logging\.tensorboard.*tensorboardX"):
        curves.summary_writer_class()


def test_validation_lines_come_every_eval_every_steps_with_finite_epe(tmp_path):
    cfg = tiny_cfg("teacher.log_every=3", "logging.eval_every=2", VAL)
    train_teacher(cfg, 0, tmp_path / "t0")
    lines = lines_of(tmp_path / "t0")
    assert [line["step"] for line in lines] == [2, 3, 4, 6, 8]  # log steps and validation steps, each once
    validated = [line for line in lines if "val_epe_all" in line]
    assert [line["step"] for line in validated] == [2, 4, 6, 8]
    for line in validated:
        for key in ("val_epe_all", "val_epe_noc", "val_epe_occ"):
            assert np.isfinite(line[key]) and line[key] >= 0, (key, line)
        assert line["val_s"] >= 0 and "loss" in line  # merged into the step's line


def _final_state(folder: Path) -> dict:
    return ckpt.load_checkpoint(ckpt.list_checkpoints(folder)[-1][1])


def _assert_same_state(a: dict, b: dict) -> None:
    assert a["model"].keys() == b["model"].keys()
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), f"weight {key} differs"
    for index, state in a["optimizer"]["state"].items():
        for name in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(state[name], b["optimizer"]["state"][index][name])
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])  # validation drew nothing from the global RNGs
    assert a["rng"]["numpy"]["pos"] == b["rng"]["numpy"]["pos"] and a["rng"]["python"] == b["rng"]["python"]


def test_logging_and_validation_leave_the_weights_bitwise_identical(tmp_path):
    """The teacher and the fine-tuned model after a few steps: validation every 2 steps and TensorBoard on, against
    both off; the weights, Adam's moments and the RNG states are bitwise equal, and the config hash is one."""
    plain, logged = tiny_cfg(), tiny_cfg("logging.eval_every=2", VAL, "logging.tensorboard=true")
    assert config_hash(plain) == config_hash(logged)
    assert all(config_hash(plain, section=s) == config_hash(logged, section=s)
               for s in ("teacher", "student", "finetune"))
    train_teacher(plain, 0, tmp_path / "plain")
    train_teacher(logged, 0, tmp_path / "logged")
    assert any("val_epe_all" in line for line in lines_of(tmp_path / "logged"))
    _assert_same_state(_final_state(tmp_path / "plain"), _final_state(tmp_path / "logged"))

    init = ckpt.list_checkpoints(tmp_path / "plain")[-1][1]
    finetune = ["finetune.enabled=true", "finetune.data=[\"synthetic?split=train&n=4&size=64x96\"]",
                "finetune.steps=4", "finetune.ckpt_every=2", "finetune.log_every=1", "finetune.batch_size=2",
                "finetune.crop=[64, 96]"]
    train_finetune(tiny_cfg(*finetune), init, tmp_path / "ft-plain")
    train_finetune(tiny_cfg(*finetune, "logging.eval_every=2", VAL), init, tmp_path / "ft-logged")
    validated = [line["step"] for line in lines_of(tmp_path / "ft-logged") if "val_epe_all" in line]
    assert validated == [2, 4] and "sup" in lines_of(tmp_path / "ft-logged")[0]["terms"]
    _assert_same_state(_final_state(tmp_path / "ft-plain"), _final_state(tmp_path / "ft-logged"))


class _Noisy(torch.nn.Module):
    """A network whose forward draws from the torch, NumPy and Python global RNGs (as dropout or a random
    augmentation inside a model would)."""

    def __init__(self):
        super().__init__()
        from distillflow.models import build_model

        self.net = build_model("irr_pwc", width=0.25)
        self.min_size = getattr(self.net, "min_size", 1)

    def forward(self, a, b):
        import random

        torch.rand(3), np.random.rand(3), random.random()
        return self.net(a, b)


def test_validation_restores_every_rng_and_the_training_mode():
    import random

    model = _Noisy().train()
    validate = curves.Validator(VAL.split("=", 1)[1], info={"arch": "irr_pwc", "width": 0.25}, alpha1=0.01,
                                alpha2=0.5, predictor=FlowModel)
    before = (torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate())
    result = validate(model, step=1)
    assert np.isfinite(result["val_epe_all"])
    assert torch.equal(before[0], torch.get_rng_state()) and np.array_equal(before[1], np.random.get_state()[1])
    assert before[2] == random.getstate()
    assert all(m.training for m in model.modules())  # FlowModel put it in eval mode; train mode is back


def test_validation_predicts_with_the_predictor_it_is_given():
    """The curves know no inference API: the Validator evaluates whatever predictor it is handed (here zero flow,
    whose EPE is the mean length of the ground truth) and refuses to start without one."""
    from distillflow.tasks.data.datasets import open_dataset

    spec = VAL.split("=", 1)[1]
    zero = lambda network, *, info, alpha1, alpha2: (lambda s: {"flow": np.zeros((s.height, s.width, 2), np.float32)})
    result = curves.Validator(spec, info={}, alpha1=0.01, alpha2=0.5, predictor=zero)(_Noisy(), step=1)
    lengths = [np.linalg.norm(s.flow, axis=-1)[np.ones(s.flow.shape[:2], bool) if s.valid is None else s.valid > 0]
               .mean() for s in open_dataset(spec)]
    assert result["val_epe_all"] == pytest.approx(float(np.mean(lengths)), rel=1e-5)
    with pytest.raises(TypeError, match="predictor"):
        curves.Validator(spec, info={}, alpha1=0.01, alpha2=0.5, predictor=None)


def test_every_replica_reports_its_lines_and_only_the_writer_keeps_the_file(tmp_path):
    """Replicas.report (Ray Train's report in orchestrator/ddp.py) gets each line of the curves; a replica that is
    not rank 0 reports too but writes nothing."""
    cfg = tiny_cfg()
    reported = []
    train_teacher(cfg, 0, tmp_path / "t0", replicas=Replicas(report=reported.append))
    assert reported == lines_of(tmp_path / "t0") and [line["step"] for line in reported] == [2, 4, 6, 8]
    other = []
    (tmp_path / "t1").mkdir()
    train_teacher(cfg, 0, tmp_path / "t1", replicas=Replicas(rank=1, size=1, report=other.append))
    assert [line["step"] for line in other] == [2, 4, 6, 8] and not (tmp_path / "t1" / "metrics.jsonl").exists()


def test_the_logging_keys_are_checked():
    with pytest.raises(ConfigError, match=r"logging\.eval_every = 5.*logging\.val_data"):
        load_config(preset="tiny", overrides=["logging.eval_every=5"])
    with pytest.raises(ConfigError, match=r"logging\.eval_every"):
        load_config(preset="tiny", overrides=["logging.eval_every=-1"])
    with pytest.raises(ConfigError, match=r"logging\.val_data"):
        load_config(preset="tiny", overrides=["logging.val_data=''", "logging.eval_every=1"])
    assert load_config(preset="tiny").logging.eval_every == 0


def test_damaged_lines_are_dropped_with_a_warning_and_the_rest_kept(tmp_path):
    good = {"step": 2, "loss": 1.0}
    seen = []
    lines = curves.parse_lines(json.dumps(good) + "\n{torn\n[1]\n", where="x/metrics.jsonl", warn=seen.append)
    assert lines == [good] and "2 line(s)" in seen[0]


def test_the_run_report_links_a_curves_picture_of_every_stage(tmp_path):
    """RunDirectory.write_report draws RUN/vis/curves.png from the stage folders' metrics.jsonl and report.md links
    it; a run without curves has no such section."""
    cfg = tiny_cfg("teacher.count=2")
    run = RunDirectory.open(tmp_path / "run", cfg)
    for index, base in ((0, 6.0), (1, 6.5)):
        lines = [{"step": s, "lr": 3e-4, "loss": base - s / 10, "loss_ema": base - s / 12, "val_epe_all": 3 - s / 20}
                 for s in range(2, 32, 2)]
        run.fs.write_text_atomic(f"teachers/t{index}/metrics.jsonl", "".join(json.dumps(line) + "\n" for line in lines))
    run.fs.write_text_atomic("student/metrics.jsonl", json.dumps({"step": 5, "lr": 3e-4, "loss": 0.5}) + "\n")
    report = {"preset": "tiny", "wall_s": 1.0, "stages": {}, "results": []}
    run.write_report(report)
    assert report["curves"] == "vis/curves.png"
    picture = cv2.imread(str(tmp_path / "run" / "vis" / "curves.png"))
    assert picture is not None and picture.shape[0] > 400 and picture.shape[1] > 1000  # two rows of three panels
    assert "![training curves](vis/curves.png)" in (tmp_path / "run" / "report.md").read_text()
    assert "Training curves" not in render_markdown({"preset": "tiny", "wall_s": 1.0, "stages": {}, "results": []})
