"""The ``distillflow`` command line (DESIGN §3): run | teachers | label | student | finetune | eval | infer | bench."""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys

from distillflow.tasks.errors import ConfigError, DataError, DistillFlowError

STAGES = ("teachers", "label", "student", "finetune")


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=("tiny", "demo", "paper", "paper-sintel"), help="configuration preset (default: demo)")
    p.add_argument("--config", metavar="FILE", help="YAML config file (overrides the preset)")
    p.add_argument("--run-dir", metavar="DIR", default=None,
                   help="run directory, local path or pyarrow.fs URI such as s3://bucket/run (default: runs/<preset>)")
    p.add_argument("--data", metavar="SPEC", action="append", default=None,
                   help="unlabelled training data, repeatable (default: the synthetic training split)")
    p.add_argument("--eval", metavar="SPEC", action="append", default=None,
                   help="benchmark to evaluate on, repeatable (default: the synthetic held-out split)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="config override, e.g. --set teacher.steps=200 (repeatable)")
    p.add_argument("--teachers", type=int, metavar="N", help="number of teachers (a larger N trains only the new ones)")
    p.add_argument("--allow-partial", action="store_true", help="label with the teachers finished so far")
    p.add_argument("--force", action="store_true", help="reuse a run directory made with another config; with "
                   "`label`, also rewrite valid shards of an older format in the current one")
    p.add_argument("--address", help="Ray address to join (default: start a local Ray; 'auto' under ray job submit)")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray (default from the config: 2)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (log lines only)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="distillflow",
        description="Self-supervised optical flow by distillation (DistillFlow) on Ray: teachers → pseudo-labels → "
                    "student → eval.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of user errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("run", help="the whole pipeline (resumable): teachers → labels → student → (finetune) → eval")
    _add_config_args(p)
    for stage, text in (("teachers", "stage 1: train the teacher ensemble"),
                        ("label", "pseudo-label the training data with the ensemble into Parquet shards"),
                        ("student", "stage 2: train the student on the shards"),
                        ("finetune", "optional supervised fine-tuning and semi-supervised distillation")):
        _add_config_args(sub.add_parser(stage, help=text))

    p = sub.add_parser("eval", help="evaluate a checkpoint or a classical baseline on a labelled dataset")
    p.add_argument("--dataset", required=True, metavar="SPEC", help="e.g. middlebury:ROOT, sintel:ROOT?pass=clean")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--checkpoint", metavar="PATH", help="a distillflow checkpoint (ckpt-*.pt)")
    g.add_argument("--method", choices=("zero", "dis", "farneback"), help="a classical baseline")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = sub.add_parser("infer", help="flow of one image pair with a checkpoint")
    p.add_argument("--checkpoint", required=True, metavar="PATH")
    p.add_argument("img1")
    p.add_argument("img2")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="OUT.flo, or OUT.png for KITTI 16-bit flow")
    p.add_argument("--vis", metavar="OUT.png", help="also write the flow as a colour-wheel picture")
    p.add_argument("--confidence", metavar="OUT.png", help="also write the fw-bw confidence mask (white = confident)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))

    p = sub.add_parser("export", help="a model file to ship: weights-only model.pt (and a torch.export program)")
    p.add_argument("source", metavar="SOURCE", help="a run directory (its final model), a stage folder or a ckpt-*.pt")
    p.add_argument("-o", "--output", required=True, metavar="OUT.pt", help="the weights-only model file to write")
    p.add_argument("--program", metavar="OUT.pt2", help="also write a torch.export program for one input size")
    p.add_argument("--size", metavar="HxW", help="the program's input size, e.g. 384x1280 (with --program)")
    p.add_argument("--batch", type=int, default=1, metavar="B", help="the program's batch size (default 1)")

    p = sub.add_parser("ablate", help="the paper's ablation in miniature (occlusion, smoothness, model and data "
                                      "distillation; census / SSIM / brightness), one run directory per row")
    _add_config_args(p)

    p = sub.add_parser("bench", help="performance benchmarks (ratios measured in one run)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke run of every benchmark)")
    p.add_argument("--gpu-smoke", action="store_true",
                   help="the GPU smoke checks instead (CPU/CUDA parity, steps and memory at 320×896, checkpoint "
                        "round trip, Ray placement, the tiny pipeline on the GPU); skipped without CUDA")
    return parser


def _cmd_eval(args: argparse.Namespace) -> int:
    from distillflow.tasks.datasets import check_dataset
    from distillflow.tasks.evaluate import evaluate, format_table, require_labelled

    # every pair checked from its headers (sizes, limits, GT files) before a frame is decoded or a model loaded
    dataset = require_labelled(check_dataset(args.dataset))
    if args.method is not None:
        from distillflow.tasks.baselines import classical_flow

        method = args.method
        predict = lambda s: classical_flow(method, s.img1, s.img2)  # noqa: E731
    else:
        from distillflow.tasks.infer import load_model

        method = f"checkpoint:{args.checkpoint}"
        predict = load_model(args.checkpoint, device=args.device)
    show = not (args.json or args.no_progress) and sys.stderr.isatty()
    result = evaluate(dataset, predict, method=method, progress=show,
                      warn=lambda m: print(f"warning: {m}", file=sys.stderr))
    if args.json:
        print(json.dumps(result))
    else:
        print(format_table(result))
    return 0


def _cmd_infer(args: argparse.Namespace) -> int:
    import numpy as np

    from distillflow.tasks.flow_io import image_size, read_image, write_flo, write_image, write_kitti_flow
    from distillflow.tasks.flow_vis import save_flow_png
    from distillflow.tasks.infer import load_model
    from distillflow.tasks.limits import check_frame_size
    from distillflow.tasks.preflight import FLOW_OUTPUTS, PICTURE_OUTPUTS, check_outputs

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
        save_flow_png(args.vis, out["flow"])
    if args.confidence:
        conf = (~out["occ"]).astype(np.float32)
        write_image(args.confidence, np.repeat(conf[..., None], 3, axis=2))
    h, w = out["flow"].shape[:2]
    print(f"wrote {args.output} ({w}×{h}), occluded {100 * out['occ'].mean():.1f} % of pixels")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from distillflow.tasks.export import export_checkpoint, export_program
    from distillflow.tasks.infer import load_model
    from distillflow.tasks.preflight import check_outputs

    local = {"-o": (args.output, (".pt",)), "--program": (args.program, (".pt2",))}
    check_outputs(inputs=[args.source], outputs={flag: v for flag, v in local.items() if v[0] and "://" not in v[0]})
    size = None
    if args.program is not None or args.size is not None:
        if args.program is None or args.size is None:
            raise ConfigError("--program and --size go together: the program is exported for one input size, e.g. "
                              "--program model.pt2 --size 384x1280")
        size = parse_size(args.size, flag="--size")
    written = export_checkpoint(args.source, args.output)
    model = load_model(written, device="cpu")  # the file just written, read back and checked like a user's
    print(f"wrote {written} ({model.info['arch']}, width {model.info['width']}, step "
          f"{model.info['source'].get('step')} of {model.info['source'].get('path') or args.source})")
    if size is not None:
        program = export_program(model.network, args.program, input_norm=model.input_norm, height=size[0],
                                 width=size[1], batch=args.batch)
        print(f"wrote {program} (torch.export for {args.batch}×3×{size[0]}×{size[1]} images in [0, 1])")
    return 0


def parse_size(text: str, *, flag: str) -> tuple[int, int]:
    """``HxW`` → (H, W), positive integers; ConfigError naming the flag otherwise."""
    parts = text.lower().replace("×", "x").split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise ConfigError(f"{flag} {text!r} is not a size; give height x width in pixels, e.g. 384x1280")
    return int(parts[0]), int(parts[1])


def _cmd_pipeline(args: argparse.Namespace) -> int:
    from distillflow.orchestrator import driver

    return driver.main(args)


def _cmd_bench(args: argparse.Namespace) -> int:
    from distillflow.orchestrator import bench

    return bench.main(args)


#: errors of a failed write that the CLI reports in one paragraph (no traceback)
WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES)


def _cause(exc: BaseException) -> BaseException:
    """The user's error itself: an error raised inside a Ray actor or task arrives wrapped in a RayTaskError whose
    text is the remote traceback; its ``cause`` is the original exception, whose message is the one to print."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) and isinstance(cause, (DistillFlowError, OSError)) else exc


def _cmd_ablate(args: argparse.Namespace) -> int:
    from distillflow.orchestrator import ablate

    return ablate.main(args)


COMMANDS = {"eval": _cmd_eval, "infer": _cmd_infer, "export": _cmd_export, "bench": _cmd_bench, "run": _cmd_pipeline,
            "ablate": _cmd_ablate,
            **{s: _cmd_pipeline for s in STAGES}}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; user errors print one paragraph and exit non-zero."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    args = build_parser().parse_args(argv)
    try:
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
