"""The ``distillflow`` command line (DESIGN §3): run | teachers | label | student | finetune | eval | infer | export |
ablate | bench | config. Each subcommand's help text lives in orchestrator/cli_help.py."""

from __future__ import annotations

import argparse
import errno
import json
import os
import re
import sys

from .. import __version__
from ..tasks.errors import ConfigError, DataError, DistillFlowError
from .cli_help import MAIN_EPILOG, add_command

STAGES = ("teachers", "label", "student", "finetune")
#: the commands that take the pipeline's config flags
PIPELINE = ("run", *STAGES, "ablate")

#: the config flags that not every command taking config flags uses → the commands that use them; every other one
#: refuses the flag by name (:func:`_check_flags`) instead of ignoring it. --preset, --config, --set, --data,
#: --address and --num-cpus work on all of them.
FLAG_USERS = {
    "--eval": ("run", "ablate", "config"),
    "--teachers": ("run", "teachers", "ablate", "config"),
    "--allow-partial": ("run", "label"),
    "--run-dir": PIPELINE,
    "--force": PIPELINE,
    "--no-progress": PIPELINE,
    "--dry-run": ("run", *STAGES),
    "--plan-for": ("run", *STAGES),
}
#: why a stage command refuses a flag (what the flag does where it is used, and what to do instead)
FLAG_REASONS = {
    "--eval": "it names the benchmarks the whole pipeline evaluates its models on, and one stage evaluates "
              "nothing; evaluate a stage's model with `distillflow eval --dataset SPEC --checkpoint RUN/<stage>`",
    "--teachers": "it sets how many teachers are trained; this command takes the teachers of the run directory's "
                  "config (--set teacher.count=N would use only the first N of them)",
    "--allow-partial": "it labels with the teachers finished so far; run `distillflow label --allow-partial "
                       "--run-dir RUN` first, then this command",
    "--dry-run": "it prints the capacity plan of one pipeline command; print each arm's with `distillflow run "
                 "--dry-run` and that arm's --set flags",
    "--plan-for": "it prints the capacity plan of one pipeline command; print each arm's with `distillflow run "
                  "--plan-for SHAPE` and that arm's --set flags",
}


#: what --device takes (whether that device is there is checked when the model loads)
DEVICE_HELP = "auto (CUDA when there is one), cpu, cuda or cuda:N (the N-th GPU)"
_DEVICE_NAME = re.compile(r"auto|cpu|cuda(:\d+)?")


