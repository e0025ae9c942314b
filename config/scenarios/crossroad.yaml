# The paper's simulated intersection (Guan et al., "Integrated Decision and Control", Sec. V.A).
# Four arms, each a dual carriageway with 3 lanes in and 3 out of 3.75 m; 50 m x 50 m junction box with
# stop lines at +-25 m; single-movement entry lanes (inner left, middle straight, outer right).
# Frame: map = SUMO network frame, origin at the junction centre, x east, y north.
name: crossroad
description: 4-arm signalized crossroad, 3+3 lanes per arm, unprotected left turns (paper Sec. V)
geodetic_origin: {latitude_deg: 31.137, longitude_deg: 120.585, altitude_m: 0.0}

arms:
  - &arm
    id: south
    code: d            # route codes follow the authors' code: d/r/u/l = south/east/north/west
    direction_deg: -90 # direction away from the junction, counter-clockwise from +x
    stop_line_m: 25.0
    length_m: 100.0
    lanes_in:          # from the median outward
      - {movements: [left], width_m: 3.75}
      - {movements: [straight], width_m: 3.75}
      - {movements: [right], width_m: 3.75}
    lanes_out: [{width_m: 3.75}, {width_m: 3.75}, {width_m: 3.75}]
  - {<<: *arm, id: east, code: r, direction_deg: 0}
  - {<<: *arm, id: north, code: u, direction_deg: 90}
  - {<<: *arm, id: west, code: l, direction_deg: 180}

junction: {x_range_m: [-25.0, 25.0], y_range_m: [-25.0, 25.0]}

# The authors' code ran this 4-phase, 60 s plan (the paper calls it two-phase: left and straight);
# right turns are always green, left turns are unprotected against opposing straight traffic.
signals:
  offset_s: 0.0
  groups:
    - {id: ns, movements: [south.left, south.straight, north.left, north.straight]}
    - {id: ew, movements: [east.left, east.straight, west.left, west.straight]}
    - {id: right, movements: [south.right, east.right, north.right, west.right]}
  plan:
    - {duration_s: 25.0, states: {ns: green, ew: red, right: green}}
    - {duration_s: 5.0, states: {ns: yellow, ew: red, right: green}}
    - {duration_s: 25.0, states: {ns: red, ew: green, right: green}}
    - {duration_s: 5.0, states: {ns: red, ew: yellow, right: green}}

traffic:
  veh_per_hour_per_lane: 800.0
  # left turns at 150 veh/h [veh/h per lane]: SUMO passes ~180 against 800 opposing, so 800 would queue forever
  route_overrides: {dl: 150.0, rd: 150.0, ur: 150.0, lu: 150.0}
  # through_*: through traffic waits for an ego still in the box, not for SUMO's own left-turners there;
  # brake_for_ego*: SUMO drivers brake for an ego in their way in the box, for where it will be within
  # lookahead_s [s], and (crossing phase) for its path ahead over path_m [m]; docs/ARCHITECTURE.md#traffic-rules
  vehicle: {length_m: 4.8, width_m: 2.0, max_speed_mps: 8.0, accel_mps2: 2.6, decel_mps2: 4.5,
            sigma: 0.5, tau_s: 1.0, min_gap_m: 2.5,
            through_foe_ignore_prob: 0.0, through_ignores_left_turners: true, brake_for_ego: true,
            brake_for_ego_lookahead_s: 1.0, brake_for_ego_path_m: 45.0}

# Ego tasks: all start on the south arm. Interested vehicle groups in observation order, with the
# authors' counts (their obs dims 41 / 45 / 29) and, for the left turn, lu besides.
tasks:
  left:
    entry_lane: south_in_0
    exit_lanes: [west_out_0, west_out_1, west_out_2]
    control_distance_m: 16.667
    # + the E-W left-turners lu and rd (not in the authors' list): they wait in the box across the ego's arc
    interested: [{route: dl, count: 2}, {route: du, count: 2}, {route: ud, count: 2}, {route: ul, count: 2},
                 {route: lu, count: 2}, {route: rd, count: 2}]
    # gives way to oncoming straight traffic inside the junction (a virtual stopped vehicle before the
    # conflict zone while the gap is too short: idc_control.situation.yield_wall)
    yield_to: [ud]
  straight:
    # + the south right-turners dr beside it (not in the authors' list): they change out of the ego's lane
    entry_lane: south_in_1
    exit_lanes: [north_out_0, north_out_1, north_out_2]
    control_distance_m: 16.667
    interested: [{route: dl, count: 1}, {route: du, count: 2}, {route: ud, count: 2},
                 {route: ru, count: 2}, {route: ur, count: 2}, {route: dr, count: 2}]
  right:
    entry_lane: south_in_2
    exit_lanes: [east_out_0, east_out_1, east_out_2]
    control_distance_m: 10.0
    interested: [{route: dr, count: 1}, {route: ur, count: 2}, {route: lr, count: 2}]
