"""The paper's losses in torch (DESIGN.md §1): robust penalty, photometric (census / SSIM / brightness),
edge-aware smoothness, distillation (confidence and occlusion views), supervised, and the teacher objective.

Conventions (docs/architecture.md): images B×3×H×W in [0, 1], flow B×2×H×W in pixels, masks B×1×H×W float.

Masked means: every Σ(x·M)/ΣM is computed as Σ(x·M) / (ΣM + MASK_EPS) with MASK_EPS = 1e-6, so an all-zero
mask gives exactly 0 (with a finite, zero gradient), never NaN; the bias for a non-empty mask is ≤ 1e-6 relative
per masked pixel. Targets (teacher flow, ground truth) and masks are treated as constants (detached).

Data-parallel steps: the paper's loss is one Σψ·M / ΣM over the whole batch. Each masked loss takes
``global_batch`` (a :class:`GlobalBatch`, e.g. tasks.training.train.Replicas): with ``size`` > 1 replicas, the
denominator is the global ΣM (one all-reduce SUM of the detached local ΣM) and the replica's loss is its share
``size``·Σ_r(ψ·M) / (ΣM_global + ε), so that DDP's average of the replicas' gradients is the gradient of the
single-process loss of the global batch, and the mean of the replicas' losses is that loss.
"""

from __future__ import annotations

from typing import Protocol, Sequence

import torch
import torch.nn.functional as F

from ...models.warp import warp
from ..errors import ConfigError
from .occlusion import ALPHA1, ALPHA2, confidence, fb_occlusion

ROBUST_EPS = 0.01
ROBUST_Q = 0.4
MASK_EPS = 1e-6
GREY_WEIGHTS = (0.299, 0.587, 0.114)
CENSUS_MAX_DISTANCE = 3
PHOTOMETRIC_KINDS = ("census", "ssim", "brightness", "brightness+ssim")
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2
SMOOTH_BETA = 10.0
SMOOTH_WEIGHT = 0.1
#: multiscale_teacher_loss default level weights, finest first; levels past the tuple get weight 0 (skipped).
LEVEL_WEIGHTS = (1.0, 0.5, 0.25, 0.125)


# ---------------------------------------------------------------------------------------------------------------
# shape checks and masked mean


def _check_4d(name: str, x: torch.Tensor, channels: int | None = None) -> None:
    """Raise ValueError unless ``x`` is B×C×H×W (with C = ``channels`` when given)."""
    if x.dim() != 4 or (channels is not None and x.shape[1] != channels):
        want = f"B×{channels}×H×W" if channels is not None else "B×C×H×W"
        raise ValueError(f"{name} must be {want}, got shape {tuple(x.shape)}")


def _check_same_hw(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor) -> None:
    """Raise ValueError unless ``a`` and ``b`` share batch size and H×W."""
    if a.shape[0] != b.shape[0] or a.shape[-2:] != b.shape[-2:]:
        raise ValueError(
            f"{name_a} {tuple(a.shape)} and {name_b} {tuple(b.shape)} must have the same batch size and H×W"
        )


def _check_mask(name: str, mask: torch.Tensor, like: torch.Tensor) -> None:
    """Raise ValueError unless ``mask`` is B×1×H×W matching ``like``."""
    _check_4d(name, mask, 1)
    _check_same_hw(name, mask, "its input", like)


class GlobalBatch(Protocol):
    """The data-parallel step a loss is part of: ``size`` replicas, each with an equal share of the global batch."""

    size: int

    def global_sum(self, value: torch.Tensor) -> torch.Tensor:
        """The sum of a detached tensor over all replicas (an all-reduce SUM; every replica must call it)."""