def device_arg(text: str) -> str:
    """--device's value: auto, cpu, cuda or cuda:N, else argparse's error saying what it takes."""
    if not _DEVICE_NAME.fullmatch(text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a device; use {DEVICE_HELP}")
    return text


def configure_cli_logging() -> None:
    """The command's messages: the ``distillflow`` logger, INFO and warnings to stderr, each line with its time
    (stdout keeps only what a command prints as its result: tables, JSON)."""
    from .progress import configure_logging

    configure_logging()


class _Refused(argparse.Action):
    """A flag this command does not use: parsed, with its value, only to be refused by name (see _check_flags)."""

    def __call__(self, parser, namespace, values, option_string=None):
        namespace.refused_flags = [*getattr(namespace, "refused_flags", ()), self.option_strings[0]]


def _offer(p: argparse.ArgumentParser, command: str, flag: str, **kwargs) -> None:
    """Add ``flag`` where ``command`` uses it (FLAG_USERS), else a hidden flag that is refused, its value defaulted."""
    if command in FLAG_USERS[flag]:
        p.add_argument(flag, **kwargs)
        return
    takes_value = kwargs.get("action") != "store_true"
    p.add_argument(flag, nargs="?" if takes_value else 0, action=_Refused, default=argparse.SUPPRESS,
                   dest="refused_flags", help=argparse.SUPPRESS)
    p.set_defaults(**{flag[2:].replace("-", "_"): kwargs.get("default")})


def _add_config_args(p: argparse.ArgumentParser, command: str) -> None:
    """The config flags of ``command``: each offered where the command uses it and refused elsewhere (FLAG_USERS)."""
    p.set_defaults(refused_flags=())
    p.add_argument("--preset", choices=("tiny", "demo", "paper", "paper-sintel", "paper-sintel-train"),
                   help="configuration preset (default: demo" + (
                       "; on an existing run directory: that run's config)" if command in STAGES else ")"))
    p.add_argument("--config", metavar="FILE", help="YAML config file (overrides the preset)")
    _offer(p, command, "--run-dir", metavar="DIR", default=None,
           help="run directory, local path or pyarrow.fs URI such as s3://bucket/run (default: runs/<preset>)")
    p.add_argument("--data", metavar="SPEC", action="append", default=None,
                   help="unlabelled training data, repeatable (default: the synthetic training split)")
    _offer(p, command, "--eval", metavar="SPEC", action="append", default=None,
           help="benchmark to evaluate on, repeatable (default: the synthetic held-out split)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="config override, e.g. --set teacher.steps=200 (repeatable; every key and its doc: "
                        "distillflow config)")
    _offer(p, command, "--teachers", type=int, metavar="N", default=None,
           help="number of teachers (a larger N trains only the new ones)")
    _offer(p, command, "--allow-partial", action="store_true", default=False,
           help="label with the teachers finished so far")
    _offer(p, command, "--force", action="store_true", default=False,
           help="reuse a run directory made with another config" + (
               "; also rewrite valid shards of an older format in the current one" if command == "label" else ""))
    p.add_argument("--address", help="Ray address to join (default: start a local Ray; 'auto' under ray job submit)")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray (default from the config: all the machine's)")
    _offer(p, command, "--no-progress", action="store_true", default=False, help="no progress bars (log lines only)")
    _offer(p, command, "--dry-run", action="store_true", default=False,
           help="print the capacity plan (what each stage holds, what stays idle) on the cluster and exit; nothing "
                "is written, the run directory is not created")
    _offer(p, command, "--plan-for", metavar="SHAPE", default=None,
           help="the capacity plan for a declared cluster shape instead, e.g. 4x8 (4 nodes of 8 GPUs, 12 CPUs per "
                "GPU) or 1x8x96; implies --dry-run, checks the config but no data, starts no Ray")


def _and(words: list[str]) -> str:
    """``a``, ``a and b``, ``a, b and c``."""
    return " and ".join(words) if len(words) < 3 else ", ".join(words[:-1]) + " and " + words[-1]


def _check_flags(args: argparse.Namespace) -> None:
    """Refuse the flags the command was given but does not use (FLAG_USERS), naming the commands that use them."""
    refused = list(dict.fromkeys(getattr(args, "refused_flags", ())))
    if not refused:
        return
    sentences = []
    for flag in refused:
        users = _and([f"`distillflow {c}`" for c in FLAG_USERS[flag] if c != "config"])
        if args.command == "config":
            why = ("`distillflow config` only prints a config and uses no run directory (to see a run's config with "
                   "its docs, give its file: `distillflow config --config RUN/config.yaml`)")
        else:
            why = FLAG_REASONS[flag]
        sentences.append(f"`distillflow {args.command}` does not use {flag}, only {users} do: {why}.")
    raise ConfigError(f"{' '.join(sentences)} Drop {_and(refused)} from this command")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="distillflow",
        description="Self-supervised optical flow by distillation (DistillFlow) on Ray: teachers → pseudo-labels → "
                    "student → eval.", epilog=MAIN_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"distillflow {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of user errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    for command in ("run", *STAGES):
        _add_config_args(add_command(sub, command), command)

    p = add_command(sub, "eval")
    p.add_argument("--dataset", required=True, metavar="SPEC", help="e.g. middlebury:ROOT, sintel:ROOT?pass=clean")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--checkpoint", metavar="PATH", action="append",
                   help="the model: a run directory (its final model), a stage folder, a ckpt-*.pt or a model.pt; "
                        "repeated, each model's result and the mean ± std over them (e.g. several runs' students)")
    g.add_argument("--method", choices=("zero", "dis", "farneback"), help="a classical baseline")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--device", default="auto", type=device_arg, help=DEVICE_HELP)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--resize", metavar="HxW",
                   help="evaluate at this size: frames resized, the flow resized back to the native size with u·W/w, "
                        "v·H/h (the paper's 384x1280 KITTI, 448x1024 Sintel); default the native size")

    p = add_command(sub, "infer")
    p.add_argument("--checkpoint", required=True, metavar="PATH",
                   help="the model: a run directory (its final model), a stage folder, a ckpt-*.pt or a model.pt")
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="IMG1 IMG2 (one pair), or one folder of frames, a quoted glob ('frames/*.png') or a dataset "
                        "SPEC (frames:DIR, video:FILE, list:FILE, sintel:ROOT, ...)")
    p.add_argument("-o", "--output", required=True, metavar="OUT",
                   help="one pair: OUT.flo, or OUT.png for KITTI 16-bit flow; many pairs: a folder")
    p.add_argument("--vis", metavar="OUT.png", help="one pair: also write the flow as a colour-wheel picture")
    p.add_argument("--confidence", metavar="OUT.png",
                   help="one pair: also write the fw-bw confidence mask (white = confident)")
    p.add_argument("--format", default="flo", metavar="F[,F...]",
                   help="many pairs: what to write per pair, of flo (.flo), kitti (.kitti.png, 16-bit), png (colour "
                        ".png), confidence (.confidence.png); default flo")
    p.add_argument("--max-flow", type=float, default=None, metavar="PX",
                   help="the flow length (pixels) drawn in full colour, one scale for every picture (default: "
                        "each picture's own largest flow)")
    p.add_argument("--batch-size", type=int, default=8, metavar="N", help="pairs per network run (default 8)")
    p.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"),
                   help="auto: bf16 autocast on CUDA, float32 on the CPU")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--device", default="auto", type=device_arg, help=DEVICE_HELP)

    p = add_command(sub, "export")
    p.add_argument("source", metavar="SOURCE", help="a run directory (its final model), a stage folder or a ckpt-*.pt")
    p.add_argument("-o", "--output", required=True, metavar="OUT",
                   help="OUT.pt: the weights-only model file; OUT.pt2: a torch.export program; OUT.onnx: an ONNX "
                        "graph (the programs take any batch and H, W multiples of 64 of at least 128)")
    p.add_argument("--program", metavar="OUT.pt2", help="also write a torch.export program beside the model file")
    p.add_argument("--onnx", metavar="OUT.onnx", help="also write an ONNX graph beside the model file")
    p.add_argument("--size", metavar="HxW", help="export the programs for this one input size (default: any size "
                                                 "that is a multiple of 64, at least 128)")
    p.add_argument("--batch", type=int, default=None, metavar="B",
                   help="export the programs for this one batch size (default: any batch)")

    p = add_command(sub, "submit")
    p.add_argument("--checkpoint", required=True, metavar="PATH",
                   help="the model: a run directory (its final model), a stage folder, a ckpt-*.pt or a model.pt")
    p.add_argument("--dataset", required=True, metavar="SPEC",
                   help="kitti2012:ROOT, kitti2015:ROOT or sintel:ROOT[?pass=clean|final] (the test set is read)")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="the folder to write the submission into")
    p.add_argument("--batch-size", type=int, default=4, metavar="N", help="pairs per network run (default 4)")
    p.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"),
                   help="auto: bf16 autocast on CUDA, float32 on the CPU")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--device", default="auto", type=device_arg, help=DEVICE_HELP)

    _add_config_args(add_command(sub, "ablate"), "ablate")

    p = add_command(sub, "bench")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke run of every benchmark)")
    p.add_argument("--gpu-smoke", action="store_true",
                   help="the GPU smoke checks instead (CPU/CUDA parity, steps and memory at 320×896, checkpoint "
                        "round trip, Ray placement, the tiny pipeline on the GPU); skipped without CUDA")

    _add_show_config_args(add_command(sub, "config"))
    return parser


