"""Hypothesis strategies of ego states and surrounding vehicles on the crossroad, shared by the property tests
of the situation and the encoder (the array versions against their compiled twins)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import strategies as st

from idc_control.situation import VehicleArrays
from idc_planning.resources import resolve_config
from idc_planning.scenario import load_scenario

N_ROUTES = len(load_scenario(resolve_config("crossroad")).routes)

#: ego ``[p_x, p_y, v_lon, v_lat, phi, omega]`` around the junction, reversing a little to fast
ego_st = st.tuples(
    st.floats(-30, 30),
    st.floats(-60, 30),
    st.floats(-1.0, 15.0),
    st.floats(-1.0, 1.0),
    st.floats(-math.pi, math.pi),
    st.floats(-1.0, 1.0),
)
#: a vehicle row ``(x, y, heading, speed, route)``; the route also out of range (unknown, or a bad index)
vehicle_st = st.tuples(
    st.floats(-80, 80),
    st.floats(-80, 80),
    st.floats(-math.pi, math.pi),
    st.floats(0, 15),
    st.integers(-2, N_ROUTES + 1),
)


def vehicle_arrays(rows, duplicate_distance: bool = False) -> VehicleArrays:
    """The rows of :data:`vehicle_st` as :class:`VehicleArrays`; ``duplicate_distance`` puts the second vehicle on
    the first (a tie, which goes to the first, as a stable sort)."""
    if not rows:
        return VehicleArrays.empty()
    a = np.array([r[:4] for r in rows], dtype=float)
    if duplicate_distance and len(rows) > 1:
        a[1, :2] = a[0, :2]
    return VehicleArrays(a[:, 0], a[:, 1], a[:, 2], a[:, 3], np.array([r[4] for r in rows], dtype=np.int64))
