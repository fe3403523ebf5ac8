"""Model files to ship: a weights-only ``model.pt``, a ``torch.export`` program (``.pt2``) and an ONNX graph.

``model.pt`` (``format`` = ``"distillflow-model-1"``) is one ``torch.save`` dict that ``torch.load(weights_only=True)``
reads, with everything needed to use the weights and nothing needed to train on::

    {"format", "arch", "width", "input_norm", "alpha1", "alpha2", "distillflow_version", "torch_version",
     "source": {"path", "step", "stage", "config_hash"}, "sha256", "model": state_dict}

``sha256`` is :func:`weights_sha256` of ``model``: the file carries its own check, so it is loaded with no sidecar
(a copied file whose tensors changed is refused). Every stage writes one into its folder when it finishes
(``RUN/teachers/t<i>/model.pt``, ``RUN/student/model.pt``, ...); ``distillflow export`` writes one from any
checkpoint or run directory, and the ``.pt2`` program beside it on request.

The ``.pt2`` program and the ``.onnx`` graph map two B×3×H×W images in [0, 1] (RGB) to the B×2×H×W forward flow in
pixels; the input normalisation is inside. Both take any batch and any H, W that are multiples of the network's
``multiple`` (64) of at least twice that (128), unless exported for one fixed size (``size=``). Load them with
``torch.export.load(path).module()`` and ``onnxruntime.InferenceSession(path)`` (inputs ``img1``, ``img2``, output
``flow``). Under export the cost volume is the shift loop (models/correlation.py), which takes any size.
"""

from __future__ import annotations

import io
import os
import warnings

import torch
from torch.export import Dim

from .errors import ConfigError
from .infer import EXPORTED_FILES, read_model
from .io.modelfile import (
    DEFAULT_LEVELS,
    MODEL_FILE,
    MODEL_FORMAT,
    check_model_record,
    model_record,
    save_model_file,
    weights_sha256,
)
from .io.storage import locate
from .runtime import normalize_images

#: the model-file names this module has always offered (the format itself lives in tasks/io/modelfile.py)
__all__ = ["MODEL_FILE", "MODEL_FORMAT", "check_model_record", "model_record", "save_model_file", "weights_sha256",
           "export_checkpoint", "export_program", "export_onnx", "trace_forward_flow", "EXPORT_SUFFIXES", "ONNX_OPSET"]

#: exported files by suffix (what they are, and how to load one); tasks/infer.py refuses them as models
EXPORT_SUFFIXES = EXPORTED_FILES
#: ONNX opset of :func:`export_onnx` (grid_sample needs >= 16)
ONNX_OPSET = 18
#: the largest batch and side (in multiples of the network's ``multiple``) a dynamic program is exported for
MAX_BATCH, MAX_SIDE_MULTIPLES = 1024, 128


def export_checkpoint(source: str | os.PathLike, dest: str | os.PathLike, *, alpha1: float = 0.01,
                      alpha2: float = 0.5) -> str:
    """Write the weights-only model file of a checkpoint, stage folder or run directory (see
    :func:`distillflow.tasks.infer.load_model` for which model a folder names); returns its location."""
    state_dict, info = read_model(source)
    origin = {k: v for k, v in info["source"].items() if k != "file"}
    origin.setdefault("path", info["source"]["file"])  # a model.pt exported again keeps its checkpoint's path
    return save_model_file(dest, model_record(state_dict, arch=info["arch"], width=info["width"],
                                              input_norm=info["input_norm"], alpha1=alpha1, alpha2=alpha2,
                                              source=origin, levels=info.get("levels", DEFAULT_LEVELS)))


class _ForwardFlow(torch.nn.Module):
    """Two images in [0, 1] → the forward flow at full resolution (the network's input normalisation inside)."""

    def __init__(self, network: torch.nn.Module, input_norm: str):
        super().__init__()
        self.network, self.input_norm = network, input_norm

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
        return self.network(normalize_images(img1, self.input_norm), normalize_images(img2, self.input_norm))[0]


