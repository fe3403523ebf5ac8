"""occlusion_check: how the paper's fw-bw check (α1 = 0.01, α2 = 0.5 px²) reads flows of a given accuracy, against a
labelled split's ground-truth occlusion: on the exact forward and backward flows, on the exact flows with Gaussian
errors of σ px per component, and on trained models (a run directory, a stage folder or a checkpoint). For
docs/results.md's "The fw-bw check at the teachers' accuracy"; not part of ``distillflow bench``.

    python -m distillflow.benchmarks.occlusion_check --models runs/demo/teachers/t0 runs/demo/student
    python -m distillflow.benchmarks.occlusion_check --dataset 'synthetic?split=test&n=40&size=64x96' --sigmas 0.5 1

Every row: the mean EPE of the forward flow the check read, the share of pixels it calls occluded (both directions;
a sample point outside the frame counts as occluded, as in training), the ground truth's occluded share, the
check's occlusion F1 against it (tasks/evaluation/metrics.occlusion_f1), the F1 a random mask of the same share
would get (:func:`chance_f1`) and the share of samples whose forward map calls more than half the frame occluded:
those the teachers' collapse guard (teacher.max_occluded = 0.5) drops.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Callable, Sequence

import numpy as np
import torch

from ..tasks.data.datasets import open_dataset
from ..tasks.data.sample import FlowSample
from ..tasks.evaluation.metrics import occlusion_f1
from ..tasks.infer import load_model
from ..tasks.method.losses import MAX_OCCLUDED, dropped_masks
from ..tasks.method.occlusion import ALPHA1, ALPHA2, fb_occlusion

DATASET = "synthetic?split=test&n=40&size=64x96"
SIGMAS = (0.25, 0.5, 1.0, 2.0)

#: a sample → its forward and backward flow (H×W×2 each)
Flows = Callable[[FlowSample], tuple[np.ndarray, np.ndarray]]


def _chw(flow: np.ndarray) -> torch.Tensor:
    """H×W×2 → 1×2×H×W float32 tensor."""
    return torch.from_numpy(np.ascontiguousarray(flow.transpose(2, 0, 1), dtype=np.float32))[None]


def check_row(name: str, flows: Flows, samples: Sequence[FlowSample]) -> dict:
    """The fw-bw check of ``flows`` on ``samples`` (each with flow, flow_bw and occ), one table row."""
    epe, share, gt_share, f1, chance, dropped = [], [], [], [], [], []
    for sample in samples:
        if sample.flow is None or sample.occ is None:
            raise ValueError(f"sample {sample.sample_id} of the dataset has no flow or occlusion ground truth; "
                             f"give a split that has both (e.g. {DATASET})")
        fw, bw = flows(sample)
        occ_fw, occ_bw = fb_occlusion(_chw(fw), _chw(bw), alpha1=ALPHA1, alpha2=ALPHA2)
        occ = occ_fw[0, 0].numpy() > 0.5
        epe.append(float(np.linalg.norm(fw - sample.flow, axis=2).mean()))
        share.append(0.5 * float(occ_fw.mean() + occ_bw.mean()))
        gt_share.append(float(np.mean(sample.occ)))
        f1.append(occlusion_f1(occ, sample.occ, valid=sample.valid))
        chance.append(chance_f1(float(occ.mean()), float(np.mean(sample.occ))))
        dropped.append(float(dropped_masks(occ_fw, MAX_OCCLUDED)[0]))
    return {"flows": name, "epe": float(np.mean(epe)), "occluded": float(np.mean(share)),
            "gt_occluded": float(np.mean(gt_share)), "occ_f1": float(np.mean([v for v in f1 if v is not None])),
            "chance_f1": float(np.mean(chance)), "dropped_by_guard": float(np.mean(dropped))}


def chance_f1(predicted: float, occluded: float) -> float:
    """The expected F1 of a mask of share ``predicted`` drawn independently of a ground truth of share
    ``occluded``: precision ``occluded``, recall ``predicted``, so F1 = 2·p·g / (p + g)."""
    return 2.0 * predicted * occluded / (predicted + occluded) if predicted + occluded > 0 else 1.0


def exact(sample: FlowSample) -> tuple[np.ndarray, np.ndarray]:
    """The ground truth's forward and backward flows."""
    if sample.flow_bw is None:
        raise ValueError(f"sample {sample.sample_id} has no backward ground-truth flow; the synthetic scenes have it")
    return sample.flow, sample.flow_bw


def with_errors(sigma: float, *, seed: int = 0) -> Flows:
    """The exact flows plus independent Gaussian errors of ``sigma`` px per component and pixel (seeded)."""
    rng = np.random.default_rng(seed)

    def flows(sample: FlowSample) -> tuple[np.ndarray, np.ndarray]:
        fw, bw = exact(sample)
        return (fw + rng.normal(0.0, sigma, fw.shape).astype(np.float32),
                bw + rng.normal(0.0, sigma, bw.shape).astype(np.float32))
    return flows


def of_model(source: str) -> Flows:
    """A trained model's forward and backward flows (tasks/infer.load_model), on the CPU."""
    model = load_model(source, device="cpu")

    def flows(sample: FlowSample) -> tuple[np.ndarray, np.ndarray]:
        out = model(sample)
        return out["flow"], out["flow_bw"]
    return flows


def measure(*, dataset: str = DATASET, sigmas: Sequence[float] = SIGMAS, models: Sequence[str] = ()) -> dict:
    """The rows: exact flows, exact + σ for each sigma, then each model."""
    data = open_dataset(dataset)
    samples = [data[i] for i in range(len(data))]
    rows = [check_row("exact", exact, samples)]
    rows += [check_row(f"exact + N(0, {s:g} px)", with_errors(s), samples) for s in sigmas]
    rows += [check_row(m, of_model(m), samples) for m in models]
    return {"dataset": dataset, "samples": len(samples), "alpha1": ALPHA1, "alpha2": ALPHA2, "rows": rows}


def markdown(report: dict) -> str:
    """The rows as a Markdown table."""
    out = ["| flows | EPE fw | occluded (check) | occluded (GT) | occ F1 | F1 of a random mask that size | samples "
           "dropped by the guard |", "| --- | --- | --- | --- | --- | --- | --- |"]
    out += [f"| {r['flows']} | {r['epe']:.3f} | {100 * r['occluded']:.1f} % | {100 * r['gt_occluded']:.1f} % | "
            f"{r['occ_f1']:.3f} | {r['chance_f1']:.3f} | {100 * r['dropped_by_guard']:.0f} % |" for r in report["rows"]]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m distillflow.benchmarks.occlusion_check", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default=DATASET, help=f"a split with flow, backward flow and occlusion GT "
                                                           f"(default {DATASET})")
    parser.add_argument("--sigmas", type=float, nargs="*", default=list(SIGMAS),
                        help="errors (px per component) added to the exact flows (default 0.25 0.5 1 2)")
    parser.add_argument("--models", nargs="*", default=[], help="run directories, stage folders or checkpoints")
    parser.add_argument("--markdown", action="store_true", help="print the table instead of JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        report = measure(dataset=args.dataset, sigmas=args.sigmas, models=args.models)
    except ValueError as err:
        parser.error(str(err))
    sys.stdout.write((markdown(report) if args.markdown else json.dumps(report, indent=2)) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
