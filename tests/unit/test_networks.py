"""The numpy inference of the networks: the same numbers as torch, its in-place ELU the textbook one."""

import numpy as np
import torch

from idc_control.networks import ELU, Actor, Critic, NumpyMLP, elu_


def test_in_place_elu_is_bitwise_the_textbook_elu():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-30, 30, 200_000), -np.logspace(-45, 2, 200_000), np.logspace(-45, 2, 1000),
                        [0.0, -0.0, -1e-38, 1e-38, -np.inf, np.inf]]).astype(np.float32)
    want = np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))
    got = elu_(x.copy())
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))


def test_numpy_inference_equals_torch():
    torch.manual_seed(0)
    obs = np.random.default_rng(1).normal(size=(5, 52)).astype(np.float32)
    for net, head in ((Actor(52), "tanh"), (Critic(52), "softplus")):
        ref = net(torch.as_tensor(obs)).detach().numpy()
        np.testing.assert_allclose(NumpyMLP(net.net, head)(obs), ref, rtol=1e-5, atol=1e-6)


def test_training_elu_matches_torch_elu_in_value_and_gradient():
    rng = np.random.default_rng(2)
    x = np.concatenate([rng.uniform(-30, 30, 20_000), -np.logspace(-40, 2, 2000), np.logspace(-40, 2, 2000),
                        [0.0, -0.0, -200.0, 1e30]]).astype(np.float32)
    mine = torch.tensor(x, requires_grad=True)
    ref = torch.tensor(x, requires_grad=True)
    g = torch.as_tensor(rng.normal(size=x.shape).astype(np.float32))
    y_mine, y_ref = ELU()(mine), torch.nn.functional.elu(ref)
    y_mine.backward(g)
    y_ref.backward(g)
    pos = x > 0
    assert torch.equal(y_mine[pos], y_ref[pos])  # exact where positive
    np.testing.assert_allclose(y_mine.detach().numpy(), y_ref.detach().numpy(), rtol=0, atol=1.2e-7)
    np.testing.assert_allclose(mine.grad.numpy(), ref.grad.numpy(), rtol=1e-6, atol=1e-7)
    assert torch.isnan(ELU()(torch.tensor([float("nan")]))).all()  # NaN stays NaN, as in torch's ELU
