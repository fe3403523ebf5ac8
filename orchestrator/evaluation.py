"""Evaluation stage of the driver: teacher0, the ensemble, the student and the fine-tuned model on every benchmark,
cached per (model fingerprint, dataset) so a rerun recomputes nothing, plus the flow pictures of the report.

The teachers are also reported as the paper reports them: each of the ensemble's members (2 teachers × 5
checkpoints = 10 models) evaluated on its own, as mean ± std over the members (model ``teachers``)."""

from __future__ import annotations

import json
import time

import numpy as np
import torch

from orchestrator.members import ensemble_members
from orchestrator.progress import ProgressBoard
from orchestrator.report import figure_name
from orchestrator.rundir import RunDirectory
from tasks import checkpoint as ckpt
from tasks.config import Config
from tasks.errors import DistillFlowError


def _models(cfg: Config, run: RunDirectory) -> dict[str, list[str]]:
    """{model name: checkpoint paths} for the models the run has (ensemble = all members)."""
    out: dict[str, list[str]] = {}
    t0 = ckpt.latest_valid_checkpoint(run.teacher_dir(0))
    if t0 is not None:
        out["teacher0"] = [str(t0[1])]
    try:
        out["ensemble"] = ensemble_members(cfg, run, allow_partial=True)
    except DistillFlowError:  # no finished teacher: nothing to evaluate as an ensemble
        pass
    for name, folder in (("student", "student"), ("finetuned", "finetune"), ("semi", "semi")):
        found = ckpt.latest_valid_checkpoint(run.stage_dir(folder))
        if found is not None:
            out[name] = [str(found[1])]
    return out


def _predictor(name: str, paths: list[str], cfg: Config, device: torch.device):
    from tasks.infer import FlowPredictor
    from tasks.pseudo_label import EnsemblePredictor

    if name == "ensemble":
        return EnsemblePredictor(paths, device=device, alpha1=cfg.alpha1, alpha2=cfg.alpha2)
    return FlowPredictor(paths[0], device=str(device), alpha1=cfg.alpha1, alpha2=cfg.alpha2)


def member_summary(results: list[dict]) -> dict:
    """The ``teachers`` row from each member's own result: per metric the mean and the (population) std over the
    members of their dataset means, and the members' count; a metric a member lacks is left out of both."""
    mean, std = {}, {}
    for key in dict.fromkeys(k for r in results for k in r["mean"]):
        values = [float(r["mean"][key]) for r in results if r["mean"].get(key) is not None]
        mean[key] = float(np.mean(values)) if values else None
        std[key] = float(np.std(values)) if values else None
    return {"mean": mean, "std": std, "members": len(results)}


def evaluate_models(cfg: Config, run: RunDirectory, board: ProgressBoard) -> tuple[list[dict], dict]:
    """Results rows {dataset, model, mean, sequences} and the stage info {computed, reused}."""
    from tasks.datasets import open_dataset
    from tasks.evaluate import evaluate
    from tasks.train import choose_device

    t_start = time.perf_counter()
    torch.set_num_threads(max(1, cfg.ray.num_cpus))
    device = choose_device(cfg.device)
    cache_path = run.path("eval", "cache.json")
    cache = run.read_json(cache_path) or {}
    models = _models(cfg, run)
    results, computed, reused = [], 0, 0
    predictors: dict = {}
    for spec in cfg.eval_data:
        dataset = None

        def result_of(name: str, paths: list[str]) -> dict:
            nonlocal dataset, computed, reused
            key = f"{name}|{ckpt.checkpoint_fingerprint(paths)}|{spec}|{cfg.alpha1}|{cfg.alpha2}"
            if key in cache:
                reused += 1
                return cache[key]
            dataset = dataset or open_dataset(spec)
            predictor = predictors.get(name) or _predictor(name, paths, cfg, device)
            if name in models:
                predictors[name] = predictor
            t0 = time.perf_counter()
            # the models' evaluations warn about left-out sequences (each member's alone would repeat it)
            warn = (lambda m: board.warn(f"{name}: {m}")) if name in models else None
            result = evaluate(dataset, predictor, method=name, warn=warn)
            result["wall_s"] = round(time.perf_counter() - t0, 2)
            cache[key] = result
            run.write_text(cache_path, json.dumps(cache))
            computed += 1
            return result

        for name, paths in models.items():
            result = result_of(name, paths)
            results.append({"dataset": spec, "model": name, "mean": result["mean"],
                            "mean_over": result.get("mean_over", {}), "sequences": result["sequences"]})
            if name == "ensemble" and len(paths) > 1:
                # the paper's teachers: every member on its own, mean ± std over the members
                members = [result_of("member", [p]) for p in paths]
                results.append({"dataset": spec, "model": "teachers", **member_summary(members)})
        if dataset is not None or not run.is_file(run.path("vis", figure_name(spec))):
            dataset = dataset or open_dataset(spec)
            for name, paths in models.items():
                predictors.setdefault(name, _predictor(name, paths, cfg, device))
            run.write_bytes(run.path("vis", figure_name(spec)), figure_png(dataset[0], predictors))
    return results, {"computed": computed, "reused": reused, "wall_s": round(time.perf_counter() - t_start, 2)}


def figure_png(sample, predictors: dict) -> bytes:
    """PNG of frame 1, GT, each model's flow and the ensemble's confidence, side by side (Middlebury colour wheel)."""
    from tasks.flow_io import encode_image
    from tasks.flow_vis import flow_to_color, labelled_grid

    max_flow = None
    if sample.flow is not None:
        valid = np.isfinite(sample.flow).all(axis=2) & (np.abs(sample.flow) < 1e9).all(axis=2)
        if sample.valid is not None:
            valid &= sample.valid
        if valid.any():
            max_flow = float(np.linalg.norm(sample.flow[valid], axis=1).max())
    panels = [("frame 1", (sample.img1 * 255).astype(np.uint8))]
    if sample.flow is not None:
        panels.append(("ground truth", flow_to_color(sample.flow, max_flow=max_flow)))
    confidence = None
    for name, predict in predictors.items():
        pred = predict(sample)
        panels.append((name, flow_to_color(pred["flow"], max_flow=max_flow)))
        if name == "ensemble":
            confidence = (~pred["occ"]).astype(np.uint8) * 255
    if confidence is not None:
        panels.append(("confidence", np.repeat(confidence[..., None], 3, axis=2)))
    grid = labelled_grid(panels, columns=min(4, len(panels)), border=1)
    return encode_image(grid.astype(np.uint8), ".png")
