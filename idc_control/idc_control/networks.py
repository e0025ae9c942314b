"""Actor and critic networks (MLP 2 x 256, ELU; seed paper Table III) and their fast numpy inference."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn


def mlp(n_in: int, n_out: int, hidden: Sequence[int] = (256, 256), out_gain: float = 1.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    last = n_in
    for h in hidden:
        lin = nn.Linear(last, h)
        nn.init.orthogonal_(lin.weight, gain=np.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers += [lin, nn.ELU()]
        last = h
    out = nn.Linear(last, n_out)
    nn.init.orthogonal_(out.weight, gain=out_gain)
    nn.init.zeros_(out.bias)
    layers.append(out)
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Observation -> normalized action in [-1, 1]^2 (tanh)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 2, hidden, out_gain=0.01)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class Critic(nn.Module):
    """Observation -> optimal cost-to-go estimate of the path (scalar, >= 0 through softplus)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 1, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return nn.functional.softplus(self.net(obs)).squeeze(-1)


def elu_(x: np.ndarray) -> np.ndarray:
    """ELU in place (float32): ``x`` where positive, else ``expm1(x)``; as ``max(x, expm1(min(x, 0)))``, the
    same numbers with two array passes fewer (``expm1(x) >= x``, and rounding keeps the order)."""
    return np.maximum(x, np.expm1(np.minimum(x, 0.0)), out=x)


class NumpyMLP:
    """The same MLP evaluated with numpy (no autograd, no torch dispatch): for the 10 Hz loop."""

    def __init__(self, seq: nn.Sequential, head: str) -> None:
        self.layers = [
            (
                np.ascontiguousarray(m.weight.detach().cpu().numpy().astype(np.float32).T),
                m.bias.detach().cpu().numpy().astype(np.float32).copy(),
            )
            for m in seq
            if isinstance(m, nn.Linear)
        ]
        self.head = head

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Float32 inference (as the networks were trained); returns float64."""
        x = np.asarray(x, dtype=np.float32)
        for w, b in self.layers[:-1]:
            x = x @ w
            x += b
            elu_(x)
        w, b = self.layers[-1]
        x = x @ w + b
        if self.head == "tanh":
            return np.tanh(x).astype(np.float64)
        if self.head == "linear":  # a scalar without the softplus (e.g. SAC's Q critics)
            return x[..., 0].astype(np.float64)
        return np.logaddexp(0.0, x)[..., 0].astype(np.float64)
