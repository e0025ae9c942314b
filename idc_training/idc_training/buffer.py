"""Replay buffer of situations (the states the sampling environment visited), ring-shaped, numpy."""

from __future__ import annotations

import numpy as np

from idc_control.situation import Situation


class SituationBuffer:
    def __init__(self, capacity: int, n_slots: int) -> None:
        self.capacity = capacity
        self.ego = np.zeros((capacity, 6), np.float32)
        self.others = np.zeros((capacity, n_slots, 4), np.float32)
        self.curvature = np.zeros((capacity, n_slots), np.float32)
        self.path_index = np.zeros(capacity, np.int64)
        self.segment = np.zeros(capacity, np.int64)
        self.size = 0
        self.head = 0

    def add(self, s: Situation) -> None:
        i = self.head
        self.ego[i] = s.ego
        self.others[i] = s.others
        self.curvature[i] = s.curvature
        self.path_index[i] = s.path_index
        self.segment[i] = s.segment
        self.head = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> Situation:
        idx = rng.integers(0, self.size, n)
        return Situation(self.ego[idx], self.others[idx], self.curvature[idx], self.path_index[idx], self.segment[idx])

    def state_dict(self) -> dict:
        n = self.size
        return {
            "ego": self.ego[:n].copy(),
            "others": self.others[:n].copy(),
            "curvature": self.curvature[:n].copy(),
            "path_index": self.path_index[:n].copy(),
            "segment": self.segment[:n].copy(),
            "head": self.head,
            "size": self.size,
        }

    def load_state_dict(self, d: dict) -> None:
        n = d["size"]
        for k in ("ego", "others", "curvature", "path_index", "segment"):
            getattr(self, k)[:n] = d[k]
        self.size, self.head = n, d["head"]