def masked_mean(x: torch.Tensor, mask: torch.Tensor, *, global_batch: GlobalBatch | None = None) -> torch.Tensor:
    """Σ(x·M) / (ΣM + 1e-6) over all elements; x B×C×H×W (summed over C), mask B×1×H×W; 0 when ΣM = 0.

    With a ``global_batch`` of ``size`` > 1: this replica's share of the global masked mean, scaled by ``size``,
    ``size``·Σ_r(x·M) / (ΣM_global + 1e-6) (see the module docstring).
    """
    mask = mask.detach().to(x.dtype)
    numerator, denominator = (x * mask).sum(), mask.sum()
    if global_batch is None or global_batch.size <= 1:
        return numerator / (denominator + MASK_EPS)  # Σψ·M / ΣM
    # ΣM over the global batch, summed in float32 whatever the autocast dtype; the replicas' mean of it, as DDP
    # averages the gradients: size·Σ_r(x·M) / (ΣM_global + ε) = Σ_r(x·M) / ((ΣM_global + ε) / size)
    total = global_batch.global_sum(denominator.detach().float()).to(denominator.dtype)
    return numerator / ((total + MASK_EPS) / global_batch.size)


# ---------------------------------------------------------------------------------------------------------------
# robust penalty


def robust(x: torch.Tensor, *, eps: float = ROBUST_EPS, q: float = ROBUST_Q) -> torch.Tensor:
    """Elementwise robust penalty ψ(x) = (|x| + ε)^q (the paper's §3.2 ψ; not the Charbonnier penalty √(x² + ε²))."""
    return (x.abs() + eps).pow(q)  # ψ(x) = (|x| + ε)^q


# ---------------------------------------------------------------------------------------------------------------
# photometric losses


def _grey255(img: torch.Tensor) -> torch.Tensor:
    """Grey image ×255 (B×1×H×W) with weights (0.299, 0.587, 0.114)."""
    _check_4d("img", img, 3)
    r, g, b = GREY_WEIGHTS  # Python scalars: no small host→device tensor per call
    return (img[:, 0:1] * r + img[:, 1:2] * g + img[:, 2:3] * b) * 255.0


def census_transform(img: torch.Tensor, *, max_distance: int = CENSUS_MAX_DISTANCE) -> torch.Tensor:
    """Soft census transform → B×P×H×W, P = (2·max_distance + 1)², zero padding at the border.

    Channel k is the neighbour at offset (dy, dx) = (k // n − r, k % n − r), n = 2r + 1 (row-major);
    d = neighbour − centre on grey×255, t = d / sqrt(0.81 + d²).
    """
    if max_distance < 1:
        raise ValueError(f"max_distance must be >= 1, got {max_distance}")
    grey = _grey255(img)
    r, (h, w) = max_distance, grey.shape[-2:]
    # Each channel is one neighbour, sliced out of the zero-padded image (as DDFlow's SAME conv pads): exact on
    # every device, where a one-hot conv2d would run in TF32 on CUDA and shift the neighbours' values.
    padded = F.pad(grey, (r, r, r, r))
    neighbours = torch.cat([padded[:, :, dy:dy + h, dx:dx + w] for dy in range(2 * r + 1) for dx in range(2 * r + 1)],
                           dim=1)
    d = neighbours - grey  # d = neighbour − centre
    return d / torch.sqrt(0.81 + d * d)  # t = d / sqrt(0.81 + d²)


def soft_hamming(t1: torch.Tensor, t2: torch.Tensor) -> torch.Tensor:
    """Soft Hamming distance of two census transforms: Σ_k (t1 − t2)² / (0.1 + (t1 − t2)²) → B×1×H×W."""
    _check_4d("t1", t1)
    if t1.shape != t2.shape:
        raise ValueError(f"census transforms differ in shape: {tuple(t1.shape)} vs {tuple(t2.shape)}")
    sq = (t1 - t2).pow(2)
    return (sq / (0.1 + sq)).sum(dim=1, keepdim=True)  # Σ over the neighbours of (Δt)² / (0.1 + (Δt)²)


def border_mask(like: torch.Tensor, border: int) -> torch.Tensor:
    """B×1×H×W mask: 1 inside, 0 on a ``border``-pixel frame."""
    b, _, h, w = like.shape
    mask = like.new_zeros((b, 1, h, w))
    if 2 * border < h and 2 * border < w:
        mask[:, :, border:h - border, border:w - border] = 1.0
    return mask


