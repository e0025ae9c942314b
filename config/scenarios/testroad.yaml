# A second geometry, after the paper's real-car test intersection (Sec. VI): an east-west dual
# carriageway with 4 lanes each way crossing a north-south street with 2 lanes each way.
# Nothing in the code is specific to either file.
name: testroad
description: 8-lane east-west street crossing a 4-lane north-south street (paper Sec. VI)
geodetic_origin: {latitude_deg: 31.136944, longitude_deg: 120.585, altitude_m: 0.0}

arms:
  - &ns
    id: south
    code: d
    direction_deg: -90
    stop_line_m: 22.0   # E-W carriageways are 15 m each side, plus crosswalk and corner
    length_m: 80.0
    lanes_in:
      - {movements: [left], width_m: 3.5}
      - {movements: [straight, right], width_m: 3.5}
    lanes_out: [{width_m: 3.5}, {width_m: 3.5}]
  - {<<: *ns, id: north, code: u, direction_deg: 90}
  - &ew
    id: east
    code: r
    direction_deg: 0
    stop_line_m: 16.0   # N-S carriageways are 7 m each side, plus crosswalk and corner
    length_m: 100.0
    lanes_in:
      - {movements: [left], width_m: 3.75}
      - {movements: [straight], width_m: 3.75}
      - {movements: [straight], width_m: 3.75}
      - {movements: [right], width_m: 3.75}
    lanes_out: [{width_m: 3.75}, {width_m: 3.75}, {width_m: 3.75}, {width_m: 3.75}]
  - {<<: *ew, id: west, code: l, direction_deg: 180}

junction: {x_range_m: [-16.0, 16.0], y_range_m: [-22.0, 22.0]}

signals:
  offset_s: 0.0
  groups:
    - {id: ns, movements: [south.left, south.straight, north.left, north.straight]}
    - {id: ew, movements: [east.left, east.straight, west.left, west.straight]}
    - {id: right, movements: [south.right, east.right, north.right, west.right]}
  plan:
    - {duration_s: 20.0, states: {ns: green, ew: red, right: green}}
    - {duration_s: 4.0, states: {ns: yellow, ew: red, right: green}}
    - {duration_s: 30.0, states: {ns: red, ew: green, right: green}}
    - {duration_s: 4.0, states: {ns: red, ew: yellow, right: green}}

traffic:
  veh_per_hour_per_lane: 500.0
  route_overrides: {}

tasks:
  left:
    entry_lane: south_in_0
    exit_lanes: [west_out_0, west_out_1, west_out_2, west_out_3]
    control_distance_m: 12.0
    interested: [{route: dl, count: 2}, {route: du, count: 2}, {route: ud, count: 2}, {route: ul, count: 2}]
  straight:
    entry_lane: south_in_1
    exit_lanes: [north_out_0, north_out_1]
    control_distance_m: 12.0
    interested: [{route: du, count: 2}, {route: ud, count: 2}, {route: ru, count: 2}, {route: lu, count: 2}]
  right:
    entry_lane: south_in_1
    exit_lanes: [east_out_2, east_out_3]   # a right turn ends in the two kerb-side lanes
    control_distance_m: 6.0
    interested: [{route: dr, count: 1}, {route: ur, count: 2}, {route: lr, count: 2}]
