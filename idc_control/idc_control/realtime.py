"""Keeping Python's garbage collector out of the control cycle (functional core: no ROS).

CPython's cyclic collector runs whenever an allocation pushes a generation's count past its threshold, that
is inside whatever code happens to allocate: inside :meth:`~idc_control.tracker.Tracker.step`. A full
collection over the heap of a loaded tracker (torch, numba, scipy, the scenario) walks every tracked object
and takes hundreds of milliseconds, close to the command gate's timeout. :class:`GcPolicy` moves every
collection to a point of the loop's choosing:

* :meth:`GcPolicy.after_startup`: one full collection, then ``gc.freeze()`` (everything alive after start-up --
  modules, models, compiled kernels, paths -- moves to the permanent generation, which no collection walks
  again), then ``gc.disable()`` (no automatic collection, so none inside a cycle);
* :meth:`GcPolicy.between_cycles`: after the cycle's output is out, the collection the automatic scheduler
  would have run by now (the oldest generation whose count is past its threshold), over the objects allocated
  since the freeze only, so it is short and it lands in the idle part of the period;
* :meth:`GcPolicy.cycle`: a context manager around one cycle that counts the collections which still start
  inside it (anyone calling ``gc.collect()`` or re-enabling the collector) through ``gc.callbacks``.

The tracker node calls ``after_startup()`` once its models and candidates are loaded, wraps each tick's
compute in ``with policy.cycle():`` and calls ``between_cycles()`` after publishing the command.
"""

from __future__ import annotations

import gc
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator

from idc_planning.settings import setting


@dataclass(frozen=True)
class GcSettings:
    """When the cyclic garbage collector may run."""

    enabled: bool = setting(
        True,
        doc="freeze the start-up heap, disable automatic collection and collect between "
        "cycles only (off: Python's default automatic collection)",
    )
    full_every_cycles: int = setting(
        0,
        ge=0,
        le=1_000_000,
        doc="also a full collection every this many cycles between cycles (0: only when "
        "the oldest generation's count passes its threshold)",
    )


class GcPolicy:
    """The collector policy of one control loop (one per process: the collector is process-wide)."""

    def __init__(self, settings: GcSettings = GcSettings()) -> None:
        self.settings = settings
        self.cycles = 0
        #: collections that started inside a :meth:`cycle` block, and their total pause [s]
        self.collections_in_cycle = 0
        self.pause_in_cycle_s = 0.0
        #: collections run by :meth:`between_cycles`, by generation
        self.collections_between = [0, 0, 0]
        self.last_between_s = 0.0
        self._in_cycle = False
        self._gc_started = 0.0
        self._installed = False
        self._was_enabled = gc.isenabled()

    # -- monitoring

    def _callback(self, phase: str, info: dict) -> None:
        if not self._in_cycle:
            return
        if phase == "start":
            self.collections_in_cycle += 1
            self._gc_started = time.perf_counter()
        elif phase == "stop" and self._gc_started:
            self.pause_in_cycle_s += time.perf_counter() - self._gc_started
            self._gc_started = 0.0

    def install_monitor(self) -> None:
        """Count collections inside :meth:`cycle` blocks (``gc.callbacks``), also with the policy off."""
        if not self._installed:
            gc.callbacks.append(self._callback)
            self._installed = True

    @contextmanager
    def cycle(self) -> Iterator[None]:
        """Mark one control cycle: collections starting inside it are counted."""
        self.install_monitor()
        self._in_cycle = True
        try:
            yield
        finally:
            self._in_cycle = False
            self._gc_started = 0.0

    # -- the policy

    def after_startup(self) -> None:
        """Once everything long-lived is loaded: full collection, freeze it, and no automatic collection."""
        self.install_monitor()
        if not self.settings.enabled:
            return
        gc.collect()
        gc.freeze()
        gc.disable()

    def between_cycles(self) -> int:
        """After a cycle's output is out: the collection that is due (-1: none). Returns the generation."""
        self.cycles += 1
        if not self.settings.enabled:
            return -1
        every = self.settings.full_every_cycles
        if every and self.cycles % every == 0:
            gen = 2
        else:
            gen = due_generation(gc.get_count(), gc.get_threshold())
        if gen >= 0:
            t = time.perf_counter()
            gc.collect(gen)
            self.last_between_s = time.perf_counter() - t
            self.collections_between[gen] += 1
        return gen

    def close(self) -> None:
        """Undo :meth:`after_startup` (tests, or a tool that times both policies in one process)."""
        if self._installed:
            gc.callbacks.remove(self._callback)
            self._installed = False
        if self.settings.enabled:
            gc.unfreeze()
            if self._was_enabled:
                gc.enable()

    def diagnostics(self) -> dict[str, float | int]:
        """Counters for the node's diagnostics."""
        return {
            "gc_in_cycle": self.collections_in_cycle,
            "gc_pause_in_cycle_ms": 1e3 * self.pause_in_cycle_s,
            "gc_between": sum(self.collections_between),
            "gc_last_between_ms": 1e3 * self.last_between_s,
        }


def due_generation(count: tuple[int, int, int], threshold: tuple[int, int, int]) -> int:
    """The generation CPython's automatic scheduler would collect at these counts (-1: none): once the
    youngest generation's count exceeds its threshold, the oldest generation whose count exceeds its own
    (``gc.get_count()`` counts allocations for generation 0, younger collections for the others; a threshold
    of 0 disables the automatic collector)."""
    if threshold[0] == 0 or count[0] <= threshold[0]:
        return -1
    for gen in (2, 1):
        if count[gen] > threshold[gen]:
            return gen
    return 0
