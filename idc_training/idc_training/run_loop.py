"""The loop of a training run, shared by GEP (:mod:`.train`) and SAC (:mod:`.sac`).

:class:`RunLoop` owns what every run does around its update step: the iteration count (continued from
``start`` on resume), the tqdm progress bar, the TensorBoard writer and the JSON-lines logs of the run
folder, the periodic checkpoint (every ``checkpoint_every_s`` of wall time, and once more when the loop
ends, however it ends), the budgets (the iteration count, a wall-time limit, SIGTERM) and the summary file.
The algorithm supplies its step (sampling, update and its own logging) and its checkpoint writer::

    with RunLoop(out, until=cfg.iterations, start=learner.iteration, checkpoint_every_s=180.0) as loop:
        loop.run(step, checkpoint)          # step(iteration) after iteration - 1 done; checkpoint()
        loop.write_summary({...})

Under ``torchrun`` (``world`` > 1) every rank stops at the same iteration, and only rank 0 (the primary)
shows the bar, writes logs, TensorBoard, checkpoints and ``summary.json`` (other ranks ``rank<r>.json``).
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import torch
from tqdm import tqdm

#: Why :meth:`RunLoop.run` returned.
STOP_REASONS = ("iterations", "wall time", "signal")


class RunLoop:
    """The iteration loop of one training run in the folder ``out`` (see the module docstring).

    ``until``: the iteration count the run ends at; ``start``: iterations already done (a resumed run);
    ``wall_before_s``: the run's wall time before this process [s], carried into :meth:`wall_s`;
    ``max_wall_s``: this process's wall-time budget [s] (None: none); ``checkpoint_every_s``: the period of
    the checkpoint [s]; ``show_total``: the bar counts towards ``until`` (False: a plain count, for a run the
    wall-time budget ends long before). ``clock`` [s] is :func:`time.perf_counter` unless a test steers it.
    """

    def __init__(
        self,
        out: Path,
        *,
        until: int,
        checkpoint_every_s: float,
        start: int = 0,
        wall_before_s: float = 0.0,
        max_wall_s: float | None = None,
        desc: str = "",
        unit: str = "it",
        show_total: bool = True,
        progress: bool = True,
        rank: int = 0,
        world: int = 1,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if until < 0 or not 0 <= start:
            raise ValueError(f"{out}: iteration budget until={until}, start={start}: both must be >= 0")
        if not checkpoint_every_s > 0.0:
            raise ValueError(f"{out}: checkpoint_every_s must be > 0 s, got {checkpoint_every_s}")
        if max_wall_s is not None and not max_wall_s >= 0.0:
            raise ValueError(f"{out}: max_wall_s must be >= 0 s or None, got {max_wall_s}")
        self.out = Path(out)
        self.until, self.iteration = int(until), int(start)
        self.checkpoint_every_s, self.max_wall_s = float(checkpoint_every_s), max_wall_s
        self.wall_before_s = float(wall_before_s)
        self.rank, self.world = rank, world
        self.clock = clock
        self.stop_reason: str | None = None
        self._bar_args = {"desc": desc, "unit": unit, "show_total": show_total, "progress": progress}
        self._bar: tqdm | None = None
        self._logs: list[_JsonLines] = []
        self.out.mkdir(parents=True, exist_ok=True)
        if self.primary:
            from torch.utils.tensorboard import SummaryWriter

            self.writer: Any = SummaryWriter(str(self.out / "tb"))
        else:
            self.writer = _NullWriter()
        self.t_start = clock()

    # ------------------------------------------------------------------------------------------- clock
    @property
    def primary(self) -> bool:
        """Whether this process writes the run's files (rank 0)."""
        return self.rank == 0

    def elapsed_s(self) -> float:
        """Wall time of this process's part of the run [s] (what ``max_wall_s`` bounds)."""
        return self.clock() - self.t_start

    def wall_s(self) -> float:
        """Wall time of the whole run [s], the part before a resume included."""
        return self.wall_before_s + self.elapsed_s()

    # ------------------------------------------------------------------------------------------- logs
    def open_log(self, name: str, append: bool = True) -> _JsonLines:
        """``out/name``, one JSON record a line (appended to or rewritten); a sink on a non-primary rank.
        Closed with the loop."""
        log = _JsonLines(self.out / name if self.primary else None, append)
        self._logs.append(log)
        return log

    def scalars(self, prefix: str, values: Mapping[str, float], step: int) -> None:
        """TensorBoard scalars ``prefix/<key>`` at ``step``."""
        for k, v in values.items():
            self.writer.add_scalar(f"{prefix}/{k}", v, step)

    def show(self, **postfix: Any) -> None:
        """Numbers beside the progress bar; with a wall-time budget also the minutes left."""
        if self._bar is None:
            return
        if self.max_wall_s is not None:
            postfix["min_left"] = f"{max(self.max_wall_s - self.elapsed_s(), 0.0) / 60:.1f}"
        self._bar.set_postfix(postfix)

    def note(self, text: str) -> None:
        """A line above the progress bar (on the primary rank)."""
        if self.primary:
            (self._bar.write if self._bar is not None else tqdm.write)(text)

    def write_summary(self, summary: Mapping) -> Path:
        """``out/summary.json`` (on another rank ``out/rank<r>.json``); returns its path."""
        path = self.out / ("summary.json" if self.primary else f"rank{self.rank}.json")
        path.write_text(json.dumps(summary, indent=2))
        return path

    # ------------------------------------------------------------------------------------------- loop
    def run(self, step: Callable[[int], None], checkpoint: Callable[[], None]) -> str:
        """Call ``step(i)`` for i = iteration + 1 .. until, each after the iteration before it is done, until
        the iteration count, the wall-time budget or SIGTERM ends the run; ``checkpoint()`` (on the primary
        rank) every ``checkpoint_every_s`` and once at the end, also when a step raises. Returns the reason
        (:data:`STOP_REASONS`), also kept in :attr:`stop_reason`."""
        a = self._bar_args
        self._bar = tqdm(
            total=self.until if a["show_total"] else None,
            initial=self.iteration,
            disable=not (a["progress"] and self.primary),
            dynamic_ncols=True,
            desc=a["desc"],
            unit=a["unit"],
        )
        stop = _StopOnSigterm()
        last_checkpoint = self.clock()
        reason = "iterations"
        try:
            while self.iteration < self.until:
                late = self.max_wall_s is not None and self.elapsed_s() > self.max_wall_s
                if _stop_requested(late or stop.requested, self.world):
                    reason = "signal" if stop.requested else "wall time"
                    break
                step(self.iteration + 1)
                self.iteration += 1
                self._bar.update(1)
                if self.primary and self.clock() - last_checkpoint > self.checkpoint_every_s:
                    checkpoint()
                    last_checkpoint = self.clock()
        finally:
            stop.restore()
            self._bar.close()
            if self.primary:
                checkpoint()
        self.stop_reason = reason
        return reason

    def close(self) -> None:
        """Close the TensorBoard writer and the logs."""
        self.writer.close()
        for log in self._logs:
            log.close()

    def __enter__(self) -> RunLoop:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _JsonLines:
    """A JSON-lines file, flushed after every record (a run cut off keeps what it logged); None: a sink."""

    def __init__(self, path: Path | None, append: bool) -> None:
        self.path = path
        self._f = path.open("a" if append else "w") if path is not None else None

    def write(self, record: Mapping) -> None:
        if self._f is not None:
            self._f.write(json.dumps(record) + "\n")
            self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


class _NullWriter:
    """The SummaryWriter of a non-primary rank."""

    def add_scalar(self, *a, **k) -> None:
        pass

    def close(self) -> None:
        pass


class _StopOnSigterm:
    """SIGTERM (a scheduler, ``kill``, a closing terminal) asks the loop to stop after this iteration, so the run
    ends with a checkpoint to ``--resume`` from instead of losing the minutes since the last one. Only the main
    thread can install a handler; elsewhere SIGTERM keeps its default."""

    def __init__(self) -> None:
        self.requested = False
        self._old = None
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGTERM, self._on_term)

    def _on_term(self, signum, frame) -> None:
        self.requested = True

    def restore(self) -> None:
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)
            self._old = None


def _stop_requested(local: bool, world: int) -> bool:
    """Every rank stops at the same iteration: any rank's wish to stop is shared."""
    if world <= 1:
        return local
    flag = torch.tensor([1.0 if local else 0.0])
    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
    return bool(flag.item() > 0)


__all__ = ["RunLoop", "STOP_REASONS"]