def _check_photometric_inputs(img1: torch.Tensor, img2_warped: torch.Tensor, mask: torch.Tensor) -> None:
    """Raise ValueError unless the images are equal B×3×H×W and the mask B×1×H×W."""
    _check_4d("img1", img1, 3)
    if img2_warped.shape != img1.shape:
        raise ValueError(f"img2_warped must have the shape of img1 {tuple(img1.shape)}, got {tuple(img2_warped.shape)}")
    _check_mask("mask", mask, img1)


def census_loss(img1: torch.Tensor, img2_warped: torch.Tensor, mask: torch.Tensor, *,
                max_distance: int = CENSUS_MAX_DISTANCE, global_batch: GlobalBatch | None = None) -> torch.Tensor:
    """Census loss Σψ(hamming)·M·B / Σ(M·B), B masking a ``max_distance``-pixel border (scalar)."""
    _check_photometric_inputs(img1, img2_warped, mask)
    dist = soft_hamming(census_transform(img1, max_distance=max_distance),
                        census_transform(img2_warped, max_distance=max_distance))
    m = mask.detach() * border_mask(mask, max_distance)
    return masked_mean(robust(dist), m, global_batch=global_batch)  # Σψ(ρ(I1, I2w))·M / ΣM


def ssim_map(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """3×3 SSIM dissimilarity clip((1 − SSIM)/2, 0, 1), per channel → B×C×H×W.

    Windows at the border use reflection padding (replicate padding on an image with a side of 1 pixel).
    """
    mode = "reflect" if min(x.shape[-2:]) >= 2 else "replicate"
    xp = F.pad(x, (1, 1, 1, 1), mode=mode)
    yp = F.pad(y, (1, 1, 1, 1), mode=mode)
    mu_x = F.avg_pool2d(xp, 3, stride=1)
    mu_y = F.avg_pool2d(yp, 3, stride=1)
    sigma_x = F.avg_pool2d(xp * xp, 3, stride=1) - mu_x * mu_x
    sigma_y = F.avg_pool2d(yp * yp, 3, stride=1) - mu_y * mu_y
    sigma_xy = F.avg_pool2d(xp * yp, 3, stride=1) - mu_x * mu_y
    # SSIM = (2μxμy + C1)(2σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return ((1 - num / den) / 2).clamp(0.0, 1.0)


def ssim_loss(img1: torch.Tensor, img2_warped: torch.Tensor, mask: torch.Tensor, *,
              global_batch: GlobalBatch | None = None) -> torch.Tensor:
    """SSIM loss: channel mean of clip((1 − SSIM₃ₓ₃)/2, 0, 1), masked mean over pixels (scalar)."""
    _check_photometric_inputs(img1, img2_warped, mask)
    return masked_mean(ssim_map(img1, img2_warped).mean(dim=1, keepdim=True), mask, global_batch=global_batch)


def brightness_loss(img1: torch.Tensor, img2_warped: torch.Tensor, mask: torch.Tensor, *,
                    global_batch: GlobalBatch | None = None) -> torch.Tensor:
    """Brightness loss: channel mean of ψ(|I1 − I2w|), masked mean over pixels (scalar)."""
    _check_photometric_inputs(img1, img2_warped, mask)
    return masked_mean(robust(img1 - img2_warped).mean(dim=1, keepdim=True), mask, global_batch=global_batch)


def brightness_ssim_loss(img1: torch.Tensor, img2_warped: torch.Tensor, mask: torch.Tensor, *,
                         global_batch: GlobalBatch | None = None) -> torch.Tensor:
    """The paper's "SSIM" ablation row: brightness + SSIM, Lpho = Lbright + Lssim (scalar)."""
    return (brightness_loss(img1, img2_warped, mask, global_batch=global_batch)
            + ssim_loss(img1, img2_warped, mask, global_batch=global_batch))


_PHOTOMETRIC = {"census": census_loss, "ssim": ssim_loss, "brightness": brightness_loss,
                "brightness+ssim": brightness_ssim_loss}


def check_photometric_kind(kind: str) -> str:
    """Return ``kind`` if it names a photometric loss, else raise ConfigError listing the choices."""
    if kind not in _PHOTOMETRIC:
        raise ConfigError(
            f"unknown photometric loss {kind!r}: choose one of {', '.join(PHOTOMETRIC_KINDS)} "
            f"(config key 'photometric')"
        )
    return kind


def photometric_loss(kind: str, img1: torch.Tensor, img2_warped: torch.Tensor, mask: torch.Tensor, *,
                     global_batch: GlobalBatch | None = None) -> torch.Tensor:
    """Photometric loss of the given ``kind`` (census | ssim | brightness | brightness+ssim) over the masked pixels
    (scalar)."""
    return _PHOTOMETRIC[check_photometric_kind(kind)](img1, img2_warped, mask, global_batch=global_batch)


# ---------------------------------------------------------------------------------------------------------------
# smoothness


def smoothness_loss(flow: torch.Tensor, img: torch.Tensor, *, beta: float = SMOOTH_BETA) -> torch.Tensor:
    """First-order edge-aware smoothness (scalar).

    Lsmo = mean_p exp(−β|∂x I|)·|∂x w| + mean_p exp(−β|∂y I|)·|∂y w| (the paper's e^{−β|∇I|}ᵀ·|∇w|: the x term
    *plus* the y term, not their average, so the 0.1 weight is the paper's), with forward differences,
    |∂I| the channel mean of the absolute image difference and |∂w| = |∂u| + |∂v| (summed over the 2 flow
    channels); each mean runs over the B×H×(W−1) (resp. B×(H−1)×W) difference positions. A direction with
    no difference positions (W or H = 1) contributes 0. A plain mean over a fixed count: on equal data-parallel
    shares DDP's gradient average already is the global batch's, so it needs no ``global_batch``.
    """
    _check_4d("flow", flow, 2)
    _check_4d("img", img)
    _check_same_hw("flow", flow, "img", img)
    terms = []
    for dim in (3, 2):  # x, then y
        n = flow.shape[dim]
        if n < 2:
            terms.append(flow.sum() * 0.0)
            continue
        d_img = (img.narrow(dim, 1, n - 1) - img.narrow(dim, 0, n - 1)).abs().mean(dim=1, keepdim=True)
        d_flow = (flow.narrow(dim, 1, n - 1) - flow.narrow(dim, 0, n - 1)).abs().sum(dim=1, keepdim=True)
        terms.append((torch.exp(-beta * d_img) * d_flow).mean())  # exp(−β|∇I|)ᵀ·|∇w|
    return terms[0] + terms[1]


# ---------------------------------------------------------------------------------------------------------------
# distillation and supervised losses


def _check_flow_target(name: str, pred: torch.Tensor, target: torch.Tensor) -> None:
    """Raise ValueError unless prediction and target are the same B×2×H×W shape."""
    _check_4d("student/prediction flow", pred, 2)
    if target.shape != pred.shape:
        raise ValueError(f"{name} must have the shape of the prediction {tuple(pred.shape)}, got {tuple(target.shape)}")


def _masked_robust_epe(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, *,
                       global_batch: GlobalBatch | None = None) -> torch.Tensor:
    """Σ_p Σ_c ψ(target_c − pred_c)·M / ΣM (ψ per flow component, summed over u and v)."""
    return masked_mean(robust(target.detach() - pred), mask, global_batch=global_batch)


def distillation_loss(student: torch.Tensor, teacher: torch.Tensor, conf: torch.Tensor, *,
                      global_batch: GlobalBatch | None = None) -> torch.Tensor:
    """Confidence-view distillation Ldis = Σψ(wᵀ − w̃)·Mᵀ / ΣMᵀ, ψ per component, summed over u, v."""
    _check_flow_target("teacher flow", student, teacher)
    _check_mask("conf", conf, student)
    return _masked_robust_epe(student, teacher, conf, global_batch=global_batch)  # Ldis = Σψ(wᵀ − w̃)·Mᵀ / ΣMᵀ


def hallucinated_occlusion(occ_student: torch.Tensor, occ_teacher: torch.Tensor) -> torch.Tensor:
    """O' = clip(Õ − Oᵀ, 0, 1): pixels occluded for the student but not for the teacher (detached)."""
    return (occ_student.detach() - occ_teacher.detach()).clamp(0.0, 1.0)


def occlusion_distillation_loss(student: torch.Tensor, teacher: torch.Tensor, occ_student: torch.Tensor,
                                occ_teacher: torch.Tensor, *,
                                global_batch: GlobalBatch | None = None) -> torch.Tensor:
    """Occlusion-view distillation Locc = Σψ(wᵀ − w̃)·O' / ΣO', O' = clip(Õ − Oᵀ, 0, 1) (scalar)."""
    _check_flow_target("teacher flow", student, teacher)
    _check_mask("occ_student", occ_student, student)
    _check_mask("occ_teacher", occ_teacher, student)
    o_prime = hallucinated_occlusion(occ_student, occ_teacher)  # O' = clip(Õ − Oᵀ, 0, 1)
    return _masked_robust_epe(student, teacher, o_prime, global_batch=global_batch)  # Locc = Σψ(wᵀ − w̃)·O' / ΣO'


def supervised_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None, *,
                    global_batch: GlobalBatch | None = None) -> torch.Tensor:
    """Supervised loss Lsup = Σψ(w_gt − w)·V / ΣV, ψ per component summed over u, v; V = all when None."""
    _check_flow_target("gt flow", pred, gt)
    if valid is None:
        valid = pred.new_ones((pred.shape[0], 1) + tuple(pred.shape[-2:]))
    _check_mask("valid", valid, pred)
    return _masked_robust_epe(pred, gt, valid, global_batch=global_batch)  # Lsup = Σψ(w_gt − w)·V / ΣV


