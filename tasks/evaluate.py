"""Evaluation: run a predictor over a labelled dataset, per-sequence and mean metrics, and a text table."""

from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np

from tasks.baselines import METHODS, classical_flow
from tasks.errors import ConfigError, DataError
from tasks.metrics import (disparity_metrics, disparity_outlier_counts, flow_metrics, flow_outlier_counts,
                           mean_metrics, occlusion_f1, pooled_percent)
from tasks.sample import FlowDataset, FlowSample

#: per-sequence columns of the result, in table order ("d1_all" is added for stereo datasets)
COLUMNS = ("epe_all", "epe_noc", "epe_occ", "fl_all", "occ_f1")


def _split_prediction(pred: Any, sample: FlowSample) -> tuple[np.ndarray, np.ndarray | None]:
    """``(flow H×W×2, occ H×W bool or None)`` from what ``predict`` returned; ValueError naming bad shapes."""
    occ = None
    if isinstance(pred, Mapping):
        if "flow" not in pred:
            raise ValueError(f"predict() returned a dict without 'flow' (keys: {sorted(pred)})")
        flow, occ = pred["flow"], pred.get("occ")
    else:
        flow = pred
    flow = np.asarray(flow, dtype=np.float32)
    expected = (sample.height, sample.width, 2)
    if flow.shape != expected:
        raise ValueError(f"predicted flow for {sample.sample_id} must have shape {expected}, got {flow.shape}")
    if occ is not None:
        occ = np.asarray(occ)
        if occ.shape == expected[:2] + (1,):
            occ = occ[..., 0]
        if occ.shape != expected[:2]:
            raise ValueError(
                f"predicted occlusion for {sample.sample_id} must have shape {expected[:2]}, got {occ.shape}"
            )
        occ = occ.astype(bool)
    return flow, occ


def sequence_metrics(sample: FlowSample, flow: np.ndarray, occ: np.ndarray | None) -> dict[str, Any]:
    """One result row: flow metrics, or disparity EPE (as epe_all) and D1 where the sample has a disparity GT."""
    row: dict[str, Any] = {"name": sample.sample_id}
    if sample.disparity is not None:
        # stereo for free: disparity = −u
        disp = disparity_metrics(-flow[..., 0], sample.disparity, valid=sample.valid)
        row.update(epe_all=disp["epe"], epe_noc=None, epe_occ=None, fl_all=None, d1_all=disp["d1_all"])
    elif sample.flow is not None:
        row.update(flow_metrics(flow, sample.flow, valid=sample.valid, occ=sample.occ))
    else:
        raise DataError(f"sample {sample.sample_id} has no ground truth: evaluation needs a labelled dataset")
    row["occ_f1"] = None if occ is None or sample.occ is None else occlusion_f1(occ, sample.occ, valid=sample.valid)
    return row


def outlier_counts(sample: FlowSample, flow: np.ndarray) -> tuple[str, tuple[int, int]] | None:
    """("fl_all" or "d1_all", (outliers, pixels)) of one sample, for the dataset's pooled figure."""
    if sample.disparity is not None:
        return "d1_all", disparity_outlier_counts(-flow[..., 0], sample.disparity, valid=sample.valid)
    if sample.flow is not None:
        return "fl_all", flow_outlier_counts(flow, sample.flow, valid=sample.valid)
    return None


def evaluate(
    dataset: FlowDataset,
    predict: Callable[[FlowSample], Any],
    *,
    method: str,
    progress: bool = False,
) -> dict[str, Any]:
    """Run ``predict(sample)`` (flow H×W×2, or {"flow", "occ"}) on every sample; per-sequence rows and their mean."""
    name = getattr(dataset, "name", "") or type(dataset).__name__
    if not getattr(dataset, "labelled", False):
        raise DataError(
            f"dataset {name!r} has no ground truth: evaluation needs a labelled dataset "
            "(e.g. middlebury:ROOT, sintel:ROOT, kitti2012:ROOT, motorcycle-stereo; not frames/video/raw=1)"
        )
    indices = range(len(dataset))
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"eval {method}", unit="pair")
    rows = []
    counts: dict[str, list[tuple[int, int]]] = {}
    for i in indices:
        sample = dataset[i]
        flow, occ = _split_prediction(predict(sample), sample)
        rows.append(sequence_metrics(sample, flow, occ))
        pooled = outlier_counts(sample, flow)
        if pooled is not None:
            counts.setdefault(pooled[0], []).append(pooled[1])
    if not rows:
        raise DataError(f"dataset {name!r} is empty: nothing to evaluate")
    if any("d1_all" in r for r in rows):
        for r in rows:
            r.setdefault("d1_all", None)
    mean = mean_metrics(rows)
    # Fl / D1 of the dataset pool every valid pixel of every image (KITTI devkit); the rows keep each image's own
    for key, per_image in counts.items():
        mean[key] = pooled_percent(per_image)
    return {"dataset": name, "method": method, "sequences": rows, "mean": mean}


def evaluate_method(spec: str, method: str, *, progress: bool = False) -> dict[str, Any]:
    """Evaluate a classical baseline (zero | dis | farneback) on the dataset SPEC."""
    if method not in METHODS:
        raise ConfigError(f"unknown classical flow method {method!r}: choose one of {', '.join(METHODS)}")
    from tasks.datasets import open_dataset

    dataset = open_dataset(spec)
    return evaluate(dataset, lambda s: classical_flow(method, s.img1, s.img2), method=method, progress=progress)


def _cell(value: Any) -> str:
    """A table cell: '-' for None, 3 decimals for numbers."""
    if value is None:
        return "-"
    if isinstance(value, (int, float, np.floating)):
        return f"{float(value):.3f}"
    return str(value)


def format_table(result: Mapping[str, Any]) -> str:
    """An aligned text table: one row per sequence and a final mean row ('-' where None)."""
    columns = list(COLUMNS)
    if any("d1_all" in r for r in result["sequences"]):
        columns.append("d1_all")
    header = ["sequence", *columns]
    body = [[str(r["name"]), *(_cell(r.get(c)) for c in columns)] for r in result["sequences"]]
    mean = ["mean", *(_cell(result["mean"].get(c)) for c in columns)]
    widths = [max(len(row[i]) for row in [header, *body, mean]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    rule = "-" * len(line(header))
    title = f"{result.get('method', '?')} on {result.get('dataset', '?')}"
    return "\n".join([title, line(header), rule, *map(line, body), rule, line(mean)])
