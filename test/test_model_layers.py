"""Model building blocks: seam-free ERP conv, depth sampling, correlation pyramid, convex upsampling,
and the voxel-wise products that replace full-size temporaries."""

from __future__ import annotations

import pytest
import torch

from freeomnimvs_ros.core.model import CorrPyramid, ErpConv2d, convex_upsample, sample_depth
from freeomnimvs_ros.core.model.context import ErpContextNet, ViewSymmetricFuser
from freeomnimvs_ros.core.model.corr import _k_largest, _sample_window
from freeomnimvs_ros.core.model.layers import (
    Conv1x1, InstanceNorm, circular_pad_width, erp_cat, erp_convs_on_one_input, pointwise_mlp, sum_of_products,
)
from freeomnimvs_ros.core.model.update import ConvGRU
from freeomnimvs_ros.core.model.update import UpdateBlock

torch.set_num_threads(1)


def test_erp_conv_commutes_with_longitude_roll_and_not_zero_padded():
    torch.manual_seed(0)
    conv = ErpConv2d(3, 4, 3, dilation=2)
    x = torch.randn(1, 3, 6, 16)
    for s in (1, 5, -3):
        torch.testing.assert_close(conv(x.roll(s, dims=-1)), conv(x).roll(s, dims=-1), atol=1e-6, rtol=0)
    zero_padded = torch.nn.functional.conv2d(x, conv.weight, conv.bias, padding=2, dilation=2)
    assert not torch.allclose(zero_padded.roll(3, -1), torch.nn.functional.conv2d(
        x.roll(3, -1), conv.weight, conv.bias, padding=2, dilation=2), atol=1e-4)
    # interior columns equal a plain conv; latitude is zero padded
    torch.testing.assert_close(conv(x)[..., 2:-2], zero_padded[..., 2:-2], atol=1e-6, rtol=0)


def test_erp_blocks_commute_with_roll():
    torch.manual_seed(1)
    net = ErpContextNet(6, 8, 8).eval()
    x = torch.randn(1, 6, 4, 16)
    (cz, _, _), ctx = net(x)
    (cz2, _, _), ctx2 = net(x.roll(2, dims=-1))
    torch.testing.assert_close(ctx2, ctx.roll(2, dims=-1), atol=1e-5, rtol=0)
    torch.testing.assert_close(cz2, cz.roll(2, dims=-1), atol=1e-5, rtol=0)
    block = UpdateBlock(corr_channels=6, volume_context=4, context_channels=8, hidden=8)
    gates, ctx2d = tuple(torch.randn(1, 8, 4, 16) for _ in range(3)), torch.randn(1, 8, 4, 16)
    biases = block.step_biases(gates, ctx2d)
    rolled_biases = block.step_biases(tuple(g.roll(3, dims=-1) for g in gates), ctx2d.roll(3, dims=-1))
    for a, b in zip(rolled_biases, biases):
        torch.testing.assert_close(a, b.roll(3, dims=-1), atol=1e-5, rtol=0)
    args = [torch.randn(1, 8, 4, 16), biases, torch.randn(1, 6, 4, 16), torch.rand(1, 1, 4, 16), torch.randn(1, 4, 4, 16)]
    h, delta, mask = block(*args)

    def roll(t):
        return tuple(roll(u) for u in t) if isinstance(t, tuple) else t.roll(3, dims=-1)

    h2, delta2, mask2 = block(*[roll(a) for a in args])
    for a, b in ((h2, h), (delta2, delta), (mask2, mask)):
        torch.testing.assert_close(a, b.roll(3, dims=-1), atol=1e-5, rtol=0)


def test_sample_depth_linear_and_zero_outside():
    vol = torch.arange(5.0).view(1, 1, 5, 1, 1).expand(1, 2, 5, 2, 3).contiguous()
    vol[:, 1] *= 10
    d = torch.tensor([0.0, 1.25, 3.5, 4.0, -1.0, 5.0]).view(1, 6, 1, 1).expand(1, 6, 2, 3)
    out = sample_depth(vol, d)
    torch.testing.assert_close(out[0, 0, :, 0, 0], torch.tensor([0.0, 1.25, 3.5, 4.0, 0.0, 0.0]))
    torch.testing.assert_close(out[0, 1, :, 1, 2], torch.tensor([0.0, 12.5, 35.0, 40.0, 0.0, 0.0]))
    # partially outside: linear blend with the zero padding
    half = sample_depth(vol, torch.full((1, 1, 2, 3), 4.5))
    torch.testing.assert_close(half[0, 0, 0], torch.full((2, 3), 2.0))


