"""Message header stamps judged against the receiving node's clock (functional core: no ROS).

An input is as old as its header stamp says, not as its arrival: a message stamped an hour ago, in 1970 or an
hour ahead is no measurement of now, however recently it arrived. :func:`stamp_problem` says what is wrong
with a stamp (too old for the input's timeout, or ahead of the clock by more than a tolerance), in one line
that names the input and the stamp, or ``None`` when it is fine.
"""

from __future__ import annotations

import datetime as _dt

NS_PER_S = 1_000_000_000


def stamp_ns(stamp) -> int:
    """A ``builtin_interfaces/Time`` (anything with integer ``sec`` and ``nanosec``) in nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def describe_stamp(t_ns: int) -> str:
    """``t_ns`` as seconds and, where it is a calendar date, as UTC (``1766322000.123 s (2025-12-21T13:00:00Z)``)."""
    seconds = t_ns / NS_PER_S
    try:
        when = _dt.datetime.fromtimestamp(seconds, _dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    except (OverflowError, OSError, ValueError):
        return f"{seconds:.3f} s"
    return f"{seconds:.3f} s ({when[:-4]}Z)"


def stamp_problem(name: str, t_ns: int, now_ns: int, max_age_s: float | None, future_tolerance_s: float) -> str | None:
    """What is wrong with input ``name`` stamped ``t_ns`` at clock time ``now_ns`` [ns], or ``None``.

    Args:
        max_age_s: the input is stale when stamped longer ago than this [s]; ``None``: any age (a latched
            input, e.g. candidate paths published once).
        future_tolerance_s: stamps ahead of the clock by up to this much are accepted (clock offsets between
            hosts, the order in which a simulation publishes its inputs and its clock) [s].
    """
    age_ns = now_ns - t_ns
    if -age_ns > round(future_tolerance_s * NS_PER_S):
        return (
            f"{name} stamp {describe_stamp(t_ns)} is {-age_ns / NS_PER_S:.3f} s ahead of the clock "
            f"(tolerance {future_tolerance_s:.3f} s)"
        )
    if max_age_s is not None and age_ns > round(max_age_s * NS_PER_S):
        return f"{name} stamp {describe_stamp(t_ns)} is {age_ns / NS_PER_S:.3f} s old (timeout {max_age_s:.3f} s)"
    return None
