"""Flow networks: parameter counts, output shapes at real benchmark sizes, gradients, input checks, registry."""

from __future__ import annotations

import math

import pytest
import torch

from distillflow import models
from distillflow.models import ARCHS, PUBLISHED_PARAMS, build_model, count_parameters, resize_flow, warp

SMALL = 0.25  # width for the shape / gradient tests


def conv_params(c_in: int, c_out: int, k: int) -> int:
    """Weights plus biases of a k×k convolution."""
    return c_in * c_out * k * k + c_out


def irr_pwc_formula() -> int:
    """IRR-PWC flow branch counted by hand: pyramid, 1×1 convs, one dense decoder, one context network."""
    chans = [16, 32, 64, 96, 128, 192]
    total, c_in = 0, 3
    for c in chans:  # two 3×3 convs per level, the first with stride 2
        total += conv_params(c_in, c, 3) + conv_params(c, c, 3)
        c_in = c
    total += sum(conv_params(c, 32, 1) for c in chans[1:])
    n = 81 + 32 + 2  # cost volume, reduced f1, flow
    for c in (128, 128, 96, 64, 32):
        total += conv_params(n, c, 3)
        n += c
    total += conv_params(n, 2, 3)
    ctx = [n + 2, 128, 128, 128, 96, 64, 32, 2]
    total += sum(conv_params(a, b, 3) for a, b in zip(ctx[:-1], ctx[1:]))
    return total


@pytest.fixture(scope="module")
def small_models():
    """One small-width instance of every arch, in eval mode."""
    torch.manual_seed(0)
    return {arch: build_model(arch, width=SMALL).eval() for arch in ARCHS}


def test_exports_and_archs():
    assert models.ARCHS == ("irr_pwc", "pwc", "flownets", "flownetc")
    for name in ("warp", "cost_volume", "cost_volume_loop", "build_model", "irr_pwc", "pwc_net", "flownet_s",
                 "flownet_c", "count_parameters", "IRRPWC", "PWCNet", "FlowNetS", "FlowNetC", "FlowNet"):
        assert hasattr(models, name), name
    assert isinstance(models.irr_pwc(width=SMALL), models.IRRPWC)
    assert isinstance(models.pwc_net(width=SMALL), models.PWCNet)
    assert isinstance(models.flownet_s(width=SMALL), models.FlowNetS)
    assert isinstance(models.flownet_c(width=SMALL), models.FlowNetC)


def test_parameter_counts_at_full_width():
    counts = {arch: count_parameters(build_model(arch)) for arch in ARCHS}
    for arch in ("pwc", "flownets", "flownetc"):
        assert abs(counts[arch] / PUBLISHED_PARAMS[arch] - 1) < 0.10, (arch, counts[arch])
    # documented target: the published 6.36 M includes occlusion heads that DistillFlow does not use
    assert counts["irr_pwc"] == irr_pwc_formula()
    assert 3.2e6 < counts["irr_pwc"] < 3.5e6


def test_width_shrinks_every_model():
    for arch in ARCHS:
        full, half = count_parameters(build_model(arch)), count_parameters(build_model(arch, width=0.5))
        assert 0.2 < half / full < 0.35, arch  # ~width² for conv-dominated nets


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("size", [(375, 1242), (436, 1024)])
def test_benchmark_sizes_give_input_sized_flow(small_models, arch, size):
    h, w = size
    g = torch.Generator().manual_seed(1)
    img1, img2 = torch.rand(1, 3, h, w, generator=g), torch.rand(1, 3, h, w, generator=g)
    with torch.no_grad():
        flows = small_models[arch](img1, img2)
    assert flows[0].shape == (1, 2, h, w)
    assert [tuple(f.shape[-2:]) for f in flows[1:]] == [(math.ceil(h / s), math.ceil(w / s))
                                                        for s in (4, 8, 16, 32, 64)]
    assert all(torch.isfinite(f).all() for f in flows)
    assert flows[0].abs().max() < 10  # near-zero last layers: an untrained net predicts small flow


@pytest.mark.parametrize("arch", ARCHS)
def test_full_resolution_flow_is_scaled_upsampling_of_quarter(small_models, arch):
    g = torch.Generator().manual_seed(2)
    img1, img2 = torch.rand(1, 3, 128, 192, generator=g), torch.rand(1, 3, 128, 192, generator=g)
    with torch.no_grad():
        flows = small_models[arch](img1, img2)
    up = torch.nn.functional.interpolate(flows[1], scale_factor=4, mode="bilinear", align_corners=False) * 4
    torch.testing.assert_close(flows[0], up)