def test_corr_pyramid_levels_and_window():
    torch.manual_seed(2)
    vol = torch.randn(1, 8, 2, 3)
    pyr = CorrPyramid(vol, levels=3, radius=1)
    assert pyr.num_channels == 9
    d = torch.full((1, 1, 2, 3), 3.0)
    out = pyr.lookup(d)
    assert out.shape == (1, 9, 2, 3)
    torch.testing.assert_close(out[:, 0:3], vol[:, 2:5])  # level 0: bins 2, 3, 4
    pooled = (vol[:, 0::2] + vol[:, 1::2]) / 2  # level 1 bin k covers bins 2k, 2k+1 (centre 2k + 0.5)
    at = (3.0 + 0.5) / 2 - 0.5  # = 1.25
    expect = pooled[:, 1] * 0.75 + pooled[:, 2] * 0.25
    torch.testing.assert_close(out[:, 4], expect)
    assert at == 1.25


@pytest.mark.parametrize("radius", [0, 2, 4])
def test_pyramid_window_is_sample_depth_at_each_offset_with_gradients(radius):
    """The shared-weight window equals sample_depth at centre + k, zeros past both ends included."""
    torch.manual_seed(radius)
    vol = torch.randn(2, 6, 3, 5, dtype=torch.float64, requires_grad=True)
    centre = torch.rand(2, 1, 3, 5, dtype=torch.float64) * 9 - 2  # some windows hang over both ends
    centre[0, 0, 0, :2] = torch.tensor([-0.0, 3.0])  # whole bins
    offsets = torch.arange(-radius, radius + 1, dtype=torch.float64).view(1, -1, 1, 1)
    expected = sample_depth(vol.unsqueeze(1), centre + offsets)[:, 0]
    window = _sample_window(vol, centre, radius)
    torch.testing.assert_close(window, expected, atol=1e-12, rtol=0)
    g = torch.randn_like(window)
    torch.testing.assert_close(torch.autograd.grad(window, vol, g)[0], torch.autograd.grad(expected, vol, g)[0],
                               atol=1e-12, rtol=0)


def test_convex_upsample_is_convex_and_seam_free():
    torch.manual_seed(3)
    x = torch.rand(1, 1, 4, 8) * 5
    mask = torch.randn(1, 36, 4, 8) * 3
    up = convex_upsample(x, mask, 2)
    assert up.shape == (1, 1, 8, 16)
    assert up.min() >= x.min() - 1e-6 and up.max() <= x.max() + 1e-6
    torch.testing.assert_close(convex_upsample(torch.full_like(x, 2.5), mask, 2), torch.full_like(up, 2.5))
    torch.testing.assert_close(convex_upsample(x.roll(1, -1), mask.roll(1, -1), 2), up.roll(2, -1))
    # a one-hot mask on the window centre reproduces nearest upsampling
    onehot = torch.full((1, 9, 2, 2, 4, 8), -1e4)
    onehot[:, 4] = 1e4
    near = convex_upsample(x, onehot.view(1, 36, 4, 8), 2)
    torch.testing.assert_close(near, x.repeat_interleave(2, -1).repeat_interleave(2, -2))


def test_view_symmetric_fuser_masks_and_is_symmetric():
    torch.manual_seed(4)
    fuser = ViewSymmetricFuser(6)
    f = torch.randn(1, 4, 6, 3, 2, 5)
    valid = torch.rand(1, 4, 3, 2, 5) > 0.3
    out, ok = fuser(f, valid)
    out_p, ok_p = fuser(f[:, [3, 1, 0, 2]], valid[:, [3, 1, 0, 2]])
    torch.testing.assert_close(out, out_p, atol=1e-6, rtol=0)
    assert torch.equal(ok, ok_p)
    f2 = f.clone()
    f2[~valid.unsqueeze(2).expand_as(f)] = 1e3  # masked views must not leak in
    torch.testing.assert_close(fuser(f2, valid)[0], out)
    assert torch.isfinite(out).all() and (out[~ok.unsqueeze(1).expand_as(out)] == 0).all()
    mean, _ = ViewSymmetricFuser(6, learned=False)(f, torch.ones_like(valid))
    torch.testing.assert_close(mean, f.mean(dim=1))


