"""Vehicle and simulation bridge for Integrated Decision and Control: CAN interface with DBC, RTK to map frame,
ego-state fusion, SUMO co-simulation, command gate and a simulated vehicle."""
