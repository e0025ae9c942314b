"""GcPolicy: no collection starts inside a cycle, cyclic garbage is still collected between cycles."""

import gc
import weakref

import pytest

from idc_control.realtime import GcPolicy, GcSettings, due_generation
from idc_planning.settings import from_mapping


class _Node:
    def __init__(self):
        self.other = self


def _cyclic_garbage(n: int) -> list:
    """``n`` self-referencing objects nobody holds; weak references tell whether they were collected."""
    refs = []
    for _ in range(n):
        refs.append(weakref.ref(_Node()))
    return refs


@pytest.fixture
def policy():
    p = GcPolicy()
    yield p
    p.close()


def test_due_generation_follows_the_automatic_scheduler():
    t = (700, 10, 10)
    assert due_generation((700, 0, 0), t) == -1  # not past the threshold yet
    assert due_generation((701, 3, 0), t) == 0
    assert due_generation((701, 11, 3), t) == 1
    assert due_generation((701, 11, 11), t) == 2
    assert due_generation((5000, 11, 11), (0, 10, 10)) == -1  # threshold 0: collection disabled


def test_after_startup_freezes_and_disables_and_close_undoes_it(policy):
    assert gc.isenabled()
    policy.after_startup()
    assert not gc.isenabled() and gc.get_freeze_count() > 0
    policy.close()
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_cyclic_garbage_is_collected_between_cycles_not_inside(policy):
    policy.after_startup()
    with policy.cycle():
        refs = _cyclic_garbage(2000)  # past generation 0's threshold: the automatic collector would run here
    assert policy.collections_in_cycle == 0
    assert all(r() is not None for r in refs)  # not collected yet: the collector is off
    assert policy.between_cycles() >= 0
    assert all(r() is None for r in refs)
    assert sum(policy.collections_between) == 1
    assert policy.between_cycles() == -1  # nothing due any more


def test_a_collection_inside_a_cycle_is_counted_with_its_pause(policy):
    policy.after_startup()
    gc.collect()  # outside a cycle: not counted
    with policy.cycle():
        gc.collect()
    assert policy.collections_in_cycle == 1 and policy.pause_in_cycle_s > 0.0
    assert policy.diagnostics()["gc_in_cycle"] == 1


def test_off_leaves_the_automatic_collector_but_still_counts():
    p = GcPolicy(GcSettings(enabled=False))
    try:
        p.after_startup()
        assert gc.isenabled() and gc.get_freeze_count() == 0
        with p.cycle():
            gc.collect()
        assert p.collections_in_cycle == 1 and p.between_cycles() == -1
    finally:
        p.close()


def test_full_collection_every_n_cycles(policy):
    p = GcPolicy(GcSettings(full_every_cycles=3))
    try:
        p.after_startup()
        gens = [p.between_cycles() for _ in range(6)]
        assert gens[2] == 2 and gens[5] == 2
    finally:
        p.close()


def test_settings_are_validated():
    with pytest.raises(ValueError, match="full_every_cycles"):
        from_mapping(GcSettings, {"full_every_cycles": -1})
    with pytest.raises(ValueError, match="enable"):
        from_mapping(GcSettings, {"enable": True})