@pytest.mark.parametrize("a_shape,b_shape,dim", [
    ((2, 4, 5, 7), (2, 4, 5, 7), 2),  # sum of squares over channels
    ((2, 4, 1, 7), (2, 4, 5, 7), 1),  # per-view weights broadcast over channels, summed over views
    ((3, 5, 6), (3, 5, 6), 1),
])
def test_sum_of_products_equals_one_shot_sum_with_gradients(a_shape, b_shape, dim):
    torch.manual_seed(2)
    a = torch.randn(a_shape, dtype=torch.float64, requires_grad=True)
    b = torch.randn(b_shape, dtype=torch.float64, requires_grad=True)
    out = sum_of_products(a, b, dim)
    ref = (a * b).sum(dim)
    torch.testing.assert_close(out, ref)
    g = torch.randn_like(ref)
    grads = torch.autograd.grad(out, (a, b), g)
    ref_grads = torch.autograd.grad(ref, (a, b), g)
    for got, want in zip(grads, ref_grads):
        torch.testing.assert_close(got, want)


def test_sum_of_products_rejects_mismatched_summed_dim():
    with pytest.raises(ValueError, match="dim 1"):
        sum_of_products(torch.ones(2, 3, 4), torch.ones(2, 1, 4), 1)


@pytest.mark.parametrize("conv", [torch.nn.Conv2d, torch.nn.Conv3d])
def test_pointwise_mlp_matches_the_convs_on_the_grid(conv):
    torch.manual_seed(3)
    mlp = torch.nn.Sequential(conv(6, 3, 1), torch.nn.ReLU(inplace=True), conv(3, 2, 1, bias=False)).double()
    grid = (2, 6, 4, 5) if conv is torch.nn.Conv2d else (2, 6, 3, 4, 5)
    x = torch.randn(grid, dtype=torch.float64, requires_grad=True)
    out = pointwise_mlp(mlp, x.flatten(2))
    ref = mlp(x)
    torch.testing.assert_close(out.view(ref.shape), ref)
    out.sum().backward()
    got = [x.grad] + [p.grad for p in mlp.parameters()]
    x.grad = None
    mlp.zero_grad()
    ref.sum().backward()
    for g, want in zip(got, [x.grad] + [p.grad for p in mlp.parameters()]):
        torch.testing.assert_close(g, want)


def test_pointwise_mlp_rejects_spatial_kernels():
    with pytest.raises(ValueError, match="1x1"):
        pointwise_mlp(torch.nn.Sequential(torch.nn.Conv2d(2, 2, 3)), torch.ones(1, 2, 9))


def test_erp_convs_on_one_input_equal_each_conv_with_gradients():
    torch.manual_seed(4)
    convs = [ErpConv2d(5, 3, 3).double(), ErpConv2d(5, 4, 3).double()]
    x = torch.randn(2, 5, 6, 16, dtype=torch.float64, requires_grad=True)
    outs = erp_convs_on_one_input(convs, x)
    refs = [conv(x) for conv in convs]
    for out, ref in zip(outs, refs):
        torch.testing.assert_close(out, ref)
    g = [torch.randn_like(r) for r in refs]
    params = [x] + [p for conv in convs for p in conv.parameters()]
    got = torch.autograd.grad(outs, params, g)
    want = torch.autograd.grad(refs, params, g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)


def test_erp_convs_on_one_input_rejects_different_geometry():
    with pytest.raises(ValueError, match="does not match"):
        erp_convs_on_one_input([ErpConv2d(5, 3, 3), ErpConv2d(5, 3, 3, dilation=2)], torch.ones(1, 5, 4, 8))


@pytest.mark.parametrize("cin,cout,kernel,dilation,bias", [
    (32, 1, 3, 1, True), (5, 2, 3, 2, False), (4, 1, 1, 1, True), (3, 1, 5, 1, True),
])
def test_erp_conv_to_few_channels_by_taps_equals_the_conv_with_gradients(cin, cout, kernel, dilation, bias):
    """The tap-map path (one product, shifted sums) is the circular-pad conv, values and gradients."""
    torch.manual_seed(cin + cout + kernel)
    conv = ErpConv2d(cin, cout, kernel, dilation=dilation, bias=bias).double()
    x = torch.randn(2, cin, 7, 12, dtype=torch.float64, requires_grad=True)
    by_taps = conv._forward_by_taps(x)
    pad = dilation * (kernel - 1) // 2
    by_conv = torch.nn.Conv2d.forward(conv, circular_pad_width(x, pad))
    torch.testing.assert_close(by_taps, by_conv, atol=1e-12, rtol=0)
    torch.testing.assert_close(conv(x), by_conv, atol=1e-12, rtol=0)  # forward() takes the tap path
    g = torch.randn_like(by_conv)
    params = [x, conv.weight] + ([conv.bias] if bias else [])
    grads_taps = torch.autograd.grad(by_taps, params, g)
    grads_conv = torch.autograd.grad(by_conv, params, g)
    for a, b in zip(grads_taps, grads_conv):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)