# ---------------------------------------------------------------------------------------------------------------
# stage-1 teacher objective


#: default bound on a sample's occluded share before its occlusion mask is distrusted (see guard_collapse)
MAX_OCCLUDED = 0.5


def guard_collapse(occ: torch.Tensor, max_occluded: float | None) -> torch.Tensor:
    """Guard against the trivial "everything occluded" solution: a sample whose fw-bw check calls more than
    ``max_occluded`` of its pixels occluded gets no occlusion mask (all pixels count) for this step.

    With Lpho = Σψ·(1 − O)/Σ(1 − O), a network whose forward and backward flows disagree everywhere makes O = 1
    and the photometric loss vanish; once there, only the smoothness term is left and it stays there. The paper
    avoids it with a long warm-up (200k of 800k iterations); on short CPU schedules the flows are not yet
    consistent when the masks switch on, so the mask of such a sample is dropped instead. None disables the guard.
    """
    return _without(occ, dropped_masks(occ, max_occluded))


def _without(occ: torch.Tensor, dropped: torch.Tensor) -> torch.Tensor:
    """``occ`` with the maps of the ``dropped`` samples (B bools) zeroed."""
    return torch.where(dropped.view(-1, 1, 1, 1), torch.zeros_like(occ), occ)


def dropped_masks(occ: torch.Tensor, max_occluded: float | None) -> torch.Tensor:
    """B bools: which samples of a B×1×H×W occlusion map :func:`guard_collapse` drops (occluded share above
    ``max_occluded``; none when it is None)."""
    if max_occluded is None:
        return torch.zeros(occ.shape[0], dtype=torch.bool, device=occ.device)
    return occ.flatten(1).mean(dim=1) > max_occluded


