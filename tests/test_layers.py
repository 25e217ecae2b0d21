"""The volumetric networks' Conv3d: oneDNN at inference, the stock path otherwise, same results."""

from __future__ import annotations

import pytest
import torch

from training.layers import Conv3d


@pytest.mark.parametrize(
    "shape, cin, cout, k, stride",
    [((1, 1, 24, 20, 16), 1, 8, 3, 1), ((1, 8, 12, 12, 10), 8, 16, 3, 1), ((2, 1, 20, 20, 20), 1, 4, 5, 2)],
)
def test_conv3d_matches_the_stock_convolution_and_keeps_its_state_dict(shape, cin, cout, k, stride):
    torch.manual_seed(0)
    ours = Conv3d(cin, cout, k, stride=stride, padding=k // 2, bias=cin > 1)
    stock = torch.nn.Conv3d(cin, cout, k, stride=stride, padding=k // 2, bias=cin > 1)
    stock.load_state_dict(ours.state_dict())  # the same keys: checkpoints load either way
    x = torch.rand(shape) * 2 - 1
    with torch.inference_mode():
        got, ref = ours(x), stock(x)
    assert got.shape == ref.shape
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
    if torch.backends.mkldnn.is_available():  # inference at batch one goes through oneDNN
        with torch.inference_mode(), torch.autograd.profiler.profile() as prof:
            ours(x[:1])
        assert any("mkldnn_convolution" in e.key for e in prof.key_averages())
    # with gradients on: the stock path, and its gradients
    x.requires_grad_(True)
    ours(x).square().sum().backward()
    assert x.grad is not None and ours.weight.grad is not None and torch.isfinite(x.grad).all()


def test_the_cpn_s_fast_inference_scores_as_its_training_forward():
    # the detector's path (channels-last weights and input, oneDNN convolutions, the contiguous
    # group norm at few channels) against the training path (gradients on: every stock kernel)
    import numpy as np

    from training.cpn import CPN, CPNParams

    torch.manual_seed(1)
    model = CPN(CPNParams(channels=[4, 8, 16], feature_scales=2, voxel_size_m=0.006)).eval()
    tsdf = np.clip(np.random.default_rng(0).normal(size=(20, 18, 12)), -1, 1).astype(np.float32)
    rng = np.random.default_rng(2)
    p1, p2 = rng.uniform(0.01, 0.07, size=(2, 200, 3))
    ref = (
        torch.sigmoid(
            model(
                torch.from_numpy(tsdf)[None, None],
                torch.from_numpy(p1 / 0.006).float()[None],
                torch.from_numpy(p2 / 0.006).float()[None],
            )
        )[0]
        .detach()
        .numpy()
    )
    fast = model.to(memory_format=torch.channels_last_3d).pair_scorer(tsdf, np.zeros(3), 0.006)(p1, p2)
    np.testing.assert_allclose(fast, ref, atol=1e-5)


def test_group_norm_of_a_channels_last_volume_is_the_contiguous_kernel_s():
    # the channels-last CPU kernel is imprecise (training/layers.py): ours normalises in the
    # contiguous layout, to float64's answer, and keeps the caller's layout
    from training.layers import GroupNorm

    torch.manual_seed(0)
    gn = GroupNorm(4, 16)
    with torch.no_grad():
        gn.weight.uniform_(0.5, 1.5), gn.bias.uniform_(-0.5, 0.5)
    x = (torch.rand(1, 16, 24, 20, 12) * 0.01 + 3.0).contiguous(memory_format=torch.channels_last_3d)  # large mean, small spread
    y = gn(x)
    assert y.is_contiguous(memory_format=torch.channels_last_3d) and not y.is_contiguous()
    ref = torch.nn.functional.group_norm(x.double().contiguous(), 4, gn.weight.double(), gn.bias.double(), gn.eps)
    torch.testing.assert_close(y.double(), ref, atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(y, torch.nn.GroupNorm.forward(gn, x.contiguous()), atol=0, rtol=0)
