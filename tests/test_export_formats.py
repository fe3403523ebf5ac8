"""Exported programs that ship: a .pt2 for any batch and any size that is a multiple of the network's stride (64
at the paper's 6 levels, 16 at 4), an ONNX graph run by onnxruntime, both agreeing with the checkpoint; an exported
file handed to --checkpoint says what it is."""

from __future__ import annotations

import contextlib
import importlib.util
import io
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import distillflow
from distillflow.models import build_model
from distillflow.orchestrator.cli import main as cli_main
from distillflow.tasks.errors import CheckpointError
from distillflow.tasks.io import checkpoint as ckpt

#: (batch, H, W) the round trips are checked at: other sizes and batches than the export's example (2×128×192)
SIZES = ((1, 128, 128), (3, 192, 256))


def lively_checkpoint(folder: Path, *, seed: int = 0, levels: int = 6) -> str:
    """A checkpoint of a small IRR-PWC of ``levels`` pyramid levels whose flow heads are not near zero, so its flows
    are pixels, not 1e-5."""
    torch.manual_seed(seed)
    net = build_model("irr_pwc", width=0.25, levels=levels)
    with torch.no_grad():
        for module in net.modules():
            if getattr(module, "is_flow_head", False):
                module.weight.normal_(0.0, 0.05)
    opt = torch.optim.Adam(net.parameters())
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    return str(ckpt.save_checkpoint(folder, 5, model=net, optimizer=opt, scheduler=sched,
                                    extra={"arch": "irr_pwc", "width": 0.25, "input_norm": "unit", "stage": "student",
                                           **({} if levels == 6 else {"levels": levels})}))


