"""The training engine: exact resume, corrupt checkpoints, the NaN guard, pseudo-label averaging, infer and eval."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from distillflow.models import build_model
from distillflow.orchestrator.cli import main as cli
from distillflow.tasks.config import load_config
from distillflow.tasks.data.synthetic import SyntheticScenes
from distillflow.tasks.errors import ConfigError, NumericalError
from distillflow.tasks.evaluation.metrics import occlusion_f1
from distillflow.tasks.io import checkpoint as ckpt
from distillflow.tasks.io.flow_io import read_flo, read_image
from distillflow.tasks.labels.pseudo_label import ensemble_predict
from distillflow.tasks.runtime import choose_device, cpu_name
from distillflow.tasks.training.stages import TeacherObjective, open_training_data, teacher_stage_hash, train_teacher
from distillflow.tasks.training.train import build_stage_model, seed_everything, train

#: ``device=cpu``: these tests promise bitwise-equal resumes, which CUDA's atomics-based backward kernels do not give
TINY = ["train_data=[\"synthetic?split=train&n=6&size=64x96\"]", "teacher.steps=8", "teacher.ckpt_every=2",
        "teacher.log_every=2", "teacher.batch_size=2", "device=cpu"]


def tiny_cfg(*extra: str):
    return load_config(preset="tiny", overrides=[*TINY, *extra])


def weights(path) -> dict[str, torch.Tensor]:
    return ckpt.load_model_weights(path)[0]


def assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"parameter {k} differs"


def test_resume_from_a_mid_run_checkpoint_is_bitwise_equal(tmp_path):
    cfg = tiny_cfg()
    full = train_teacher(cfg, 0, tmp_path / "full")
    part = train_teacher(cfg, 0, tmp_path / "split", stop_after=3)       # stops at step 3, last checkpoint at 2
    assert not part.finished and part.step == 3
    rest = train_teacher(cfg, 0, tmp_path / "split")
    assert rest.resumed_from == 2 and rest.finished
    assert Path(full.checkpoints[-1]).name == Path(rest.checkpoints[-1]).name == "ckpt-00000008.pt"
    assert_same_weights(weights(full.checkpoints[-1]), weights(rest.checkpoints[-1]))
    # the optimiser state resumes too: the full state dicts are equal, not only the weights
    sa, sb = ckpt.load_checkpoint(full.checkpoints[-1]), ckpt.load_checkpoint(rest.checkpoints[-1])
    for k, v in sa["optimizer"]["state"].items():
        for name in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(v[name], sb["optimizer"]["state"][k][name])
    # each checkpoint names what its bits depend on beyond the config: the thread count and the CPU model
    assert sb["extra"]["torch_threads"] == torch.get_num_threads() and sb["extra"]["cpu"] == cpu_name() != ""


def test_teachers_can_start_from_a_checkpoint_of_the_same_network_only(tmp_path):
    """teacher.init_checkpoint: with lr 1e-12 the first checkpoint holds the init weights to 1e-9 (another seed's
    random init differs by far more); a checkpoint of another width is refused naming both networks."""
    source = train_teacher(tiny_cfg(), 0, tmp_path / "source").checkpoints[-1]
    frozen = tiny_cfg(f"teacher.init_checkpoint={source}", "teacher.optim.lr=1e-12", "seed=5")
    started = train_teacher(frozen, 0, tmp_path / "adapted")
    a, b = weights(started.checkpoints[0]), weights(source)
    assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], rtol=0, atol=1e-9) for k in a)
    fresh = weights(train_teacher(tiny_cfg("teacher.optim.lr=1e-12", "seed=5"), 0, tmp_path / "fresh").checkpoints[0])
    assert max(float((fresh[k] - b[k]).abs().max()) for k in b) > 1e-3
    assert ckpt.load_model_weights(started.checkpoints[0])[1]["init_from"] == source
    # the stage hash follows the init checkpoint's content: the same path with other weights is another teacher
    before = teacher_stage_hash(frozen)
    other = train_teacher(tiny_cfg("seed=9"), 0, tmp_path / "other").checkpoints[-1]
    for suffix in ("", ".sha256"):
        shutil.copyfile(other + suffix, source + suffix)
    assert teacher_stage_hash(frozen) != before and teacher_stage_hash(tiny_cfg()) == teacher_stage_hash(tiny_cfg())
    with pytest.raises(ConfigError, match=r"width 0\.25.*width 0\.5"):
        train_teacher(tiny_cfg(f"teacher.init_checkpoint={source}", "model.width=0.5"), 0, tmp_path / "wide")
    assert cli(["teachers", "--preset", "tiny", "--run-dir", str(tmp_path / "run"), "--no-progress",
                "--set", f"teacher.init_checkpoint={tmp_path / 'missing.pt'}"]) == 2


def test_corrupt_newest_checkpoint_is_refused_and_the_previous_one_used(tmp_path):
    cfg = tiny_cfg()
    full = train_teacher(cfg, 0, tmp_path / "full")
    train_teacher(cfg, 0, tmp_path / "run", stop_after=5)                # checkpoints 2 and 4
    newest = ckpt.list_checkpoints(tmp_path / "run")[-1][1]
    data = bytearray(Path(newest).read_bytes())
    data[len(data) // 2] ^= 0xFF                                         # one flipped byte: sha256 mismatch
    Path(newest).write_bytes(bytes(data))
    seen = []
    result = train_teacher(cfg, 0, tmp_path / "run", warn=seen.append)
    assert result.resumed_from == 2
    assert any("ckpt-00000004.pt" in w for w in seen), seen
    assert_same_weights(weights(full.checkpoints[-1]), weights(result.checkpoints[-1]))


class _PoisonedObjective:
    """The teacher objective, but the loss is NaN from ``bad_from`` on."""

    def __init__(self, inner, bad_from):
        self.inner, self.bad_from = inner, bad_from
        self.name, self.input_norm = inner.name, inner.input_norm

    def make_batch(self, step):
        return self.inner.make_batch(step)

    def loss(self, model, batch, step):
        loss, terms = self.inner.loss(model, batch, step)
        return (loss * float("nan") if step >= self.bad_from else loss), terms


def test_nan_loss_is_not_applied_and_leaves_the_last_good_checkpoint(tmp_path):
    cfg = tiny_cfg("teacher.optim.max_bad_steps=3")
    seed_everything(1)
    model = build_stage_model(cfg)
    objective = _PoisonedObjective(TeacherObjective(cfg, open_training_data(cfg.train_data), seed=1), bad_from=4)
    out = tmp_path / "t"
    seen = []
    with pytest.raises(NumericalError, match="3 consecutive steps gave NaN/Inf"):
        train(objective, model, cfg.teacher, out_dir=out, seed=1, device=torch.device("cpu"),
              extra={"arch": cfg.model.arch, "width": cfg.model.width}, warn=seen.append)
    assert len(seen) == 3 and "step skipped" in seen[0]
    steps = [s for s, _ in ckpt.list_checkpoints(out)]
    assert steps == [2, 4]
    state = ckpt.load_checkpoint(ckpt.list_checkpoints(out)[-1][1])
    assert all(torch.isfinite(v).all() for v in state["model"].values())
    # the weights in memory were never stepped with the NaN gradient
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert_same_weights(state["model"], {k: v for k, v in model.state_dict().items()})


class _Oracle(torch.nn.Module):
    """A 'network' that returns the GT flows of one synthetic pair (forward for (I1, I2), backward for (I2, I1))."""

    def __init__(self, fw: torch.Tensor, bw: torch.Tensor, img1: torch.Tensor):
        super().__init__()
        self.fw, self.bw, self.img1 = fw, bw, img1

    def forward(self, a, b):
        out = [self.fw if torch.equal(x[None], self.img1) else self.bw for x in a]
        return [torch.cat(out)]


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None].float()


def test_average_of_identical_checkpoints_equals_one_prediction():
    torch.manual_seed(0)
    model = build_model("irr_pwc", width=0.25).eval()
    s = SyntheticScenes(n=1, size=(64, 96), seed=5, split="test")[0]
    a, b = _t(s.img1), _t(s.img2)
    one = ensemble_predict([(model, {})], a, b)
    five = ensemble_predict([(model, {})] * 5, a, b)
    for key in ("flow_fw", "flow_bw", "conf_fw", "conf_bw"):
        torch.testing.assert_close(one[key], five[key], rtol=0, atol=1e-6)
    assert float(five["spread_fw"].max()) < 1e-5


def test_confidence_of_gt_consistent_flows_matches_gt_occlusion():
    scores = []
    for s in SyntheticScenes(n=4, size=(96, 128), seed=2, split="test"):
        oracle = _Oracle(_t(s.flow), _t(s.flow_bw), _t(s.img1))
        pred = ensemble_predict([(oracle, {}), (oracle, {})], _t(s.img1), _t(s.img2))
        unconfident = pred["conf_fw"][0].numpy() < 0.5
        scores.append(occlusion_f1(unconfident, s.occ))
        torch.testing.assert_close(pred["flow_fw"], _t(s.flow))
    assert np.mean(scores) >= 0.85, scores


def _random_checkpoint(folder: Path) -> str:
    torch.manual_seed(0)
    model = build_model("irr_pwc", width=0.25)
    opt = torch.optim.Adam(model.parameters())
    return str(ckpt.save_checkpoint(folder, 1, model=model, optimizer=opt,
                                    extra={"arch": "irr_pwc", "width": 0.25, "input_norm": "unit"}))


def test_infer_on_grove2_writes_full_size_flow_and_pictures(real_data, tmp_path):
    seq = real_data / "middlebury" / "other-data-gray" / "Grove2"
    ckpt_path = _random_checkpoint(tmp_path / "ck")
    out, vis, conf = tmp_path / "grove2.flo", tmp_path / "grove2.png", tmp_path / "conf.png"
    rc = cli(["infer", "--checkpoint", ckpt_path, str(seq / "frame10.png"), str(seq / "frame11.png"),
              "-o", str(out), "--vis", str(vis), "--confidence", str(conf)])
    assert rc == 0
    flow = read_flo(out)
    assert flow.shape == (480, 640, 2)
    assert read_image(vis).shape == (480, 640, 3)
    assert read_image(conf).shape == (480, 640, 3)


@pytest.mark.parametrize("spec, n", [("middlebury:{root}/middlebury", 4), ("sintel:{root}/sintel?pass=clean", 2),
                                     ("kitti2012:{root}/kitti2012", 2)])
def test_eval_checkpoint_on_official_layouts(real_data, tmp_path, capsys, spec, n):
    ckpt_path = _random_checkpoint(tmp_path / "ck")
    rc = cli(["eval", "--checkpoint", ckpt_path, "--dataset", spec.format(root=real_data), "--json"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["sequences"]) == n
    for row in result["sequences"]:
        assert row["epe_all"] is not None and np.isfinite(row["epe_all"])
        assert row["occ_f1"] is not None or spec.startswith("kitti") or spec.startswith("middlebury")
    assert result["mean"]["epe_all"] > 0


def test_device_is_chosen_at_run_time():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert choose_device("auto").type == expected
    assert choose_device("cpu").type == "cpu"


@pytest.mark.slow
def test_teacher_learns_flow_below_zero_flow_on_the_held_out_split(tmp_path):
    """300 steps of stage 1 on 48×64 frames (about 75 s on 2 threads) already beat zero flow on unseen scenes; an
    untrained network does not. Measured on an AMD EPYC (2 cores, no GPU) with 2 threads: 2.16 px against zero
    flow's 2.35 (on 64×96 frames, 3.21 against 3.40 in 165 s). MKL's code paths and the thread count change the
    trajectory, so the bound is zero flow itself (the demo trains longer and beats it by 30 %). The test takes both
    cores while it trains (the suite runs one test at a time) and gives the process back its one thread."""
    from distillflow.tasks.data.datasets import open_dataset
    from distillflow.tasks.evaluation.baselines import classical_flow
    from distillflow.tasks.evaluation.evaluate import evaluate
    from distillflow.tasks.infer import load_model

    cfg = load_config(preset="tiny", overrides=[
        "train_data=[\"synthetic?split=train&n=64&size=48x64\"]", "teacher.steps=300", "teacher.ckpt_every=300",
        "teacher.batch_size=4", "teacher.crop=[48, 64]", "teacher.optim.lr=1e-3", "model.width=0.5",
        "teacher.warmup_fraction=0.99"])
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        result = train_teacher(cfg, 0, tmp_path / "t0")
    finally:
        torch.set_num_threads(threads)
    held_out = open_dataset("synthetic?split=test&n=12&size=48x64")
    zero = evaluate(held_out, lambda s: classical_flow("zero", s.img1, s.img2), method="zero")["mean"]["epe_all"]
    trained = evaluate(held_out, load_model(result.checkpoints[-1]), method="teacher")["mean"]["epe_all"]
    from distillflow.tasks.infer import FlowModel
    from distillflow.tasks.training.train import build_stage_model, seed_everything

    seed_everything(cfg.seed)
    untrained = evaluate(held_out, FlowModel(build_stage_model(cfg), info={"input_norm": "unit"}),
                         method="untrained")["mean"]["epe_all"]
    assert trained < zero and trained < untrained, (trained, zero, untrained)


# ---------------------------------------------------------------------------------------------------------------
# mixed precision

def test_bf16_step_on_cpu_is_finite_and_close_to_fp32_and_fp16_needs_cuda(tmp_path):
    """The teacher's loss on one batch with the forward in bf16 (autocast on CPU) is finite and within 5 % of the
    fp32 loss, its flows float32; a one-step bf16 stage trains; fp16 on CPU is a ConfigError naming the key."""
    from distillflow.tasks.runtime import AutocastForward

    cfg = tiny_cfg("teacher.steps=1", "teacher.batch_size=1", "teacher.crop=[64, 64]", "teacher.precision=bf16")
    seed_everything(3)
    model = build_stage_model(cfg)
    objective = TeacherObjective(cfg, open_training_data(cfg.train_data), seed=3)
    batch = objective.make_batch(0)
    half = AutocastForward(model, dtype=torch.bfloat16, device_type="cpu")
    with torch.no_grad():
        full, _ = objective.loss(model, batch, 10)
        low, _ = objective.loss(half, batch, 10)
        assert all(f.dtype == torch.float32 for f in half(batch["img1"], batch["img2"]))
    assert low.dtype == torch.float32 and torch.isfinite(low)
    assert abs(float(low) - float(full)) <= 0.05 * abs(float(full)), (float(low), float(full))
    result = train_teacher(cfg, 0, tmp_path / "bf16")
    assert result.finished and result.skipped_steps == 0 and np.isfinite(result.last_loss)
    with pytest.raises(ConfigError, match=r"teacher.precision = 'fp16' needs a CUDA device.*teacher.precision=bf16"):
        train_teacher(tiny_cfg("teacher.precision=fp16"), 0, tmp_path / "fp16")
    assert not (tmp_path / "fp16").exists() or not any((tmp_path / "fp16").glob("ckpt-*"))


def test_precision_setting_is_checked_and_hashed_only_away_from_fp32():
    from distillflow.tasks.config import config_hash

    default, fp32, bf16 = tiny_cfg(), tiny_cfg("student.precision=fp32"), tiny_cfg("student.precision=bf16")
    assert default.student.precision == "fp32"
    # run directories made before the key existed keep their hash; another precision retrains the stage
    assert config_hash(default, section="student") == config_hash(fp32, section="student")
    assert config_hash(bf16, section="student") != config_hash(default, section="student")
    with pytest.raises(ConfigError, match="student.precision = 'fp8'.*one of fp32, bf16, fp16"):
        tiny_cfg("student.precision=fp8")


def test_the_students_levels_are_hashed_only_away_from_full_resolution():
    """student.level_weights came after run directories existed: at its default it is left out of what is hashed
    (those runs keep their student's hash), any other value retrains the student."""
    from distillflow.tasks.config import _strip, config_hash, to_dict

    default, levels = tiny_cfg(), tiny_cfg("student.level_weights=[1.0, 0.5]")
    assert default.student.level_weights == [1.0]
    assert "level_weights" not in _strip(to_dict(default))["student"]
    assert _strip(to_dict(levels))["student"]["level_weights"] == [1.0, 0.5]
    assert config_hash(levels, section="student") != config_hash(default, section="student")
    assert config_hash(levels, section="teacher") == config_hash(default, section="teacher")


def test_under_autocast_the_warp_grid_and_the_flows_stay_float32():
    """bf16 features warped under autocast: sampled on a float32 grid (as the float32 warp of the same values,
    then rounded to bf16), handed back in bf16; IRR-PWC's flows under autocast are float32."""
    from distillflow.models.warp import warp

    g = torch.Generator().manual_seed(0)
    feats = torch.rand(1, 4, 16, 600, generator=g).to(torch.bfloat16)
    flow = torch.full((1, 2, 16, 600), 0.37)
    flow[:, 0] = torch.linspace(0, 3, 600)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got, valid = warp(feats, flow)
    want, _ = warp(feats.float(), flow)
    assert got.dtype == torch.bfloat16 and valid.dtype == torch.bfloat16
    assert torch.equal(got, want.to(torch.bfloat16))
    model = build_model("irr_pwc", width=0.25)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        flows = model(torch.rand(1, 3, 64, 64, generator=g), torch.rand(1, 3, 64, 64, generator=g))
    assert all(f.dtype == torch.float32 for f in flows)


def test_the_fp16_loss_scale_survives_a_checkpoint_as_json():
    """A loss scaler that backed off after an overflow and grew its tracker continues from the checkpoint's plain
    JSON state (scale and growth tracker), not from its initial scale."""
    import json

    from distillflow.tasks.training.train import restore_scaler, scaler_state

    param = torch.nn.Parameter(torch.ones(3))
    optimizer = torch.optim.SGD([param], lr=0.1)
    scaler = torch.amp.GradScaler("cpu", init_scale=1024.0, growth_interval=3)
    for grad in (float("inf"), 1.0, 1.0):  # one overflow (scale halves, step skipped), then two good steps
        optimizer.zero_grad()
        scaler.scale(param.sum() * grad).backward()
        scaler.step(optimizer)
        scaler.update()
    saved = json.loads(json.dumps(scaler_state(scaler)))
    assert saved["scale"] == 512.0 and saved["_growth_tracker"] == 2
    fresh = torch.amp.GradScaler("cpu", init_scale=1024.0, growth_interval=3)
    restore_scaler(fresh, saved)
    assert fresh.get_scale() == 512.0 and fresh.state_dict() == scaler.state_dict()
    assert scaler_state(None) is None
    restore_scaler(None, saved)  # fp32 / bf16 stages have no scaler: nothing to restore