def guarded_occlusion(flow_fw: torch.Tensor, flow_bw: torch.Tensor, *, alpha1: float, alpha2: float,
                      max_occluded: float | None) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """The fw-bw check's maps after the collapse guard → (occ_fw, occ_bw, terms). ``terms``: occ_fraction, the
    share the check calls occluded (before the guard: a dropped mask does not read as "nothing occluded"), and
    occ_dropped, the share of the batch's maps (both directions) the guard dropped, whose pixels all count."""
    raw_fw, raw_bw = fb_occlusion(flow_fw, flow_bw, alpha1=alpha1, alpha2=alpha2)
    dropped_fw, dropped_bw = dropped_masks(raw_fw, max_occluded), dropped_masks(raw_bw, max_occluded)
    terms = {"occ_fraction": 0.5 * (raw_fw.mean() + raw_bw.mean()),
             "occ_dropped": torch.cat([dropped_fw, dropped_bw]).float().mean()}
    return _without(raw_fw, dropped_fw), _without(raw_bw, dropped_bw), terms


def teacher_loss(img1: torch.Tensor, img2: torch.Tensor, flow_fw: torch.Tensor, flow_bw: torch.Tensor, *,
                 photometric: str = "census", smooth_weight: float = SMOOTH_WEIGHT, use_occlusion: bool = True,
                 alpha1: float = ALPHA1, alpha2: float = ALPHA2, beta: float = SMOOTH_BETA,
                 occ: tuple[torch.Tensor, torch.Tensor] | None = None,
                 max_occluded: float | None = MAX_OCCLUDED,
                 global_batch: GlobalBatch | None = None) -> tuple[torch.Tensor, dict]:
    """Stage-1 loss L1 = Lpho + 0.1·Lsmo, both directions → (total, terms).

    Lpho = Σρ(I1, I2(p + wf))(1 − Of)/Σ(1 − Of) + Σρ(I2, I1(p + wb))(1 − Ob)/Σ(1 − Ob);
    Lsmo = Lsmo(wf, I1) + Lsmo(wb, I2). Flows are B×2×H×W at the images' resolution. ``use_occlusion=False``
    is the warm-up: the photometric loss runs on all pixels (occlusion maps are still computed, for logging).
    ``occ`` = (occ_fw, occ_bw) overrides the fw-bw check (used by the multi-scale loss). ``terms`` holds
    detached tensors: total, photometric, photo_fw, photo_bw, smoothness, occ_fw, occ_bw (B×1×H×W, after the
    collapse guard), occ_fraction and occ_dropped (:func:`guarded_occlusion`; with ``occ`` given, occ_fraction of
    those maps). ``global_batch``: the data-parallel step (the masked means over the global batch).
    """
    check_photometric_kind(photometric)
    _check_4d("img1", img1, 3)
    if img2.shape != img1.shape:
        raise ValueError(f"img2 must have the shape of img1 {tuple(img1.shape)}, got {tuple(img2.shape)}")
    _check_4d("flow_fw", flow_fw, 2)
    _check_same_hw("flow_fw", flow_fw, "img1", img1)
    if flow_bw.shape != flow_fw.shape:
        raise ValueError(f"flow_bw must have the shape of flow_fw {tuple(flow_fw.shape)}, got {tuple(flow_bw.shape)}")
    if occ is None:
        occ_fw, occ_bw, occ_terms = guarded_occlusion(flow_fw, flow_bw, alpha1=alpha1, alpha2=alpha2,
                                                      max_occluded=max_occluded)
    else:
        occ_fw, occ_bw = (o.detach() for o in occ)
        _check_mask("occ_fw", occ_fw, flow_fw)
        _check_mask("occ_bw", occ_bw, flow_fw)
        occ_terms = {"occ_fraction": 0.5 * (occ_fw.mean() + occ_bw.mean())}
    if use_occlusion:
        mask_fw, mask_bw = confidence(occ_fw), confidence(occ_bw)
    else:
        mask_fw = mask_bw = torch.ones_like(occ_fw)
    img2_warped, _ = warp(img2, flow_fw)  # I2(p + wf(p)) ≈ I1(p)
    img1_warped, _ = warp(img1, flow_bw)  # I1(p + wb(p)) ≈ I2(p)
    photo_fw = photometric_loss(photometric, img1, img2_warped, mask_fw, global_batch=global_batch)
    photo_bw = photometric_loss(photometric, img2, img1_warped, mask_bw, global_batch=global_batch)
    l_pho = photo_fw + photo_bw
    l_smo = smoothness_loss(flow_fw, img1, beta=beta) + smoothness_loss(flow_bw, img2, beta=beta)
    total = l_pho + smooth_weight * l_smo  # L1 = Lpho + 0.1·Lsmo
    terms = {
        "total": total.detach(), "photometric": l_pho.detach(), "photo_fw": photo_fw.detach(),
        "photo_bw": photo_bw.detach(), "smoothness": l_smo.detach(), "occ_fw": occ_fw, "occ_bw": occ_bw,
        **occ_terms,
    }
    return total, terms