def frames(batch: int, h: int, w: int, *, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Two B×3×H×W float frames in [0, 1]: a smooth texture and the same texture shifted 3 px."""
    g = torch.Generator().manual_seed(seed)
    base = torch.nn.functional.interpolate(torch.rand(batch, 3, h // 8, w // 8 + 2, generator=g),
                                           size=(h, w + 16), mode="bilinear", align_corners=False)
    return base[..., 3:w + 3].contiguous(), base[..., :w].contiguous()


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> str:
    """A 4-level network (the demo's depth): its programs take sizes that are multiples of 16, and it traces and
    exports in about half the 6-level network's time (ONNX: 97 s against 167 s on 2 cores)."""
    return lively_checkpoint(tmp_path_factory.mktemp("export") / "student", levels=4)


def reference(source: str, img1: torch.Tensor, img2: torch.Tensor) -> np.ndarray:
    """The checkpoint's own forward flow, B×2×H×W."""
    flow = distillflow.load_model(source, device="cpu").predict(img1, img2)
    assert float(flow.abs().max()) > 0.05, "the test network predicts no motion: the round trip would prove nothing"
    return flow.numpy()


@pytest.fixture(scope="module")
def exported(source, tmp_path_factory) -> SimpleNamespace:
    """One ``distillflow export SOURCE -o m.pt --program m.pt2 --onnx m.onnx`` (the program and the graph share one
    trace) and what it printed; the ONNX graph only where the `export` extra is installed."""
    folder = tmp_path_factory.mktemp("exported")
    out = SimpleNamespace(model=folder / "m.pt", program=folder / "m.pt2", onnx=None)
    args = ["export", source, "-o", str(out.model), "--program", str(out.program)]
    if importlib.util.find_spec("onnxscript") is not None:
        out.onnx = folder / "m.onnx"
        args += ["--onnx", str(out.onnx)]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        out.code = cli_main(args)
    out.printed = printed.getvalue()
    return out


@pytest.mark.slow
def test_pt2_program_takes_other_batches_and_sizes_and_gives_the_checkpoint_flow(exported, source):
    assert exported.code == 0 and "multiples of 16" in exported.printed
    assert "torch.export program" in exported.printed and exported.model.exists()
    module = torch.export.load(str(exported.program)).module()
    for batch, h, w in SIZES:
        img1, img2 = frames(batch, h, w)
        out = module(img1, img2).detach().numpy()
        assert out.shape == (batch, 2, h, w)
        np.testing.assert_allclose(out, reference(source, img1, img2), atol=1e-4)
    with pytest.raises(Exception, match="Guard failed|size|constraint"):  # not a multiple of 16: refused, not wrong
        module(*frames(1, 100, 128))


@pytest.mark.slow
def test_onnx_graph_run_by_onnxruntime_gives_the_checkpoint_flow_at_other_sizes(exported, source):
    pytest.importorskip("onnxscript")
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    assert exported.code == 0 and "ONNX graph" in exported.printed
    out = exported.onnx
    graph = onnx.load(str(out))
    assert max(o.version for o in graph.opset_import if o.domain in ("", "ai.onnx")) >= 16
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["img1", "img2"]
    for batch, h, w in SIZES:
        img1, img2 = frames(batch, h, w)
        flow = session.run(["flow"], {"img1": img1.numpy(), "img2": img2.numpy()})[0]
        assert flow.shape == (batch, 2, h, w)
        np.testing.assert_allclose(flow, reference(source, img1, img2), atol=1e-4)


@pytest.mark.parametrize("suffix", [".pt2", ".onnx"])
def test_o_with_a_program_suffix_writes_that_program_alone_from_one_trace(tmp_path, source, capsys, monkeypatch,
                                                                          suffix):
    """``-o OUT.pt2`` / ``-o OUT.onnx``: the exporter of that suffix writes OUT from the network's own trace, and no
    model file is written (the exporters themselves are checked above)."""
    from distillflow.tasks import export

    calls = []

    def record(kind):
        def write(network, dest, *, input_norm, size, batch, traced):
            calls.append((kind, Path(dest).name, traced))
            Path(dest).write_bytes(b"program")
            return str(dest)
        return write

    monkeypatch.setattr(export, "export_program", record("program"))
    monkeypatch.setattr(export, "export_onnx", record("onnx"))
    assert cli_main(["export", source, "-o", str(tmp_path / f"m{suffix}")]) == 0
    assert calls == [("program" if suffix == ".pt2" else "onnx", f"m{suffix}", None)]
    assert ("torch.export program" if suffix == ".pt2" else "ONNX graph") in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"m{suffix}"]


@pytest.mark.parametrize("name", ["model.pt2", "model.onnx"])
def test_an_exported_file_given_as_the_model_says_what_it_is_and_what_to_pass(tmp_path, name, capsys):
    exported = tmp_path / name
    exported.write_bytes(b"PK\x03\x04 exported bytes")
    with pytest.raises(CheckpointError, match="model.pt it was exported from") as err:
        distillflow.load_model(exported)
    assert "older checkpoint" not in str(err.value)
    img = tmp_path / "a.png"
    import cv2

    cv2.imwrite(str(img), np.zeros((64, 64, 3), np.uint8))
    assert cli_main(["infer", "--checkpoint", str(exported), str(img), str(img), "-o", str(tmp_path / "o.flo")]) == 2
    msg = capsys.readouterr().err
    loader = "torch.export.load" if name.endswith(".pt2") else "onnxruntime.InferenceSession"
    assert loader in msg and "model.pt" in msg and "older checkpoint" not in msg
    assert not (tmp_path / "o.flo").exists()


def test_export_refuses_program_flags_that_write_nothing(tmp_path, source, capsys):
    assert cli_main(["export", source, "-o", str(tmp_path / "m.pt"), "--batch", "2"]) == 2
    assert cli_main(["export", source, "-o", str(tmp_path / "m.pt2"), "--onnx", str(tmp_path / "m.onnx")]) == 2
    assert cli_main(["export", source, "-o", str(tmp_path / "m.txt")]) == 2
    err = capsys.readouterr().err
    assert "fix the input of an exported program" in err and "beside the model file" in err
    assert not list(tmp_path.iterdir())