def _add_show_config_args(p: argparse.ArgumentParser) -> None:
    """``distillflow config``: the flags that resolve a config, as ``run`` takes them, and --markdown; the flags of
    a run directory are refused (FLAG_USERS)."""
    p.set_defaults(refused_flags=())
    p.add_argument("--preset", choices=("tiny", "demo", "paper", "paper-sintel", "paper-sintel-train"),
                   help="configuration preset (default: demo, or the --config file's preset)")
    p.add_argument("--config", metavar="FILE", help="YAML config file (overrides the preset)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="config override, e.g. --set teacher.steps=200 (repeatable)")
    p.add_argument("--data", metavar="SPEC", action="append", default=None, help="as `distillflow run --data`")
    p.add_argument("--eval", metavar="SPEC", action="append", default=None, help="as `distillflow run --eval`")
    p.add_argument("--teachers", type=int, metavar="N", help="as `distillflow run --teachers`")
    p.add_argument("--address", help="as `distillflow run --address`")
    p.add_argument("--num-cpus", type=int, help="as `distillflow run --num-cpus`")
    _offer(p, "config", "--run-dir", metavar="DIR", default=None)
    for flag in ("--allow-partial", "--force", "--no-progress"):
        _offer(p, "config", flag, action="store_true", default=False)
    p.add_argument("--markdown", action="store_true",
                   help="print the reference of every key (docs/config.md) instead of a config")


def _cmd_eval(args: argparse.Namespace) -> int:
    from ..tasks.data.datasets import check_dataset
    from ..tasks.evaluation.evaluate import evaluate, format_table, require_labelled

    size = parse_size(args.resize, flag="--resize") if args.resize else None
    # every pair checked from its headers (sizes, limits, GT files) before a frame is decoded or a model loaded
    dataset = require_labelled(check_dataset(args.dataset))
    if args.checkpoint is not None and len(args.checkpoint) > 1:
        return _eval_checkpoints(args, dataset, size)
    if args.method is not None:
        from ..tasks.evaluation.baselines import classical_flow

        method = args.method
        predict = lambda s: classical_flow(method, s.img1, s.img2)  # noqa: E731
    else:
        from ..tasks.infer import load_model

        method = f"checkpoint:{args.checkpoint[0]}"
        predict = load_model(args.checkpoint[0], device=args.device)
    show = not (args.json or args.no_progress) and sys.stderr.isatty()
    if size is not None:
        from ..tasks.evaluation.resize import resized_predictor

        predict = resized_predictor(predict, size)
    result = evaluate(dataset, predict, method=method, progress=show,
                      warn=lambda m: print(f"warning: {m}", file=sys.stderr))
    if size is not None:
        result["size"] = list(size)  # what the frames were resized to (the metrics are at the native size)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_table(result))
    return 0


def _eval_checkpoints(args: argparse.Namespace, dataset, size: tuple[int, int] | None) -> int:
    """``eval`` of several ``--checkpoint``: every model in one pass over the dataset, each one's result, and the
    mean ± std over them per metric (JSON: {"dataset", "checkpoints", "models", "mean", "std", "results"})."""
    from ..tasks.evaluation.evaluate import evaluate_many, format_spread, format_table, spread
    from ..tasks.evaluation.resize import resized_predictor
    from ..tasks.infer import load_model

    paths = list(dict.fromkeys(args.checkpoint))
    predicts = {p: resized_predictor(load_model(p, device=args.device), size) for p in paths}
    show = not (args.json or args.no_progress) and sys.stderr.isatty()
    results = evaluate_many(dataset, predicts, methods={p: f"checkpoint:{p}" for p in paths}, progress=show,
                            warns={p: (lambda m, p=p: print(f"warning: {p}: {m}", file=sys.stderr)) for p in paths})
    for result in results.values():
        result.pop("wall_s", None)
    summary = spread(list(results.values()))
    out = {"dataset": args.dataset, "checkpoints": paths, "models": summary["models"], "mean": summary["mean"],
           "std": summary["std"], "results": [results[p] for p in paths]}
    if size is not None:
        out["size"] = list(size)
    if args.json:
        print(json.dumps(out))
    else:
        print("\n\n".join([*(format_table(results[p]) for p in paths),
                            format_spread(summary, title=f"{len(paths)} checkpoints on {args.dataset}")]))
    return 0


def _cmd_infer(args: argparse.Namespace) -> int:
    import numpy as np

    from ..tasks.evaluation.flow_vis import save_flow_png
    from ..tasks.infer import load_model
    from ..tasks.infer_files import names_one_pair
    from ..tasks.io.flow_io import image_size, read_image, write_flo, write_image, write_kitti_flow
    from ..tasks.io.limits import check_frame_size
    from ..tasks.preflight import FLOW_OUTPUTS, PICTURE_OUTPUTS, check_outputs

    if not names_one_pair(args.inputs):
        return _infer_many(args)
    args.img1, args.img2 = args.inputs
    check_outputs(inputs=[args.img1, args.img2, args.checkpoint],
                  outputs={"-o": (args.output, tuple(FLOW_OUTPUTS)), "--vis": (args.vis, PICTURE_OUTPUTS),
                           "--confidence": (args.confidence, PICTURE_OUTPUTS)})
    def same_size(size1: tuple, size2: tuple) -> None:
        if tuple(size1[:2]) != tuple(size2[:2]):
            raise DataError(f"{args.img1} is {size1[1]}×{size1[0]} but {args.img2} is {size2[1]}×{size2[0]}; both "
                            f"frames of a pair must have the same size")

    size = image_size(args.img1)
    same_size(size, image_size(args.img2))  # from the headers: nothing decoded yet
    check_frame_size(args.img1, *size)
    predictor = load_model(args.checkpoint, device=args.device)
    img1, img2 = read_image(args.img1), read_image(args.img2)
    same_size(img1.shape, img2.shape)  # a header that lied about the size
    out = predictor.predict_both(img1, img2)
    if args.output.lower().endswith(".png"):
        write_kitti_flow(args.output, out["flow"])
    else:
        write_flo(args.output, out["flow"])
    if args.vis:
        save_flow_png(args.vis, out["flow"], max_flow=args.max_flow)
    if args.confidence:
        conf = (~out["occ"]).astype(np.float32)
        write_image(args.confidence, np.repeat(conf[..., None], 3, axis=2))
    h, w = out["flow"].shape[:2]
    print(f"wrote {args.output} ({w}×{h}), occluded {100 * out['occ'].mean():.1f} % of pixels")
    return 0


def _infer_many(args: argparse.Namespace) -> int:
    """``distillflow infer`` on a folder, a glob or a SPEC: every pair into the folder -o, --format per pair."""
    from ..tasks.infer import load_model
    from ..tasks.infer_files import infer_folder, input_pairs, parse_formats

    if args.vis or args.confidence:
        raise ConfigError("--vis and --confidence name one pair's pictures; for many pairs use --format png,"
                          "confidence (one file per pair in the -o folder)")
    formats = parse_formats(args.format)
    dataset = input_pairs(args.inputs)
    model = load_model(args.checkpoint, device=args.device)
    show = False if args.no_progress else None
    summary = infer_folder(model, dataset, args.output, formats=formats, batch_size=args.batch_size,
                           precision=args.precision, max_flow=args.max_flow, progress=show,
                           log=lambda m: print(m, file=sys.stderr))
    print(f"wrote {summary['files']} files for {summary['pairs']} pairs ({', '.join(formats)}) to {args.output} in "
          f"{summary['seconds']:.1f} s ({summary['pairs_per_s']} pairs/s)")
    return 0


def _cmd_submit(args: argparse.Namespace) -> int:
    """``distillflow submit``: a benchmark's test-set flows in its official layout."""
    from ..tasks.infer import load_model
    from ..tasks.infer_files import submission_pairs, write_submission

    submission_pairs(args.dataset)  # the layout checked before the model is loaded
    model = load_model(args.checkpoint, device=args.device)
    summary = write_submission(model, args.dataset, args.output, batch_size=args.batch_size,
                               precision=args.precision, progress=False if args.no_progress else None,
                               log=lambda m: print(m, file=sys.stderr))
    print(f"wrote the {summary['benchmark']} submission: {summary['files']} files for {summary['pairs']} pairs in "
          f"{args.output} ({summary['seconds']:.1f} s)")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from ..tasks.export import export_checkpoint, export_onnx, export_program, trace_forward_flow
    from ..tasks.infer import load_model
    from ..tasks.preflight import check_outputs

    kinds = {".pt": "model", ".pt2": "program", ".onnx": "onnx"}
    suffix = os.path.splitext(args.output)[1].lower()
    targets = {"model": args.output if suffix == ".pt" else None,
               "program": args.program or (args.output if suffix == ".pt2" else None),
               "onnx": args.onnx or (args.output if suffix == ".onnx" else None)}
    local = {"-o": (args.output, tuple(kinds)), "--program": (args.program, (".pt2",)),
             "--onnx": (args.onnx, (".onnx",))}
    check_outputs(inputs=[args.source], outputs={flag: v for flag, v in local.items() if v[0] and "://" not in v[0]})
    if suffix != ".pt" and (args.program or args.onnx):
        raise ConfigError(f"--program and --onnx write beside the model file of -o OUT.pt; with -o {args.output} "
                          f"give -o model.pt, or drop them")
    size = parse_size(args.size, flag="--size") if args.size is not None else None
    if targets["program"] is None and targets["onnx"] is None and (size is not None or args.batch is not None):
        raise ConfigError("--size and --batch fix the input of an exported program (--program and --size go together); give -o OUT.pt2 / OUT.onnx, or "
                          "--program OUT.pt2 / --onnx OUT.onnx, e.g. --program model.pt2 --size 384x1280")
    if size is not None or args.batch is not None:  # checked on the source's network before anything is written
        min_side = getattr(load_model(args.source, device="cpu").network, "min_size", 1)
        if (size is not None and min(size) < min_side) or (args.batch is not None and args.batch < 1):
            raise ConfigError(f"--size {args.size} --batch {args.batch}: this network takes sides of at least "
                              f"{min_side} pixels and a batch of at least 1; export the program for a larger size")
    if targets["model"] is not None:
        written = export_checkpoint(args.source, args.output)
        model = load_model(written, device="cpu")  # the file just written, read back and checked like a user's
        print(f"wrote {written} ({model.info['arch']}, width {model.info['width']}, step "
              f"{model.info['source'].get('step')} of {model.info['source'].get('path') or args.source})")
    else:
        model = load_model(args.source, device="cpu")
    shape = (f"{args.batch or 'B'}×3×{size[0]}×{size[1]}" if size else
             f"{args.batch or 'B'}×3×H×W (H, W multiples of {getattr(model.network, 'multiple', 64)}, >= 128)")
    # one torch.export trace serves both the program and the ONNX graph (tracing is most of an export's time)
    traced = (trace_forward_flow(model.network, input_norm=model.input_norm, size=size, batch=args.batch)
              if targets["program"] is not None and targets["onnx"] is not None else None)
    for kind, export in (("program", export_program), ("onnx", export_onnx)):
        if targets[kind] is not None:
            out = export(model.network, targets[kind], input_norm=model.input_norm, size=size, batch=args.batch,
                         traced=traced)
            what = "torch.export program" if kind == "program" else "ONNX graph"
            print(f"wrote {out} ({what} for {shape} images in [0, 1] → B×2×H×W flow)")
    return 0


def parse_size(text: str, *, flag: str) -> tuple[int, int]:
    """``HxW`` → (H, W), positive integers; ConfigError naming the flag otherwise."""
    parts = text.lower().replace("×", "x").split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise ConfigError(f"{flag} {text!r} is not a size; give height x width in pixels, e.g. 384x1280")
    return int(parts[0]), int(parts[1])


def _cmd_pipeline(args: argparse.Namespace) -> int:
    from . import driver

    return driver.main(args)


def _cmd_bench(args: argparse.Namespace) -> int:
    from . import bench

    return bench.main(args)


#: errors of a failed write that the CLI reports in one paragraph (no traceback)
WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES)