@pytest.mark.parametrize("arch", ARCHS)
def test_batch_elements_are_independent(small_models, arch):
    g = torch.Generator().manual_seed(3)
    img1, img2 = torch.rand(2, 3, 70, 100, generator=g), torch.rand(2, 3, 70, 100, generator=g)
    with torch.no_grad():
        both = small_models[arch](img1, img2)
        one = small_models[arch](img1[1:], img2[1:])
    for a, b in zip(both, one):
        torch.testing.assert_close(a[1:], b, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("arch", ARCHS)
def test_photometric_loss_through_warp_reaches_every_parameter(arch):
    torch.manual_seed(4)
    model = build_model(arch, width=SMALL)
    img1, img2 = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    flows = model(img1, img2)
    warped, valid = warp(img2, flows[0])
    loss = ((warped - img1).abs() * valid).mean() + sum(f.abs().mean() for f in flows[1:])
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("arch", ARCHS)
def test_hparams_rebuild_the_same_network(small_models, arch):
    model = small_models[arch]
    assert model.arch == arch and model.hparams["width"] == SMALL
    clone = build_model(model.arch, **model.hparams)
    clone.load_state_dict(model.state_dict())
    x1, x2 = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(clone(x1, x2)[0], model(x1, x2)[0])


@pytest.mark.parametrize("arch", ARCHS)
def test_bad_inputs_raise_value_error_naming_the_shape(small_models, arch):
    model = small_models[arch]
    small = model.min_size - 1
    with pytest.raises(ValueError, match=rf"\(1, 3, {small}, 100\)"):
        model(torch.zeros(1, 3, small, 100), torch.zeros(1, 3, small, 100))
    with pytest.raises(ValueError, match=r"\(1, 3, 64, 64\).*\(1, 3, 64, 65\)"):
        model(torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 65))
    with pytest.raises(ValueError, match=r"\(1, 1, 64, 64\)"):
        model(torch.zeros(1, 1, 64, 64), torch.zeros(1, 1, 64, 64))
    with torch.no_grad():  # exactly min_size is accepted
        flows = model(torch.zeros(1, 3, model.min_size, model.min_size), torch.zeros(1, 3, model.min_size,
                                                                                     model.min_size))
    assert flows[0].shape == (1, 2, model.min_size, model.min_size)


def test_build_model_rejects_unknown_arch_and_bad_width():
    with pytest.raises(ValueError) as err:
        build_model("raft")
    assert "raft" in str(err.value) and all(arch in str(err.value) for arch in ARCHS)
    for bad in (0, -1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="width"):
            build_model("irr_pwc", width=bad)


def test_resize_flow_scales_vectors_per_axis():
    flow = torch.empty(1, 2, 4, 6)
    flow[:, 0], flow[:, 1] = 1.5, -2.0
    out = resize_flow(flow, (12, 12))  # ×3 vertically, ×2 horizontally
    torch.testing.assert_close(out[:, 0], torch.full((1, 12, 12), 3.0))
    torch.testing.assert_close(out[:, 1], torch.full((1, 12, 12), -6.0))


def test_flownet_flow_upsamplers_start_as_doubling_bilinear():
    model = build_model("flownets", width=SMALL)
    flow = torch.empty(1, 2, 5, 7)
    flow[:, 0], flow[:, 1] = 0.7, -1.1
    with torch.no_grad():
        up = model.decoder.upflows[0](flow)
    assert up.shape == (1, 2, 10, 14)
    torch.testing.assert_close(up[0, 0, 1:-1, 1:-1], torch.full((8, 12), 1.4))
    torch.testing.assert_close(up[0, 1, 1:-1, 1:-1], torch.full((8, 12), -2.2))


@pytest.mark.parametrize("levels", [3, 4, 5])
def test_irr_pwc_with_fewer_levels_pads_to_its_coarsest_stride_and_counts_fewer_parameters(levels):
    torch.manual_seed(0)
    full = build_model("irr_pwc", width=SMALL)
    model = build_model("irr_pwc", width=SMALL, levels=levels).eval()
    assert model.multiple == 2 ** levels and model.hparams["levels"] == levels
    assert count_parameters(model) < count_parameters(full)
    x1, x2 = torch.rand(2, 3, 56, 80), torch.rand(2, 3, 56, 80)
    with torch.no_grad():
        out = model(x1, x2)
    assert out[0].shape == (2, 2, 56, 80) and len(out) == 1 + levels - 1  # full, then 1/4 .. 1/2^levels
    assert [f.shape[-2:] for f in out[1:]] == [torch.Size((-(-56 // 2 ** k), -(-80 // 2 ** k)))
                                              for k in range(2, levels + 1)]
    clone = build_model("irr_pwc", **model.hparams)  # the hparams rebuild the same network
    clone.load_state_dict(model.state_dict())


def test_irr_pwc_levels_outside_three_to_six_are_refused():
    for bad in (2, 7):
        with pytest.raises(ValueError, match="levels must be one of"):
            build_model("irr_pwc", width=SMALL, levels=bad)