def test_conv1x1_is_the_1x1_conv_with_its_parameters_and_gradients():
    torch.manual_seed(3)
    fast = Conv1x1(15, 32).double()
    conv = torch.nn.Conv2d(15, 32, 1).double()
    conv.load_state_dict(fast.state_dict())  # same parameter names and shapes
    x = torch.randn(2, 15, 5, 9, dtype=torch.float64, requires_grad=True)
    torch.testing.assert_close(fast(x), conv(x), atol=1e-12, rtol=0)
    g = torch.randn(2, 32, 5, 9, dtype=torch.float64)
    for a, b in zip(torch.autograd.grad(fast(x), [x, fast.weight, fast.bias], g),
                    torch.autograd.grad(conv(x), [x, conv.weight, conv.bias], g)):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    no_bias = Conv1x1(4, 3, bias=False)
    torch.testing.assert_close(no_bias(x[:, :4].float()), torch.nn.functional.conv2d(x[:, :4].float(), no_bias.weight))


def test_instance_norm_is_instance_norm2d_with_its_parameters_and_gradients():
    torch.manual_seed(4)
    reference = torch.nn.InstanceNorm2d(6, affine=True).double()
    with torch.no_grad():
        reference.weight.uniform_(0.5, 2.0)
        reference.bias.normal_()
    norm = InstanceNorm(6).double()
    norm.load_state_dict(reference.state_dict())  # checkpoints of InstanceNorm2d load unchanged
    x = torch.randn(3, 6, 5, 7, dtype=torch.float64, requires_grad=True) * 3 + 1
    torch.testing.assert_close(norm(x), reference(x), atol=1e-10, rtol=0)
    g = torch.randn(3, 6, 5, 7, dtype=torch.float64)
    for a, b in zip(torch.autograd.grad(norm(x), [x, norm.weight, norm.bias], g),
                    torch.autograd.grad(reference(x), [x, reference.weight, reference.bias], g)):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=0)


@pytest.mark.parametrize("p,k", [(6, 1), (6, 3), (15, 3), (4, 4)])
def test_k_largest_is_topk_values_in_order(p, k):
    torch.manual_seed(p * 10 + k)
    x = torch.randn(2, p, 3, 40)
    x[:, :3, 0, :5] = 0.5  # ties
    x[:, 1:, 1, :5] = -3.0  # out-of-set sentinels
    top = torch.stack(_k_largest(x, k), dim=1)
    assert torch.equal(top, x.topk(k, dim=1).values)


@pytest.mark.parametrize("pad", [0, 1, 2])
def test_erp_cat_is_the_padded_concatenation_with_gradients(pad):
    torch.manual_seed(pad)
    parts = [torch.randn(2, c, 3, 6, dtype=torch.float64, requires_grad=True) for c in (3, 1, 2)]
    out = erp_cat(parts, pad)
    expected = circular_pad_width(torch.cat(parts, dim=1), pad)
    assert torch.equal(out, expected)
    with torch.no_grad():  # the one-pass copy (what inference runs)
        assert torch.equal(erp_cat(parts, pad), expected)
    g = torch.randn_like(out)
    for a, b in zip(torch.autograd.grad(out, parts, g), torch.autograd.grad(expected, parts, g)):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    assert out.is_contiguous()  # training keeps the standard layout
    with torch.no_grad():
        mixed = erp_cat([parts[0].float(), parts[1]], pad)  # dtypes promote as in torch.cat
    assert mixed.dtype == torch.float64


def test_conv_gru_inference_path_reusing_its_input_equals_the_training_path():
    torch.manual_seed(5)
    gru = ConvGRU(hidden=4, inputs=5)
    h = torch.randn(1, 4, 3, 8)
    x = [torch.randn(1, 3, 3, 8), torch.randn(1, 2, 3, 8)]
    gates = [torch.randn(1, 4, 3, 8) for _ in range(3)]
    with torch.no_grad():
        fast = gru(h, x, *gates)  # writes r * h into the gates' padded input
    trained = gru(h, x, *gates)
    assert trained.requires_grad
    torch.testing.assert_close(fast, trained.detach(), atol=1e-6, rtol=0)