def _check_weights(weights: Sequence[float]) -> list[float]:
    """Validated level weights (non-negative numbers, at least one positive)."""
    ws = [float(w) for w in weights]
    if not ws or any(w < 0 for w in ws) or not any(w > 0 for w in ws):
        raise ConfigError(f"level weights must be non-negative with at least one > 0, got {list(weights)}")
    return ws


def _resize_mask(mask: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Area-downsample a B×1×H×W occlusion map; a coarse pixel is occluded when ≥ half its area is."""
    if tuple(mask.shape[-2:]) == tuple(size):
        return mask
    return (F.interpolate(mask, size=size, mode="area") >= 0.5).to(mask.dtype)


def multiscale_teacher_loss(img1: torch.Tensor, img2: torch.Tensor, flows_fw: Sequence[torch.Tensor],
                            flows_bw: Sequence[torch.Tensor], *, weights: Sequence[float] = LEVEL_WEIGHTS,
                            photometric: str = "census", smooth_weight: float = SMOOTH_WEIGHT,
                            use_occlusion: bool = True, alpha1: float = ALPHA1, alpha2: float = ALPHA2,
                            beta: float = SMOOTH_BETA, max_occluded: float | None = MAX_OCCLUDED,
                            global_batch: GlobalBatch | None = None) -> tuple[torch.Tensor, dict]:
    """Σ_k weights[k]·L1(level k) over the network's pyramid (finest first) → (total, terms).

    flows_fw[k] / flows_bw[k] are B×2×h_k×w_k in pixels of their own resolution (flows[0] at the image
    resolution); the images are area-downsampled to each level. Default weights (1, 0.5, 0.25, 0.125): the finest
    level counts fully, each coarser one half as much, levels past the weights are skipped (census on a very
    coarse level, where the 3-pixel border is most of the image, only adds noise). The occlusion maps come from
    the fw-bw check on the finest flows (as DDFlow, on full-resolution flow) and are area-downsampled to the
    coarser levels (occluded where ≥ half the area is). ``terms``: total, photometric, smoothness (weighted sums),
    level<k> (each level's unweighted L1), occ_fw, occ_bw (finest, after the collapse guard), occ_fraction and
    occ_dropped (:func:`guarded_occlusion`).
    """
    if len(flows_fw) == 0 or len(flows_fw) != len(flows_bw):
        raise ValueError(f"need the same non-zero number of forward and backward flows, got "
                         f"{len(flows_fw)} and {len(flows_bw)}")
    ws = _check_weights(weights)
    _check_4d("img1", img1, 3)
    _check_same_hw("flows_fw[0]", flows_fw[0], "img1", img1)
    occ_fw, occ_bw, occ_terms = guarded_occlusion(flows_fw[0], flows_bw[0], alpha1=alpha1, alpha2=alpha2,
                                                  max_occluded=max_occluded)
    total = img1.new_zeros(())
    terms: dict = {"photometric": img1.new_zeros(()), "smoothness": img1.new_zeros(())}
    for k, (ffw, fbw) in enumerate(zip(flows_fw, flows_bw)):
        w = ws[k] if k < len(ws) else 0.0
        if w == 0.0:
            continue
        size = tuple(ffw.shape[-2:])
        if size == tuple(img1.shape[-2:]):
            im1, im2 = img1, img2
        else:
            im1 = F.interpolate(img1, size=size, mode="area")
            im2 = F.interpolate(img2, size=size, mode="area")
        level_occ = (_resize_mask(occ_fw, size), _resize_mask(occ_bw, size))
        loss_k, terms_k = teacher_loss(im1, im2, ffw, fbw, photometric=photometric, smooth_weight=smooth_weight,
                                       use_occlusion=use_occlusion, beta=beta, occ=level_occ,
                                       global_batch=global_batch)
        total = total + w * loss_k  # L = Σ_k λ_k · L1_k
        terms["photometric"] = terms["photometric"] + w * terms_k["photometric"]
        terms["smoothness"] = terms["smoothness"] + w * terms_k["smoothness"]
        terms[f"level{k}"] = terms_k["total"]
    terms.update(total=total.detach(), occ_fw=occ_fw, occ_bw=occ_bw, **occ_terms)
    return total, terms
