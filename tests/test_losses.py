"""Losses against small independent NumPy references (pixel loops on 8×10 images), invariances, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from distillflow.tasks.errors import ConfigError
from distillflow.tasks.method.losses import (
                PHOTOMETRIC_KINDS,
                brightness_loss,
                census_loss,
                census_transform,
                distillation_loss,
                multiscale_teacher_loss,
                occlusion_distillation_loss,
                photometric_loss,
                robust,
                smoothness_loss,
                soft_hamming,
                ssim_loss,
                supervised_loss,
                teacher_loss,
            )

B, H, W = 2, 8, 10
PSI0 = 0.01 ** 0.4  # ψ(0)


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))


def _psi(x):
    return (np.abs(x) + 0.01) ** 0.4


# ------------------------------------------------------------------------------------------------ references


def census_ref(img: np.ndarray, r: int = 3) -> np.ndarray:
    """3×H×W image → (2r+1)²×H×W soft census, zero padding, row-major offsets."""
    grey = (0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2]) * 255.0
    h, w = grey.shape
    n = 2 * r + 1
    out = np.zeros((n * n, h, w))
    for y in range(h):
        for x in range(w):
            for k in range(n * n):
                yy, xx = y + k // n - r, x + k % n - r
                nb = grey[yy, xx] if 0 <= yy < h and 0 <= xx < w else 0.0
                d = nb - grey[y, x]
                out[k, y, x] = d / np.sqrt(0.81 + d * d)
    return out


def hamming_ref(t1: np.ndarray, t2: np.ndarray) -> np.ndarray:
    out = np.zeros(t1.shape[1:])
    for k in range(t1.shape[0]):
        sq = (t1[k] - t2[k]) ** 2
        out += sq / (0.1 + sq)
    return out


def census_loss_ref(img1: np.ndarray, img2: np.ndarray, mask: np.ndarray, r: int = 3) -> float:
    num = den = 0.0
    for b in range(img1.shape[0]):
        dist = hamming_ref(census_ref(img1[b], r), census_ref(img2[b], r))
        for y in range(r, img1.shape[2] - r):
            for x in range(r, img1.shape[3] - r):
                num += _psi(dist[y, x]) * mask[b, 0, y, x]
                den += mask[b, 0, y, x]
    return num / den


def ssim_ref(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """H×W channel → H×W clip((1 − SSIM)/2, 0, 1) with 3×3 windows over a reflection-padded image."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ap, bp = np.pad(a, 1, mode="reflect"), np.pad(b, 1, mode="reflect")
    out = np.zeros(a.shape)
    for y in range(a.shape[0]):
        for x in range(a.shape[1]):
            wa, wb = ap[y:y + 3, x:x + 3], bp[y:y + 3, x:x + 3]
            ma, mb = wa.mean(), wb.mean()
            va, vb = ((wa - ma) ** 2).mean(), ((wb - mb) ** 2).mean()
            cov = ((wa - ma) * (wb - mb)).mean()
            s = (2 * ma * mb + c1) * (2 * cov + c2) / ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2))
            out[y, x] = np.clip((1 - s) / 2, 0, 1)
    return out


def smooth_ref(flow: np.ndarray, img: np.ndarray, beta: float = 10.0) -> float:
    bsz, _, h, w = flow.shape
    sx, nx, sy, ny = 0.0, 0, 0.0, 0
    for b in range(bsz):
        for y in range(h):
            for x in range(w):
                if x + 1 < w:
                    gi = np.mean(np.abs(img[b, :, y, x + 1] - img[b, :, y, x]))
                    gw = np.sum(np.abs(flow[b, :, y, x + 1] - flow[b, :, y, x]))
                    sx += np.exp(-beta * gi) * gw
                    nx += 1
                if y + 1 < h:
                    gi = np.mean(np.abs(img[b, :, y + 1, x] - img[b, :, y, x]))
                    gw = np.sum(np.abs(flow[b, :, y + 1, x] - flow[b, :, y, x]))
                    sy += np.exp(-beta * gi) * gw
                    ny += 1
    return sx / nx + sy / ny  # the paper's sum of the x and y terms


