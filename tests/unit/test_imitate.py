"""Fitting actor and critic to MPC labels (idc_training.imitate.fit) on constructed data."""

import numpy as np
import torch

from idc_training.imitate import ImitationSettings, fit


def test_fit_learns_the_labels_and_the_cheapest_path():
    rng = np.random.default_rng(0)
    n, k, d = 400, 3, 8
    obs = rng.normal(size=(n, k, d)).astype(np.float32)
    cost = 50.0 + 40.0 * obs[..., 0] ** 2  # the critic's job: cost grows with |feature 0|
    chosen = cost.argmin(-1)
    w = rng.normal(size=(d, 2)) * 0.3
    action = np.tanh(obs[np.arange(n), chosen] @ w).astype(np.float32)
    data = {"obs": obs, "costs": cost, "chosen": chosen, "action": action}
    settings = ImitationSettings(epochs=150, batch_size=64, hidden=(64, 64))
    baseline = float(((action - action.mean(0)) ** 2).mean())  # the best constant action
    actor, critic, losses = fit(d, data, settings, seed=0, progress=False)
    assert losses["actor_mse"] < 0.1 * baseline
    assert losses["critic_picks_mpc_path"] > 0.8  # chance: 1/3
    # failed solves (inf) are clipped to max_cost: the critic learns to rank such states last
    failed = obs[..., 1] > 0.8
    data["costs"] = np.where(failed, np.inf, cost)
    _, critic2, _ = fit(d, data, ImitationSettings(epochs=150, batch_size=64, hidden=(64, 64)), progress=False)
    with torch.no_grad():
        v = critic2(torch.as_tensor(obs.reshape(n * k, d))).reshape(n, k).numpy()
    assert np.median(v[failed]) > 500.0 > np.median(v[~failed])
