"""Evaluation stage of the driver: teacher0, the ensemble, the student and the fine-tuned model on every benchmark,
cached per (model fingerprint, dataset) so a rerun recomputes nothing, plus the flow pictures of the report."""

from __future__ import annotations

import json
import time

import numpy as np
import ray
import torch

from orchestrator.progress import ProgressBoard
from orchestrator.report import figure_name
from orchestrator.rundir import RunDirectory
from tasks import checkpoint as ckpt
from tasks.config import Config, to_dict
from tasks.errors import DistillFlowError


def _models(cfg: Config, run: RunDirectory) -> dict[str, list[str]]:
    """{model name: checkpoint paths} for the models the run has (ensemble = all members)."""
    from orchestrator.driver import ensemble_members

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


def evaluate_models(cfg: Config, run: RunDirectory, board: ProgressBoard) -> tuple[list[dict], dict]:
    """Results rows {dataset, model, mean, sequences} and the stage info {computed, reused}.

    What the cache lacks is computed in one Ray task per benchmark (:func:`evaluate_task`) with the resources of the
    models it evaluates (:func:`orchestrator.resources.eval_resources`), so a GPU cluster evaluates on a GPU, not on
    the driver's node; the driver writes the cache and the figures as each task returns.
    """
    from orchestrator.resources import eval_resources

    t_start = time.perf_counter()
    cache_path = run.path("eval", "cache.json")
    cache = run.read_json(cache_path) or {}
    models = _models(cfg, run)
    keys = {spec: {name: f"{name}|{ckpt.checkpoint_fingerprint(paths)}|{spec}|{cfg.alpha1}|{cfg.alpha2}"
                   for name, paths in models.items()} for spec in cfg.eval_data}
    ask = eval_resources(cfg)
    task = _evaluate_task_gpu if ask["GPU"] > 0 else evaluate_task
    cfg_dict = to_dict(cfg)
    refs, computed, reused = {}, 0, 0
    for spec in cfg.eval_data:
        todo = [name for name in models if keys[spec][name] not in cache]
        figure = run.path("vis", figure_name(spec))
        if todo or not run.is_file(figure):
            refs[spec] = task.options(num_cpus=ask["CPU"], num_gpus=ask["GPU"]).remote(cfg_dict, spec, models, todo)
    results = []
    for spec in cfg.eval_data:
        fresh = {}
        if spec in refs:
            out = ray.get(refs[spec])
            fresh = out["results"]
            cache.update({keys[spec][name]: result for name, result in fresh.items()})
            run.write_text(cache_path, json.dumps(cache))
            run.write_bytes(run.path("vis", figure_name(spec)), out["figure"])
        computed += len(fresh)
        reused += len(models) - len(fresh)
        for name in models:
            result = cache[keys[spec][name]]
            results.append({"dataset": spec, "model": name, "mean": result["mean"],
                            "sequences": result["sequences"]})
    return results, {"computed": computed, "reused": reused, "wall_s": round(time.perf_counter() - t_start, 2)}


def _evaluate(cfg_dict: dict, spec: str, models: dict[str, list[str]], todo: list[str]) -> dict:
    """Evaluate the ``todo`` models on ``spec`` on this worker's device; with the flow figure of every model.
    Returns {"results": {model: result}, "figure": PNG bytes}."""
    from orchestrator.actors import _set_threads, assigned_device
    from tasks.config import from_dict
    from tasks.datasets import open_dataset
    from tasks.evaluate import evaluate
    from tasks.train import choose_device

    _set_threads()
    cfg = from_dict(cfg_dict)
    device = choose_device(assigned_device(cfg.device))
    dataset = open_dataset(spec)
    predictors = {name: _predictor(name, paths, cfg, device) for name, paths in models.items()}
    results = {}
    for name in todo:
        t0 = time.perf_counter()
        results[name] = evaluate(dataset, predictors[name], method=name)
        results[name]["wall_s"] = round(time.perf_counter() - t0, 2)
    return {"results": results, "figure": figure_png(dataset[0], predictors)}


#: the evaluation of one benchmark, as a Ray task (CPU: a reusable worker)
evaluate_task = ray.remote(max_retries=1)(_evaluate)
#: with GPUs, a fresh worker per task (see orchestrator.actors.label_task)
_evaluate_task_gpu = ray.remote(max_retries=1, num_gpus=1, max_calls=1)(_evaluate)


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
    grid = labelled_grid(panels, columns=min(4, len(panels)))
    return encode_image(grid.astype(np.uint8), ".png")
