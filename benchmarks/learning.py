"""learning: how much a network learns per CPU-minute, as EPE on the held-out synthetic split against wall time.

Two modes train one network of the demo preset in its own process per seed (the seeds in parallel, ``--threads``
torch threads each, as the teacher stage runs its teachers), validating every ``--eval-every`` steps on the demo's
evaluation split; validation time is taken out of the wall time:

- ``teacher``: the self-supervised teacher of stage 1 (census, fw-bw occlusion after the warm-up, smoothness),
  ``tasks.training.stages.train_teacher`` as the pipeline calls it;
- ``supervised``: the same network trained on the *exact* flow of every pixel (occluded ones included) with the
  robust loss ψ of the student and fine-tuning (``SupervisedObjective``): the bound of what any label can teach in
  that budget. Its stage is the config's ``finetune`` section, set by default to the student's budget as the
  6-level demo had it (1000 steps, batch 4, 56×80 crops, lr 5e-4: the minutes in which the 4-level network trains
  about 1500); ``--set finetune.KEY=VALUE`` changes it.

``--set`` takes the config overrides of ``distillflow run`` (one change per row of a table). Output: one JSON per
call with each seed's curve (step, train_s, epe_all / noc / occ) and the mean and spread over seeds at the end.

    python -m distillflow.benchmarks.learning teacher --name levels4 --set model.levels=4 --out runs/learning
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from ..tasks.config import load_config
from ..tasks.io.storage import RunFS
from ..tasks.training.curves import read_metrics
from ..tasks.training.stages import train_finetune, train_teacher

#: the student's budget, the default stage of the supervised bound
SUPERVISED_DEFAULTS = ("finetune.steps=1000", "finetune.batch_size=4", "finetune.crop=[56, 80]",
                       "finetune.optim.lr=0.0005", "finetune.ckpt_every=1000")
#: the held-out split every curve is measured on (the demo's eval_data)
VAL_SPEC = "synthetic?split=test&n=40&size=64x96"
METRICS = ("epe_all", "epe_noc", "epe_occ")


def config_of(mode: str, seed: int, overrides: list[str], eval_every: int):
    """The demo preset with the mode's defaults, ``overrides`` and validation every ``eval_every`` steps."""
    base = list(SUPERVISED_DEFAULTS) if mode == "supervised" else ["teacher.ckpt_every=100000"]
    sets = base + list(overrides) + [f"seed={seed}", f"logging.eval_every={eval_every}", f"logging.val_data={VAL_SPEC}",
                                     "device=cpu"]
    cfg = load_config(preset="demo", overrides=sets)
    if mode == "supervised":  # the bound learns from the exact flow of the teachers' own training pairs
        cfg = load_config(preset="demo", overrides=sets + ["finetune.data=" + json.dumps(cfg.train_data)])
    return cfg


def train_one(mode: str, seed: int, overrides: list[str], *, eval_every: int, threads: int, out_dir: Path) -> dict:
    """Train one network in this process; its curve from the stage's metrics.jsonl."""
    torch.set_num_threads(threads)
    cfg = config_of(mode, seed, overrides, eval_every)
    t0 = time.time()
    if mode == "teacher":
        result = train_teacher(cfg, 0, out_dir)
    else:  # fine-tuning on the training data's exact flow, from the seeded random init
        result = train_finetune(cfg, None, out_dir)
    lines = read_metrics(RunFS.open(str(out_dir)))
    curve, spent_val = [], 0.0
    for line in lines:
        if line.get("val_epe_all") is None:
            continue
        curve.append({"step": line["step"], "train_s": round(line["time"] - t0 - spent_val, 2),
                      **{m: line.get(f"val_{m}") for m in METRICS}})
        spent_val += line.get("val_s") or 0.0
    return {"seed": seed, "steps": result.step, "skipped_steps": result.skipped_steps, "wall_s": round(time.time() - t0, 1),
            "train_s": curve[-1]["train_s"] if curve else None, "curve": curve}


def summary(runs: list[dict]) -> dict:
    """Mean and spread over seeds of the final EPEs and the training time."""
    out = {}
    for m in METRICS + ("train_s",):
        vals = [r["curve"][-1][m] if m != "train_s" else r["train_s"] for r in runs if r["curve"]]
        vals = [v for v in vals if v is not None]
        if vals:
            out[m] = {"mean": round(statistics.fmean(vals), 4),
                      "std": round(statistics.stdev(vals), 4) if len(vals) > 1 else 0.0, "values": vals}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m distillflow.benchmarks.learning", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=("teacher", "supervised"))
    parser.add_argument("--name", default="base", help="the row's name (its JSON is OUT/MODE-NAME.json)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--eval-every", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each seed's process")
    parser.add_argument("--out", default="runs/learning")
    parser.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)  # worker: this seed only
    parser.add_argument("--dir", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one is not None:
        run = train_one(args.mode, args.one, args.overrides, eval_every=args.eval_every, threads=args.threads,
                        out_dir=Path(args.dir))
        print(json.dumps(run))
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f"learning-{args.mode}-{args.name}-", dir=out))
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    procs = []
    for seed in args.seeds:
        cmd = [sys.executable, "-m", "distillflow.benchmarks.learning", args.mode, "--one", str(seed),
               "--dir", str(work / f"s{seed}"), "--eval-every", str(args.eval_every), "--threads", str(args.threads)]
        cmd += [a for o in args.overrides for a in ("--set", o)]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env))
    runs = []
    for seed, proc in zip(args.seeds, procs):
        stdout, _ = proc.communicate()
        if proc.returncode != 0:
            print(f"learning: seed {seed} failed (exit {proc.returncode}); its stage folder: {work / f's{seed}'}",
                  file=sys.stderr)
            return 1
        runs.append(json.loads(stdout.strip().splitlines()[-1]))
    report = {"mode": args.mode, "name": args.name, "overrides": args.overrides, "threads": args.threads,
              "parallel_seeds": len(args.seeds), "runs": runs, "final": summary(runs)}
    dest = out / f"{args.mode}-{args.name}.json"
    tmp = dest.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=1))
    tmp.replace(dest)
    f = report["final"]
    cells = " | ".join(f"{f[m]['mean']:.3f} ± {f[m]['std']:.3f}" if m in f else "–" for m in METRICS)
    print(f"| {args.mode} | {args.name} | {' '.join(args.overrides) or '(demo)'} | "
          f"{runs[0]['steps']} | {f['train_s']['mean']:.0f} | {cells} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