def _cause(exc: BaseException) -> BaseException:
    """The user's error itself: an error raised inside a Ray actor or task arrives wrapped in a RayTaskError whose
    text is the remote traceback; its ``cause`` is the original exception, whose message is the one to print."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) and isinstance(cause, (DistillFlowError, OSError)) else exc


def _cmd_ablate(args: argparse.Namespace) -> int:
    from . import ablate

    return ablate.main(args)


def _cmd_config(args: argparse.Namespace) -> int:
    """Print the resolved config as commented YAML, or with --markdown the key reference; write nothing."""
    from ..tasks import config_docs

    if args.markdown:
        given = [flag for flag, value in (("--preset", args.preset), ("--config", args.config),
                                          ("--set", args.overrides), ("--data", args.data), ("--eval", args.eval),
                                          ("--teachers", args.teachers), ("--address", args.address),
                                          ("--num-cpus", args.num_cpus)) if value not in (None, [])]
        if given:
            raise ConfigError(f"--markdown prints the reference of every preset's defaults, so it takes no "
                              f"{_and(given)}; drop {'it' if len(given) == 1 else 'them'}, or drop --markdown to "
                              f"print the config {'it makes' if len(given) == 1 else 'they make'}")
        sys.stdout.write(config_docs.markdown_reference())
        return 0
    from .settings import resolve_command

    # the one resolve step of `distillflow run`: the frames' headers where they can be read here, else the crops
    # are said to be decided at run time
    resolution = resolve_command(args)
    cfg = resolution.config
    header = (f"distillflow config (preset {cfg.preset}): every key with its doc; docs/config.md has the reference. "
              f"Pass this file to --config to use it. Which value came from which rule, as `distillflow run` says:")
    # a value decided at run time is left out (commented), so that this file passed to --config leaves it to its rule
    later = [d.key for d in resolution.decisions if d.value is None]
    sys.stdout.write(config_docs.commented_yaml(cfg, header=header, later=later,
                                                notes=[f"resolved: {line}" for line in resolution.plan()]))
    return 0


COMMANDS = {"eval": _cmd_eval, "infer": _cmd_infer, "submit": _cmd_submit, "export": _cmd_export, "bench": _cmd_bench,
            "run": _cmd_pipeline,
            "ablate": _cmd_ablate, "config": _cmd_config,
            **{s: _cmd_pipeline for s in STAGES}}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; user errors print one paragraph and exit non-zero."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    args = build_parser().parse_args(argv)
    configure_cli_logging()
    try:
        _check_flags(args)
        return COMMANDS[args.command](args)
    except DistillFlowError as exc:
        if args.debug:
            raise
        print(f"distillflow {args.command}: error: {_cause(exc)}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:
        cause = _cause(exc)
        if args.debug or getattr(cause, "errno", None) not in WRITE_ERRNOS:
            raise
        # disk full / read-only / no permission while writing: every write is atomic, so nothing half-written is
        # left under a final name and the same command continues from the last complete checkpoint or shard
        # a failed write() names no file: name what the command writes (infer's output, the run directory)
        target = getattr(cause, "filename", None) or getattr(args, "output", None) or getattr(args, "run_dir", None)
        where = f" {target}" if target else ""
        print(f"distillflow {args.command}: error: cannot write{where}: {cause.strerror or cause}. Free space (or "
              f"fix the permissions) and run the same command again; it continues from the last complete "
              f"checkpoint or shard", file=sys.stderr)
        return DistillFlowError.exit_code
    except KeyboardInterrupt:
        print(f"distillflow {args.command}: interrupted; run the same command again to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