def test_conv_gru_with_its_constant_input_folded_into_the_biases_is_the_same_gru():
    """fold_constant_input + the other inputs = all inputs each step: values and every gradient."""
    torch.manual_seed(6)
    gru = ConvGRU(hidden=4, inputs=7).double()
    h = torch.randn(2, 4, 3, 8, dtype=torch.float64, requires_grad=True)
    motion = torch.randn(2, 3, 3, 8, dtype=torch.float64, requires_grad=True)
    ctx = torch.randn(2, 4, 3, 8, dtype=torch.float64, requires_grad=True)
    gates = [torch.randn(2, 4, 3, 8, dtype=torch.float64, requires_grad=True) for _ in range(3)]
    full = gru(h, [motion, ctx], *gates)
    folded = gru(h, [motion], *gru.fold_constant_input(ctx, *gates))
    torch.testing.assert_close(folded, full, atol=1e-12, rtol=0)
    leaves = [h, motion, ctx, *gates, *gru.parameters()]
    g = torch.randn_like(full)
    for a, b in zip(torch.autograd.grad(folded, leaves, g), torch.autograd.grad(full, leaves, g)):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    with torch.no_grad():  # the inference path (in place, channels-last buffers)
        fast = gru(h, [motion], *gru.fold_constant_input(ctx, *gates))
    torch.testing.assert_close(fast, full.detach(), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="13 input channels.*convs take 11"):
        gru(h, [motion, ctx, ctx[:, :2]], *gates)


def test_one_by_one_products_in_channels_last_equal_the_convs_with_gradients():
    """Conv1x1 and the tap conv read and write channels-last maps without a reorder, same values."""
    torch.manual_seed(7)
    cl = torch.channels_last
    fast = Conv1x1(6, 5).double()
    x = torch.randn(2, 6, 4, 9, dtype=torch.float64)
    reference = torch.nn.functional.conv2d(x, fast.weight, fast.bias)
    x_cl = x.contiguous(memory_format=cl).requires_grad_()
    for out in (fast(x_cl), fast(x, channels_last=True)):
        assert out.is_contiguous(memory_format=cl) and not out.is_contiguous()
        torch.testing.assert_close(out, reference, atol=1e-12, rtol=0)
    assert fast(x).is_contiguous()  # the standard layout stays standard
    g = torch.randn_like(reference)
    x_std = x.clone().requires_grad_()
    for a, b in zip(torch.autograd.grad(fast(x_cl), [x_cl, fast.weight, fast.bias], g),
                    torch.autograd.grad(fast(x_std), [x_std, fast.weight, fast.bias], g)):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    taps = ErpConv2d(6, 1, 3).double()
    torch.testing.assert_close(taps._forward_by_taps(x_cl), taps._forward_by_taps(x), atol=1e-12, rtol=0)


def test_erp_cat_at_inference_is_channels_last():
    parts = [torch.randn(1, c, 3, 6) for c in (3, 2)]
    with torch.no_grad():
        out = erp_cat(parts, 1)
    assert out.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(out, circular_pad_width(torch.cat(parts, dim=1), 1))


def test_encoder_training_gradients_match_float64():
    """The encoder trains in the standard layout: its gradients agree with float64 to float rounding.

    Its residual stack on channels-last maps (as it runs at inference) gave weight gradients off by
    0.2 % of their largest entry on this single 192x200 fisheye (1 % on some at 240x250), against
    3e-6 in the standard layout. Inference keeps the channels-last stack (same values).
    """
    import copy

    from freeomnimvs_ros.core.model.extractor import FisheyeEncoder

    torch.manual_seed(0)
    encoder = FisheyeEncoder(1, 16)
    images, grad_maps = torch.rand(1, 1, 192, 200), torch.randn(1, 16, 96, 100)
    encoder64 = copy.deepcopy(encoder).double()
    weights = [p for p in encoder.parameters() if p.dim() == 4]
    maps = encoder(images)
    assert maps.is_contiguous()  # autograd on: the standard layout
    grads = torch.autograd.grad(maps, weights, grad_maps)
    reference = torch.autograd.grad(encoder64(images.double()), [p for p in encoder64.parameters() if p.dim() == 4],
                                    grad_maps.double())
    for grad, ref in zip(grads, reference):
        assert ((grad.double() - ref).abs().max() / ref.abs().max()).item() < 1e-4
    with torch.no_grad():
        inference = encoder(images)
    assert inference.is_contiguous(memory_format=torch.channels_last) and not inference.is_contiguous()
    torch.testing.assert_close(inference, encoder64(images.double()).float(), atol=1e-4, rtol=1e-4)
