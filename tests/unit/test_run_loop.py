"""The training-run loop shared by GEP and SAC (idc_training.run_loop.RunLoop) with a tiny real update step:
full-batch gradient descent of a torch linear model, checkpointed with the project's checkpoint writer."""

from __future__ import annotations

import json
import os
import signal

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from idc_control.checkpoint import load_file, save_file
from idc_training.run_loop import RunLoop

torch.set_num_threads(1)


class ManualClock:
    """Seconds that pass only when a step says so: budgets and cadences without waiting on a real clock."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Regression:
    """y = 2 x - 1 fitted by gradient descent on a fixed batch: each step is deterministic."""

    def __init__(self, loop: RunLoop, clock: ManualClock | None = None, step_s: float = 1.0) -> None:
        torch.manual_seed(0)
        self.model = torch.nn.Linear(1, 1)
        self.opt = torch.optim.SGD(self.model.parameters(), lr=0.1)
        self.x = torch.linspace(-1.0, 1.0, 16)[:, None]
        self.y = 2.0 * self.x - 1.0
        self.loop, self.clock, self.step_s = loop, clock, step_s
        self.log = loop.open_log("metrics.jsonl")
        self.steps: list[int] = []
        self.checkpoints: list[int] = []

    def step(self, it: int) -> None:
        loss = torch.nn.functional.mse_loss(self.model(self.x), self.y)
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        self.steps.append(it)
        self.log.write({"iteration": it, "loss": loss.item()})
        self.loop.scalars("train", {"loss": loss.item()}, it)
        if self.clock is not None:
            self.clock.t += self.step_s

    def checkpoint(self) -> None:
        self.checkpoints.append(self.loop.iteration)
        save_file(
            self.loop.out / "state.pt",
            {
                "model": self.model.state_dict(),
                "opt": self.opt.state_dict(),
                "iteration": self.loop.iteration,
                "wall_time_s": self.loop.wall_s(),
            },
        )

    def restore(self) -> dict:
        st = load_file(self.loop.out / "state.pt", "training state")
        self.model.load_state_dict(st["model"])
        self.opt.load_state_dict(st["opt"])
        return st


def test_resume_continues_the_iteration_count_and_the_run(tmp_path):
    with RunLoop(tmp_path / "whole", until=10, checkpoint_every_s=1e9, progress=False) as loop:
        whole = Regression(loop)
        assert loop.run(whole.step, whole.checkpoint) == "iterations"
    assert whole.steps == list(range(1, 11))

    clock = ManualClock()
    with RunLoop(tmp_path / "split", until=6, checkpoint_every_s=1e9, progress=False, clock=clock) as loop:
        first = Regression(loop, clock, step_s=2.0)
        loop.run(first.step, first.checkpoint)
    state = load_file(tmp_path / "split" / "state.pt", "training state")
    assert state["iteration"] == 6 and state["wall_time_s"] == pytest.approx(12.0)

    with RunLoop(
        tmp_path / "split",
        until=10,
        start=state["iteration"],
        wall_before_s=state["wall_time_s"],
        checkpoint_every_s=1e9,
        progress=False,
        clock=clock,
    ) as loop:
        second = Regression(loop, clock, step_s=2.0)
        second.restore()
        loop.run(second.step, second.checkpoint)
        assert loop.wall_s() == pytest.approx(20.0)  # 6 steps before the resume, 4 after, 2 s each
    assert second.steps == [7, 8, 9, 10] and second.checkpoints == [10]
    logged = [json.loads(x)["iteration"] for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert logged == list(range(1, 11))  # the log goes on where it stopped
    for k, v in whole.model.state_dict().items():  # 6 + 4 resumed iterations are the 10 of one run
        torch.testing.assert_close(second.model.state_dict()[k], v, rtol=0, atol=0)
    acc = EventAccumulator(str(tmp_path / "split" / "tb"))
    acc.Reload()
    assert sorted(e.step for e in acc.Scalars("train/loss")) == list(range(1, 11))


def test_the_wall_time_budget_stops_the_loop_with_a_checkpoint(tmp_path):
    clock = ManualClock()
    with RunLoop(tmp_path, until=1000, max_wall_s=5.5, checkpoint_every_s=1e9, progress=False, clock=clock) as loop:
        run = Regression(loop, clock)
        assert loop.run(run.step, run.checkpoint) == "wall time"
        assert loop.stop_reason == "wall time"
    assert run.steps == [1, 2, 3, 4, 5, 6]  # 6 s > 5.5 s: no 7th step
    assert run.checkpoints == [6] and load_file(tmp_path / "state.pt", "training state")["iteration"] == 6


def test_a_checkpoint_is_written_at_the_cadence_and_at_the_end(tmp_path):
    clock = ManualClock()
    with RunLoop(tmp_path, until=10, checkpoint_every_s=2.5, progress=False, clock=clock) as loop:
        run = Regression(loop, clock)
        loop.run(run.step, run.checkpoint)
    assert run.checkpoints == [3, 6, 9, 10]  # every 2.5 s of 1 s steps, then the end


def test_a_failing_step_still_ends_with_a_checkpoint_of_the_steps_done(tmp_path):
    with RunLoop(tmp_path, until=10, checkpoint_every_s=1e9, progress=False) as loop:
        run = Regression(loop)

        def step(it: int) -> None:
            if it == 4:
                raise RuntimeError("diverged")
            run.step(it)

        with pytest.raises(RuntimeError, match="diverged"):
            loop.run(step, run.checkpoint)
    assert run.checkpoints == [3]


def test_sigterm_ends_the_loop_after_the_current_step_and_is_restored(tmp_path):
    before = signal.getsignal(signal.SIGTERM)
    with RunLoop(tmp_path, until=100, checkpoint_every_s=1e9, progress=False) as loop:
        run = Regression(loop)

        def step(it: int) -> None:
            run.step(it)
            if it == 3:
                os.kill(os.getpid(), signal.SIGTERM)

        assert loop.run(step, run.checkpoint) == "signal"
    assert run.steps == [1, 2, 3] and run.checkpoints == [3]
    assert signal.getsignal(signal.SIGTERM) is before


def test_only_the_primary_rank_writes_files(tmp_path):
    with RunLoop(tmp_path, until=3, checkpoint_every_s=1e9, progress=False, rank=1) as loop:
        run = Regression(loop)
        loop.run(run.step, run.checkpoint)
        loop.write_summary({"iterations": loop.iteration})
    assert run.steps == [1, 2, 3] and run.checkpoints == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rank1.json"]
    assert json.loads((tmp_path / "rank1.json").read_text()) == {"iterations": 3}


def test_bad_budgets_are_refused_with_the_run_folder(tmp_path):
    with pytest.raises(ValueError, match=f"{tmp_path}.*until=-1"):
        RunLoop(tmp_path, until=-1, checkpoint_every_s=10.0)
    with pytest.raises(ValueError, match="checkpoint_every_s must be > 0"):
        RunLoop(tmp_path, until=5, checkpoint_every_s=0.0)
    with pytest.raises(ValueError, match="max_wall_s must be >= 0"):
        RunLoop(tmp_path, until=5, checkpoint_every_s=1.0, max_wall_s=-1.0)