def masked_flow_ref(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> float:
    """Σ_p (ψ(Δu) + ψ(Δv))·M / ΣM (exact; the code adds 1e-6 to ΣM, hence rel=1e-7 comparisons)."""
    num = den = 0.0
    for b in range(pred.shape[0]):
        for y in range(pred.shape[2]):
            for x in range(pred.shape[3]):
                m = mask[b, 0, y, x]
                num += (_psi(target[b, 0, y, x] - pred[b, 0, y, x]) + _psi(target[b, 1, y, x] - pred[b, 1, y, x])) * m
                den += m
    return num / den


def _images(seed: int = 0, lo: float = 0.0, hi: float = 1.0):
    rng = _rng(seed)
    return rng.uniform(lo, hi, (B, 3, H, W)), rng.uniform(lo, hi, (B, 3, H, W))


def _mask(seed: int = 1, p: float = 0.7) -> np.ndarray:
    return (_rng(seed).uniform(size=(B, 1, H, W)) < p).astype(np.float64)


# ------------------------------------------------------------------------------------------------ tests


def test_robust_matches_formula():
    x = _rng(3).normal(size=(4, 5)) * 3
    np.testing.assert_allclose(robust(_t(x)).numpy(), (np.abs(x) + 0.01) ** 0.4, rtol=1e-12)
    np.testing.assert_allclose(robust(_t(x), eps=0.1, q=0.5).numpy(), (np.abs(x) + 0.1) ** 0.5, rtol=1e-12)


def test_census_transform_and_soft_hamming_match_reference():
    a, b = _images(0)
    t1, t2 = census_transform(_t(a)), census_transform(_t(b))
    assert t1.shape == (B, 49, H, W)
    for i in range(B):
        ra, rb = census_ref(a[i]), census_ref(b[i])
        np.testing.assert_allclose(t1[i].numpy(), ra, atol=1e-10)
        np.testing.assert_allclose(soft_hamming(t1, t2)[i, 0].numpy(), hamming_ref(ra, rb), atol=1e-9)
    assert soft_hamming(t1, t2).shape == (B, 1, H, W)


def test_census_transform_other_radius():
    a, _ = _images(4)
    t = census_transform(_t(a), max_distance=1)
    assert t.shape == (B, 9, H, W)
    np.testing.assert_allclose(t[1].numpy(), census_ref(a[1], r=1), atol=1e-10)


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_census_neighbours_are_exactly_the_shifted_grey_pixels(device):
    """float32, on every device: channel k is d = g(y+dy, x+dx) − g(y, x) bit for bit (zero outside the image), as
    the paper's census compares exact neighbours; a one-hot conv2d ran in TF32 on CUDA and shifted them."""
    a, _ = _images(5)
    img = torch.from_numpy(a.astype(np.float32)).to(device)
    t = census_transform(img, max_distance=3)
    g = (img[:, 0:1] * 0.299 + img[:, 1:2] * 0.587 + img[:, 2:3] * 0.114) * 255.0
    padded = torch.zeros(B, 1, H + 6, W + 6, device=device)
    padded[:, :, 3:3 + H, 3:3 + W] = g
    for k in range(49):
        dy, dx = divmod(k, 7)
        d = padded[:, :, dy:dy + H, dx:dx + W] - g
        assert torch.equal(t[:, k:k + 1], d / torch.sqrt(0.81 + d * d)), k


def test_census_loss_with_mask_matches_reference():
    a, b = _images(0)
    m = _mask(1)
    got = census_loss(_t(a), _t(b), _t(m)).item()
    assert got == pytest.approx(census_loss_ref(a, b, m), rel=1e-6)


def test_census_loss_float32_close_to_float64():
    a, b = _images(5)
    m = _mask(6)
    got = census_loss(_t(a).float(), _t(b).float(), _t(m).float()).item()
    assert got == pytest.approx(census_loss_ref(a, b, m), rel=1e-4)


def test_census_loss_ignores_a_brightness_offset():
    a, b = _images(2, 0.0, 0.8)
    m = np.ones((B, 1, H, W))
    base = census_loss(_t(a), _t(b), _t(m)).item()
    shifted = census_loss(_t(a + 0.1), _t(b + 0.1), _t(m)).item()
    assert shifted == pytest.approx(base, rel=1e-9)
    assert base > 2 * PSI0  # the two images differ, so the loss is well above its minimum


def test_census_loss_is_minimal_for_identical_images():
    a, _ = _images(7)
    m = np.ones((B, 1, H, W))
    # soft Hamming distance 0 → ψ(0) = ε^q, the loss's minimum
    assert census_loss(_t(a), _t(a), _t(m)).item() == pytest.approx(PSI0, rel=1e-5)


def test_ssim_loss_matches_reference():
    a, b = _images(8)
    m = _mask(9)
    per_pixel = np.zeros((B, 1, H, W))
    for i in range(B):
        per_pixel[i, 0] = np.mean([ssim_ref(a[i, c], b[i, c]) for c in range(3)], axis=0)
    expected = (per_pixel * m).sum() / m.sum()
    assert ssim_loss(_t(a), _t(b), _t(m)).item() == pytest.approx(expected, rel=1e-6)
    assert ssim_loss(_t(a), _t(a), _t(m)).item() == pytest.approx(0.0, abs=1e-9)


def test_brightness_loss_matches_reference():
    a, b = _images(10)
    m = _mask(11)
    per_pixel = _psi(a - b).mean(axis=1, keepdims=True)
    expected = (per_pixel * m).sum() / m.sum()
    assert brightness_loss(_t(a), _t(b), _t(m)).item() == pytest.approx(expected, rel=1e-6)


def test_photometric_dispatch_and_unknown_kind():
    a, b = _images(12)
    m = _t(_mask(13))
    assert photometric_loss("census", _t(a), _t(b), m) == census_loss(_t(a), _t(b), m)
    assert photometric_loss("ssim", _t(a), _t(b), m) == ssim_loss(_t(a), _t(b), m)
    assert photometric_loss("brightness", _t(a), _t(b), m) == brightness_loss(_t(a), _t(b), m)
    with pytest.raises(ConfigError) as err:
        photometric_loss("l1", _t(a), _t(b), m)
    for kind in PHOTOMETRIC_KINDS:
        assert kind in str(err.value)
    assert "'l1'" in str(err.value)


def test_smoothness_matches_reference():
    rng = _rng(14)
    flow = rng.normal(size=(B, 2, H, W)) * 2
    img = rng.uniform(size=(B, 3, H, W)) * 0.3
    assert smoothness_loss(_t(flow), _t(img)).item() == pytest.approx(smooth_ref(flow, img), rel=1e-9)
    assert smoothness_loss(_t(flow), _t(img), beta=3.0).item() == pytest.approx(smooth_ref(flow, img, 3.0), rel=1e-9)


def test_smoothness_sums_the_x_and_y_terms_by_hand():
    """Flow u = x on a flat image: |∂x u| = 1 at every x-difference, 0 in y, so Lsmo = 1 + 0 (an average gave ½);
    adding v = y gives 1 + 1 = 2."""
    img = np.zeros((1, 3, 4, 5))
    y, x = np.mgrid[0:4, 0:5].astype(np.float64)
    flow = np.stack([x, np.zeros_like(x)])[None]
    assert smoothness_loss(_t(flow), _t(img)).item() == pytest.approx(1.0)
    flow = np.stack([x, y])[None]
    assert smoothness_loss(_t(flow), _t(img)).item() == pytest.approx(2.0)


def test_smoothness_of_constant_flow_is_zero_and_edges_discount():
    img = np.zeros((1, 3, H, W))
    img[..., W // 2:] = 1.0  # a vertical edge
    flow = np.zeros((1, 2, H, W))
    flow[:, 0, :, W // 2:] = 5.0  # the flow jumps at the edge
    assert smoothness_loss(_t(np.ones((1, 2, H, W))), _t(img)).item() == 0.0
    at_edge = smoothness_loss(_t(flow), _t(img)).item()
    flat = smoothness_loss(_t(flow), _t(np.zeros_like(img))).item()
    assert at_edge == pytest.approx(flat * np.exp(-10.0), rel=1e-9)


def test_distillation_matches_reference():
    rng = _rng(15)
    s, t = rng.normal(size=(B, 2, H, W)), rng.normal(size=(B, 2, H, W))
    conf = _mask(16)
    student = _t(s).requires_grad_(True)
    loss = distillation_loss(student, _t(t), _t(conf))
    assert loss.item() == pytest.approx(masked_flow_ref(s, t, conf), rel=1e-7)
    loss.backward()
    # no gradient on pixels the teacher is not confident about
    assert torch.all(student.grad * (1 - _t(conf)) == 0)


def test_occlusion_distillation_matches_reference():
    rng = _rng(17)
    s, t = rng.normal(size=(B, 2, H, W)), rng.normal(size=(B, 2, H, W))
    occ_s, occ_t = _mask(18, 0.5), _mask(19, 0.5)
    o_prime = np.clip(occ_s - occ_t, 0, 1)  # hallucinated: occluded for the student only
    got = occlusion_distillation_loss(_t(s), _t(t), _t(occ_s), _t(occ_t)).item()
    assert got == pytest.approx(masked_flow_ref(s, t, o_prime), rel=1e-7)


def test_supervised_matches_reference():
    rng = _rng(20)
    p, g = rng.normal(size=(B, 2, H, W)), rng.normal(size=(B, 2, H, W))
    valid = _mask(21)
    assert supervised_loss(_t(p), _t(g), _t(valid)).item() == pytest.approx(masked_flow_ref(p, g, valid), rel=1e-7)
    assert supervised_loss(_t(p), _t(g)).item() == pytest.approx(masked_flow_ref(p, g, np.ones_like(valid)),
                                                                 rel=1e-6)


def test_all_zero_masks_give_zero_not_nan():
    a, b = _images(22)
    zero = torch.zeros(B, 1, H, W, dtype=torch.float64)
    img1 = _t(a).requires_grad_(True)
    for loss_fn in (census_loss, ssim_loss, brightness_loss):
        loss = loss_fn(img1, _t(b), zero)
        loss.backward()
        assert loss.item() == 0.0 and torch.isfinite(img1.grad).all()
    flow = torch.randn(B, 2, H, W, dtype=torch.float64, requires_grad=True)
    target = torch.randn(B, 2, H, W, dtype=torch.float64)
    ones = torch.ones_like(zero)
    losses = [
        distillation_loss(flow, target, zero),
        occlusion_distillation_loss(flow, target, ones, ones),  # O' = clip(1 − 1) = 0 everywhere
        occlusion_distillation_loss(flow, target, zero, zero),
        supervised_loss(flow, target, zero),
    ]
    for loss in losses:
        assert loss.item() == 0.0
    sum(losses).backward()
    assert torch.isfinite(flow.grad).all()


def test_shape_errors_name_the_shapes():
    with pytest.raises(ValueError, match=r"\(2, 1, 8, 10\)"):
        census_loss(torch.zeros(2, 3, 8, 10), torch.zeros(2, 1, 8, 10), torch.ones(2, 1, 8, 10))
    with pytest.raises(ValueError, match=r"\(2, 1, 8, 9\)"):
        brightness_loss(torch.zeros(2, 3, 8, 10), torch.zeros(2, 3, 8, 10), torch.ones(2, 1, 8, 9))
    with pytest.raises(ValueError, match=r"\(2, 3, 8, 10\)"):
        distillation_loss(torch.zeros(2, 3, 8, 10), torch.zeros(2, 3, 8, 10), torch.ones(2, 1, 8, 10))
    with pytest.raises(ValueError, match=r"\(2, 2, 4, 5\)"):
        smoothness_loss(torch.zeros(2, 2, 4, 5), torch.zeros(2, 3, 8, 10))


# ------------------------------------------------------------------------------------------------ teacher loss


def _shifted_pair(shift: int = 2, h: int = 16, w: int = 20, seed: int = 23):
    """I2(x) = I1(x − shift): forward flow +shift, backward −shift; the last ``shift`` columns leave the frame."""
    wide = _rng(seed).uniform(size=(1, 3, h, w + shift))
    img1 = torch.from_numpy(wide[..., shift:]).float()
    img2 = torch.from_numpy(wide[..., :w]).float()
    flow_fw = torch.zeros(1, 2, h, w)
    flow_fw[:, 0] = float(shift)
    return img1, img2, flow_fw, -flow_fw


def test_teacher_loss_on_an_exact_translation_masks_the_out_of_frame_strip():
    img1, img2, flow_fw, flow_bw = _shifted_pair(2)
    total, terms = teacher_loss(img1, img2, flow_fw, flow_bw, photometric="brightness")
    # every non-occluded pixel matches exactly: each direction costs ψ(0); constant flow has no smoothness cost
    assert terms["photo_fw"].item() == pytest.approx(PSI0, rel=1e-4)
    assert terms["photo_bw"].item() == pytest.approx(PSI0, rel=1e-4)
    assert terms["smoothness"].item() == 0.0
    assert total.item() == pytest.approx(2 * PSI0, rel=1e-4)
    assert terms["occ_fw"][0, 0, :, -2:].all() and terms["occ_fw"][0, 0, :, :-2].sum() == 0
    assert terms["occ_bw"][0, 0, :, :2].all() and terms["occ_bw"][0, 0, :, 2:].sum() == 0
    # warm-up (all pixels): the strip compares against zero padding, so the loss rises
    warm, _ = teacher_loss(img1, img2, flow_fw, flow_bw, photometric="brightness", use_occlusion=False)
    assert warm.item() > total.item() + 1e-3


def test_teacher_loss_combines_terms_with_the_smooth_weight():
    img1, img2, flow_fw, flow_bw = _shifted_pair(1)
    flow_fw = flow_fw + 0.3 * torch.randn(flow_fw.shape, generator=torch.Generator().manual_seed(0))
    for kind in PHOTOMETRIC_KINDS:
        total, terms = teacher_loss(img1, img2, flow_fw, flow_bw, photometric=kind, smooth_weight=0.25)
        assert total.item() == pytest.approx(terms["photometric"].item() + 0.25 * terms["smoothness"].item(),
                                             rel=1e-6)
        assert terms["photometric"].item() == pytest.approx(
            terms["photo_fw"].item() + terms["photo_bw"].item(), rel=1e-6)
    with pytest.raises(ConfigError, match="census"):
        teacher_loss(img1, img2, flow_fw, flow_bw, photometric="sad")


@pytest.mark.parametrize("use_occlusion", [True, False])
def test_teacher_loss_gradient_on_the_flow_is_finite_and_nonzero(use_occlusion):
    img1, img2, flow_fw, flow_bw = _shifted_pair(2)
    gen = torch.Generator().manual_seed(1)
    fw = (flow_fw + 0.5 * torch.randn(flow_fw.shape, generator=gen)).requires_grad_(True)
    bw = (flow_bw + 0.5 * torch.randn(flow_bw.shape, generator=gen)).requires_grad_(True)
    total, _ = teacher_loss(img1, img2, fw, bw, use_occlusion=use_occlusion)
    total.backward()
    for g in (fw.grad, bw.grad):
        assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_multiscale_teacher_loss_levels_weights_and_gradient():
    img1, img2, flow_fw, flow_bw = _shifted_pair(2, h=16, w=20)
    gen = torch.Generator().manual_seed(2)
    sizes = [(16, 20), (8, 10), (4, 5)]
    fws = [torch.randn(1, 2, *s, generator=gen).requires_grad_(True) for s in sizes]
    bws = [torch.randn(1, 2, *s, generator=gen).requires_grad_(True) for s in sizes]
    total, terms = multiscale_teacher_loss(img1, img2, fws, bws, weights=(1.0, 0.5))
    # only the two weighted levels count: total = L(level0) + 0.5·L(level1)
    assert set(k for k in terms if k.startswith("level")) == {"level0", "level1"}
    assert total.item() == pytest.approx(terms["level0"].item() + 0.5 * terms["level1"].item(), rel=1e-6)
    # the finest level alone equals teacher_loss at full resolution
    finest, _ = teacher_loss(img1, img2, fws[0], bws[0])
    assert terms["level0"].item() == pytest.approx(finest.item(), rel=1e-6)
    total.backward()
    assert fws[0].grad.abs().sum() > 0 and fws[1].grad.abs().sum() > 0
    assert fws[2].grad is None
    assert all(torch.isfinite(f.grad).all() for f in fws[:2] + bws[:2])
    _, default_terms = multiscale_teacher_loss(img1, img2, fws, bws)
    assert {"level0", "level1", "level2"} <= set(default_terms)
    assert terms["occ_fw"].shape == (1, 1, 16, 20)


def test_multiscale_teacher_loss_rejects_bad_weights_and_lists():
    img1, img2, flow_fw, flow_bw = _shifted_pair(1)
    with pytest.raises(ConfigError, match="weights"):
        multiscale_teacher_loss(img1, img2, [flow_fw], [flow_bw], weights=(-1.0,))
    with pytest.raises(ValueError, match="1 and 0"):
        multiscale_teacher_loss(img1, img2, [flow_fw], [], weights=(1.0,))


@pytest.mark.parametrize("kind", PHOTOMETRIC_KINDS)
def test_multiscale_teacher_loss_survives_tiny_coarse_levels(kind):
    gen = torch.Generator().manual_seed(3)
    img1, img2 = torch.rand(1, 3, 16, 16, generator=gen), torch.rand(1, 3, 16, 16, generator=gen)
    fws = [torch.randn(1, 2, s, s, generator=gen).requires_grad_(True) for s in (16, 8, 4, 2, 1)]
    total, _ = multiscale_teacher_loss(img1, img2, fws, [f.detach() for f in fws], weights=(1, 1, 1, 1, 1),
                                       photometric=kind)
    total.backward()
    assert torch.isfinite(total) and all(torch.isfinite(f.grad).all() for f in fws)


def test_collapse_guard_drops_the_mask_of_an_all_occluded_sample():
    from distillflow.tasks.method.losses import guard_collapse, teacher_loss

    occ = torch.zeros(2, 1, 8, 10)
    occ[0] = 1.0                      # sample 0: the fw-bw check says everything is occluded
    occ[1, :, :, :3] = 1.0            # sample 1: 30 % occluded, a plausible mask
    guarded = guard_collapse(occ, 0.5)
    assert guarded[0].sum() == 0 and torch.equal(guarded[1], occ[1])
    assert torch.equal(guard_collapse(occ, None), occ)
    # inconsistent flows (fw = bw = +3 px) are "all occluded": unguarded the photometric loss vanishes,
    # guarded it is the unmasked loss
    g = torch.Generator().manual_seed(0)
    img1, img2 = torch.rand(1, 3, 16, 20, generator=g), torch.rand(1, 3, 16, 20, generator=g)
    flow = torch.full((1, 2, 16, 20), 3.0)
    unguarded, _ = teacher_loss(img1, img2, flow, flow, smooth_weight=0.0, max_occluded=None)
    guarded_loss, _ = teacher_loss(img1, img2, flow, flow, smooth_weight=0.0)
    warmup, _ = teacher_loss(img1, img2, flow, flow, smooth_weight=0.0, use_occlusion=False)
    assert float(unguarded) == 0.0
    assert torch.allclose(guarded_loss, warmup)


def test_the_logged_occlusion_share_is_the_checks_and_the_dropped_masks_are_counted():
    from distillflow.tasks.method.losses import multiscale_teacher_loss, teacher_loss

    g = torch.Generator().manual_seed(0)
    img1, img2 = torch.rand(2, 3, 16, 20, generator=g), torch.rand(2, 3, 16, 20, generator=g)
    # sample 0: fw = bw = +3 px disagree everywhere (all occluded, its masks dropped); sample 1: zero flows agree
    flow = torch.zeros(2, 2, 16, 20)
    flow[0] = 3.0
    _, terms = teacher_loss(img1, img2, flow, flow)
    assert float(terms["occ_fraction"]) == pytest.approx(0.5)  # the check's share, not the guarded maps' (0)
    assert float(terms["occ_dropped"]) == pytest.approx(0.5)   # 2 of the 4 maps (both directions of sample 0)
    assert float(terms["occ_fw"].sum()) == 0.0                 # what the loss applied
    _, unguarded = teacher_loss(img1, img2, flow, flow, max_occluded=None)
    assert float(unguarded["occ_dropped"]) == 0.0 and float(unguarded["occ_fraction"]) == pytest.approx(0.5)
    pyramid = [flow, flow[:, :, ::2, ::2] / 2]
    _, ms = multiscale_teacher_loss(img1, img2, pyramid, pyramid, weights=(1.0, 0.5))
    assert float(ms["occ_fraction"]) == pytest.approx(0.5) and float(ms["occ_dropped"]) == pytest.approx(0.5)


def test_brightness_ssim_is_the_sum_of_both_losses():
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(1, 3, 12, 14, generator=g), torch.rand(1, 3, 12, 14, generator=g)
    mask = torch.ones(1, 1, 12, 14)
    both = photometric_loss("brightness+ssim", a, b, mask)
    assert both.item() == pytest.approx((brightness_loss(a, b, mask) + ssim_loss(a, b, mask)).item(), rel=1e-6)
    assert both.item() > max(brightness_loss(a, b, mask).item(), ssim_loss(a, b, mask).item())



def test_the_students_levels_are_its_own_key():
    """The student's distillation levels follow student.level_weights, not the teachers': with 2 teacher levels and
    the student's default it is the full-resolution Ldis alone; with student levels (1, ½) the half-resolution Ldis on
    the confidence-weighted targets is added at ½."""
    from distillflow.tasks.config import load_config
    from distillflow.tasks.training.stages import StudentObjective
    from distillflow.tasks.training.train import confidence_weighted_downsample

    g = torch.Generator().manual_seed(3)
    full, half = torch.randn(2, 2, 8, 12, generator=g), torch.randn(2, 2, 4, 6, generator=g)

    class Fixed(torch.nn.Module):
        """Returns the same two-level pyramid for any input pair (forward, then backward batch)."""

        def forward(self, a, b):
            return [full, half]

    batch = {"img1": torch.rand(1, 3, 8, 12, generator=g), "img2": torch.rand(1, 3, 8, 12, generator=g),
             "flow_fw": torch.randn(1, 2, 8, 12, generator=g), "flow_bw": torch.randn(1, 2, 8, 12, generator=g),
             "conf_fw": (torch.rand(1, 1, 8, 12, generator=g) > 0.3).float(),
             "conf_bw": (torch.rand(1, 1, 8, 12, generator=g) > 0.3).float()}
    fw, bw = [full[:1], half[:1]], [full[1:], half[1:]]
    at_full = distillation_loss(fw[0], batch["flow_fw"], batch["conf_fw"]) + distillation_loss(
        bw[0], batch["flow_bw"], batch["conf_bw"])
    coarse = sum(distillation_loss(f[1], *confidence_weighted_downsample(batch[flow], batch[conf], (4, 6)))
                 for f, flow, conf in ((fw, "flow_fw", "conf_fw"), (bw, "flow_bw", "conf_bw")))
    dis = {}
    for name, student_levels in (("default", []), ("two", ["student.level_weights=[1.0, 0.5]"])):
        cfg = load_config(preset="tiny", overrides=["teacher.level_weights=[1.0, 0.5]", *student_levels])
        _, terms = StudentObjective(cfg, stream=None, seed=0).loss(Fixed(), batch, step=0)
        dis[name] = float(terms["dis"])
    assert dis["default"] == pytest.approx(float(at_full), rel=1e-6)
    assert dis["two"] == pytest.approx(float(at_full + 0.5 * coarse), rel=1e-6)
    assert dis["two"] > dis["default"] * 1.05


def test_the_teachers_levels_after_the_warm_up_are_their_own_key():
    """teacher.level_weights_after_warmup: the warm-up trains teacher.level_weights, the occlusion-aware phase after
    it the other weights (here the full-resolution flow alone); unset, level_weights hold throughout; set, it is
    hashed, unset it keeps the teachers' hash."""
    from distillflow.tasks.config import _strip, config_hash, load_config, to_dict
    from distillflow.tasks.training.stages import TeacherObjective

    g = torch.Generator().manual_seed(5)
    pyramid = [torch.randn(2, 2, 16, 24, generator=g) * 2, torch.randn(2, 2, 8, 12, generator=g)]

    class Fixed(torch.nn.Module):
        """Returns the same two-level pyramid for any input pair (forward, then backward batch)."""

        def forward(self, a, b):
            return pyramid

    batch = {"img1": torch.rand(1, 3, 16, 24, generator=g), "img2": torch.rand(1, 3, 16, 24, generator=g)}
    fw, bw = [f[:1] for f in pyramid], [f[1:] for f in pyramid]

    def direct(weights, occlusion):
        total, _ = multiscale_teacher_loss(batch["img1"], batch["img2"], fw, bw, weights=weights,
                                           use_occlusion=occlusion, max_occluded=0.5)
        return float(total)

    two = ["teacher.level_weights=[1.0, 0.5]", "teacher.steps=10", "teacher.warmup_fraction=0.5"]
    cfgs = {name: load_config(preset="tiny", overrides=two + extra)
            for name, extra in (("unset", []), ("after", ["teacher.level_weights_after_warmup=[1.0]"]))}
    for name, cfg in cfgs.items():
        objective = TeacherObjective(cfg, data=None, seed=0)
        warm, _ = objective.loss(Fixed(), batch, step=4)
        late, _ = objective.loss(Fixed(), batch, step=5)
        assert float(warm) == pytest.approx(direct([1.0, 0.5], False), rel=1e-6)
        assert float(late) == pytest.approx(direct([1.0, 0.5] if name == "unset" else [1.0], True), rel=1e-6)
    assert direct([1.0, 0.5], True) > direct([1.0], True) * 1.05  # the coarse level is a visible share
    assert config_hash(cfgs["after"], section="teacher") != config_hash(cfgs["unset"], section="teacher")
    assert "level_weights_after_warmup" not in _strip(to_dict(cfgs["unset"]))["teacher"]


def test_coarse_student_targets_are_confidence_weighted():
    """A 2×2 block with flows 4, 4, 4 (confident) and 100 (unconfident) downsamples to 4·½ = 2 px at half resolution
    (an area average over all four would give 14.25·½); a block with one confident pixel of four is unconfident."""
    from distillflow.tasks.training.train import confidence_weighted_downsample

    flow = torch.full((1, 2, 2, 4), 4.0)
    flow[0, :, 1, 1] = 100.0
    conf = torch.ones(1, 1, 2, 4)
    conf[0, 0, 1, 1] = 0.0
    conf[0, 0, :, 2:] = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    target, m = confidence_weighted_downsample(flow, conf, (1, 2))
    assert target[0, :, 0, 0].tolist() == pytest.approx([2.0, 2.0])
    assert m[0, 0, 0].tolist() == [1.0, 0.0]
    with pytest.raises(ValueError, match=r"\(1, 2, 2, 4\).*\(1, 2, 2, 4\)"):
        confidence_weighted_downsample(flow, flow, (1, 2))