def trace_forward_flow(network: torch.nn.Module, *, input_norm: str, size: tuple[int, int] | None = None,
                       batch: int | None = None) -> torch.export.ExportedProgram:
    """``torch.export`` of the forward flow: dynamic batch unless ``batch``; dynamic H, W (multiples of the
    network's ``multiple``, at least two of them) unless ``size`` = (H, W)."""
    multiple = int(getattr(network, "multiple", 64))
    if size is not None and (min(size) < getattr(network, "min_size", 1)):
        raise ValueError(f"an exported program needs sides of at least {network.min_size} pixels, got "
                         f"{size[0]}×{size[1]}")
    if batch is not None and batch < 1:
        raise ValueError(f"an exported program needs a positive batch, got {batch}")
    example_size = size or (2 * multiple, 3 * multiple)
    example_batch = batch or 2  # 2, not 1: torch.export takes a size-1 example dimension for a constant
    shapes: dict[int, object] = {} if batch is not None else {0: Dim("batch", min=1, max=MAX_BATCH)}
    if size is None:
        # H = multiple·h: the program pads nothing, and the coarsest level (1/64) keeps >= 2 pixels a side
        shapes[2] = multiple * Dim("h", min=2, max=MAX_SIDE_MULTIPLES)
        shapes[3] = multiple * Dim("w", min=2, max=MAX_SIDE_MULTIPLES)
    module = _ForwardFlow(network.eval(), input_norm).eval()
    example = tuple(torch.rand(example_batch, 3, *example_size, device=next(network.parameters()).device)
                    for _ in range(2))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer notes on the network's Python-side shape checks
        return torch.export.export(module, example, dynamic_shapes={"img1": shapes, "img2": shapes})


def _write(dest: str | os.PathLike, data: bytes) -> str:
    """``data`` into ``dest`` (local or a URI), temp-file-then-rename; its location."""
    fs, location = locate(dest)
    fs.makedirs()
    return fs.write_bytes_atomic(location, data)


def export_program(network: torch.nn.Module, dest: str | os.PathLike, *, input_norm: str,
                   size: tuple[int, int] | None = None, batch: int | None = None,
                   traced: torch.export.ExportedProgram | None = None) -> str:
    """``torch.export`` the forward flow of ``network`` into ``dest`` (.pt2): any batch and any H, W that are
    multiples of ``network.multiple`` (>= 2 of them), or the fixed ``size`` = (H, W) / ``batch`` given. ``traced``:
    the program :func:`trace_forward_flow` made of the same network and arguments (not traced again)."""
    program = traced or trace_forward_flow(network, input_norm=input_norm, size=size, batch=batch)
    buf = io.BytesIO()
    torch.export.save(program, buf)
    return _write(dest, buf.getvalue())


def export_onnx(network: torch.nn.Module, dest: str | os.PathLike, *, input_norm: str,
                size: tuple[int, int] | None = None, batch: int | None = None, opset: int = ONNX_OPSET,
                traced: torch.export.ExportedProgram | None = None) -> str:
    """The forward flow of ``network`` as an ONNX graph in ``dest`` (inputs ``img1``, ``img2``: B×3×H×W in
    [0, 1]; output ``flow``), with the same dynamic axes as :func:`export_program`; opset >= 16 (grid_sample).
    ``traced``: as in :func:`export_program` (a program and a graph of one network share one trace)."""
    if opset < 16:
        raise ValueError(f"ONNX opset {opset} has no grid_sample (the warp); export with opset 16 or later")
    try:  # lazy: the ONNX exporter needs the optional `export` extra, nothing else here does
        import onnxscript  # noqa: F401
    except ImportError:
        raise ConfigError("ONNX export needs the onnx and onnxscript packages; install them with "
                          "`pip install 'distillflow[export]'` (onnxruntime too, to run the graph)") from None
    program = traced or trace_forward_flow(network, input_norm=input_norm, size=size, batch=batch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's notes on axis names and skipped torchvision ops
        onnx_program = torch.onnx.export(program, dynamo=True, opset_version=opset, input_names=["img1", "img2"],
                                         output_names=["flow"], optimize=False, verbose=False)
    return _write(dest, onnx_program.model_proto.SerializeToString())
