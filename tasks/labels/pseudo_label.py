"""Model distillation: the ensemble's averaged flow, its fw-bw confidence and its spread, for a batch of pairs.

DESIGN §1: take the last 5 checkpoints of each teacher; the pseudo flow is the average of all member predictions
(forward and backward, at full image resolution), and the confidence map is the fw-bw check of the averaged flows.
The spread is the root-mean-square endpoint distance of the members around that average.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import torch

from ...models import build_model
from ..data.sample import FlowSample
from ..errors import CheckpointError
from ..infer import as_frames, flows_as_numpy, load_flow_model, load_model, to_tensor
from ..io import checkpoint as ckpt
from ..io.modelfile import network_options
from ..method.occlusion import fb_occlusion
from ..runtime import predict_pair

#: the ensemble a ``reuse=True`` call loaded last in this process: (key, members); one ensemble at most
_REUSED: tuple[tuple, list] | None = None


def _load_member(path: str | Path, *, device: torch.device) -> tuple[torch.nn.Module, dict]:
    """Like :func:`tasks.infer.load_flow_model`, but the network is built on the meta device and takes the checkpoint's
    tensors directly, skipping a random initialisation that would be overwritten anyway."""
    state_dict, extra = ckpt.load_model_weights(path)
    arch, width = extra.get("arch"), extra.get("width")
    if arch is None or width is None:
        return load_flow_model(path, device=device)  # raises the CheckpointError naming the file
    with torch.device("meta"):
        model = build_model(arch, width=float(width), **network_options(extra))
    try:
        model.load_state_dict(state_dict, assign=True)
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {path} does not fit the network {arch} (width {width}): {exc}") from None
    if any(t.is_meta for t in (*model.parameters(), *model.buffers())):  # state not covered by the checkpoint
        return load_flow_model(path, device=device)
    return model.to(device).eval(), extra


def load_members(paths: Sequence[str | Path], *, device: torch.device,
                 reuse: bool = False) -> list[tuple[torch.nn.Module, dict]]:
    """Load every ensemble member once (each checkpoint's sha256 checked, weights only).

    ``reuse=True`` (the labelling task): a process that labels several shards with the same ensemble builds it once.
    The members are keyed by their paths, checkpoint hashes and device; every file's sha256 is still checked against
    its sidecar on each call (a damaged checkpoint raises as without reuse). The caller must not modify them.
    """
    global _REUSED
    key = None
    if reuse and paths:
        from ..errors import CheckpointError
        from ..io.checkpoint import checkpoint_fingerprint, verify_checkpoint

        try:
            key = (tuple(str(p) for p in paths), checkpoint_fingerprint(paths), str(device))
        except CheckpointError:
            key = None  # a missing or malformed sidecar: the load below raises the error naming it
        if key is not None and _REUSED is not None and _REUSED[0] == key and all(map(verify_checkpoint, paths)):
            return list(_REUSED[1])
        _REUSED = None  # free the previous ensemble before loading the next
    members = [_load_member(p, device=device) for p in paths]
    if key is not None:
        _REUSED = (key, members)
    return list(members)


def forget_reused_members() -> None:
    """Drop the ensemble kept by ``load_members(..., reuse=True)`` (frees its memory)."""
    global _REUSED
    _REUSED = None


@torch.no_grad()
def ensemble_predict(members: Sequence[tuple[torch.nn.Module, dict]], img1: torch.Tensor, img2: torch.Tensor, *,
                     alpha1: float = 0.01, alpha2: float = 0.5) -> dict[str, torch.Tensor]:
    """Average fw/bw flow of the members, confidence 1 − O from the fw-bw check of the averages, and spread.

    A member prediction with NaN/Inf is left out of the average at those pixels; a pixel where no member gave a
    finite value gets flow 0 and confidence 0 (it is never trusted as a label).
    """
    if not members:
        raise ValueError("ensemble_predict needs at least one member checkpoint")
    fws, bws = [], []
    for model, extra in members:
        fw, bw = predict_pair(model, img1, img2, input_norm=extra.get("input_norm", "unit"), both=True)
        fws.append(fw[0].float())
        bws.append(bw[0].float())
    return combine_members(fws, bws, alpha1=alpha1, alpha2=alpha2)


def combine_members(fws: Sequence[torch.Tensor], bws: Sequence[torch.Tensor], *, alpha1: float = 0.01,
                    alpha2: float = 0.5) -> dict[str, torch.Tensor]:
    """The ensemble of the members' full-resolution fw / bw flows (each B×2×H×W): see :func:`ensemble_predict`."""
    out: dict[str, torch.Tensor] = {}
    finite = {}
    for key, preds in (("fw", fws), ("bw", bws)):
        stack = torch.stack(list(preds))                             # M×B×2×H×W
        ok = torch.isfinite(stack).all(dim=2, keepdim=True)          # M×B×1×H×W
        count = ok.sum(dim=0)                                        # B×1×H×W
        clean = torch.where(ok, stack, torch.zeros_like(stack))
        mean = clean.sum(dim=0) / count.clamp_min(1)                 # w̄ = (1/M) Σ_m w_m
        sq = ((clean - mean[None]) ** 2).sum(dim=2, keepdim=True) * ok
        out[f"flow_{key}"] = mean
        out[f"spread_{key}"] = (sq.sum(dim=0) / count.clamp_min(1)).sqrt()[:, 0]
        finite[key] = count > 0
    occ_fw, occ_bw = fb_occlusion(out["flow_fw"], out["flow_bw"], alpha1=alpha1, alpha2=alpha2)
    out["conf_fw"] = ((1 - occ_fw) * finite["fw"])[:, 0]                 # M = 1 − O, and 0 where undefined
    out["conf_bw"] = ((1 - occ_bw) * finite["bw"])[:, 0]
    return out


def label_samples(members: Sequence[tuple[torch.nn.Module, dict]], samples: Iterable[FlowSample], *,
                  device: torch.device, alpha1: float = 0.01, alpha2: float = 0.5,
                  pairs_per_batch: int = 1) -> list[dict]:
    """One shard row per sample: ids, size, images and the ensemble's flow, confidence and spread (NumPy).

    ``pairs_per_batch`` pairs of one size go through each member at once (fw + bw batched as well); 1 keeps every
    pair its own network run."""
    samples = list(samples)
    rows = []
    for start in range(0, len(samples), max(1, int(pairs_per_batch))):
        batch = samples[start:start + max(1, int(pairs_per_batch))]
        if len({(s.height, s.width) for s in batch}) > 1:  # never across sizes: each pair alone then
            for s in batch:
                rows += label_samples(members, [s], device=device, alpha1=alpha1, alpha2=alpha2)
            continue
        img1 = torch.cat([to_tensor(s.img1, device) for s in batch])
        img2 = torch.cat([to_tensor(s.img2, device) for s in batch])
        pred = {k: v.cpu() for k, v in ensemble_predict(members, img1, img2, alpha1=alpha1, alpha2=alpha2).items()}
        as_hw2 = lambda t: t.permute(1, 2, 0).numpy().astype(np.float32)  # noqa: E731
        for j, s in enumerate(batch):
            rows.append({
                "sample_id": s.sample_id, "source": s.source, "height": s.height, "width": s.width,
                "img1": s.img1, "img2": s.img2,
                "flow_fw": as_hw2(pred["flow_fw"][j]), "flow_bw": as_hw2(pred["flow_bw"][j]),
                "conf_fw": (pred["conf_fw"][j].numpy() > 0.5).astype(np.uint8),
                "conf_bw": (pred["conf_bw"][j].numpy() > 0.5).astype(np.uint8),
                "spread_fw": pred["spread_fw"][j].numpy().astype(np.float32),
                "spread_bw": pred["spread_bw"][j].numpy().astype(np.float32),
            })
    return rows


class SharedForwards:
    """The evaluated models of a run (teacher 0, the ensemble, each member alone, the student) over one network run
    per (checkpoint, sample): teacher 0 is one of the members, and the ensemble is the average of the members'
    flows, so evaluating them apart would run each member twice. Each checkpoint is loaded once; the flows of the
    sample being evaluated are kept (one sample's: :func:`tasks.evaluation.evaluate.evaluate_many` gives every model a sample
    in turn)."""

    def __init__(self, *, device: torch.device, alpha1: float = 0.01, alpha2: float = 0.5):
        self.device, self.alpha1, self.alpha2 = device, alpha1, alpha2
        self._models: dict[str, object] = {}
        self._sample: tuple | None = None
        self._flows: dict[str, tuple] = {}

    def model(self, path: str):
        """The FlowModel of checkpoint ``path`` (loaded and its sha256 checked on first use)."""
        if path not in self._models:
            self._models[path] = load_model(path, device=str(self.device), alpha1=self.alpha1, alpha2=self.alpha2)
        return self._models[path]

    def flows(self, path: str, sample: FlowSample) -> tuple[torch.Tensor, ...]:
        """:meth:`FlowModel.flows` of checkpoint ``path`` on ``sample`` (fw, bw, occ_fw, occ_bw), run once."""
        key = (sample.sample_id, sample.height, sample.width)
        if key != self._sample:
            self._sample, self._flows = key, {}
        if path not in self._flows:
            self._flows[path] = self.model(path).flows(as_frames(sample.img1, "img1")[0],
                                                       as_frames(sample.img2, "img2")[0])
        return self._flows[path]

    def predictor(self, paths: Sequence[str], *, ensemble: bool = False) -> Callable[[FlowSample], dict]:
        """What the evaluation calls for the model of ``paths``: one checkpoint alone ({"flow", "flow_bw", "occ",
        "occ_bw"}, as FlowModel.predict_both), or with ``ensemble`` the ensemble of them ({"flow", "occ"}: the
        members' average, :func:`combine_members`, and its fw-bw occlusion)."""
        paths = [str(p) for p in paths]

        def one(sample: FlowSample) -> dict[str, np.ndarray]:
            return flows_as_numpy(*self.flows(paths[0], sample))

        def averaged(sample: FlowSample) -> dict[str, np.ndarray]:
            runs = [self.flows(p, sample) for p in paths]
            pred = combine_members([r[0] for r in runs], [r[1] for r in runs], alpha1=self.alpha1, alpha2=self.alpha2)
            return {"flow": pred["flow_fw"][0].permute(1, 2, 0).cpu().numpy(),
                    "occ": pred["conf_fw"][0].cpu().numpy() < 0.5}

        if not ensemble and len(paths) != 1:
            raise ValueError(f"a model alone is one checkpoint, got {len(paths)}: {paths}")
        return averaged if ensemble else one
