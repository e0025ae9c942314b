"""The numpy inference of the networks: the same numbers as torch, its in-place ELU the textbook one."""

import numpy as np
import torch

from idc_control.networks import Actor, Critic, NumpyMLP, elu_


def test_in_place_elu_is_bitwise_the_textbook_elu():
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [
            rng.uniform(-30, 30, 200_000),
            -np.logspace(-45, 2, 200_000),
            np.logspace(-45, 2, 1000),
            [0.0, -0.0, -1e-38, 1e-38, -np.inf, np.inf],
        ]
    ).astype(np.float32)
    want = np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))
    got = elu_(x.copy())
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))


def test_numpy_inference_equals_torch():
    torch.manual_seed(0)
    obs = np.random.default_rng(1).normal(size=(5, 52)).astype(np.float32)
    for net, head in ((Actor(52), "tanh"), (Critic(52), "softplus")):
        ref = net(torch.as_tensor(obs)).detach().numpy()
        np.testing.assert_allclose(NumpyMLP(net.net, head)(obs), ref, rtol=1e-5, atol=1e-6)
