<?xml version="1.0" encoding="UTF-8"?>
<!-- SROS2 access control of the IDC stack (ros2 security generate_artifacts -p this file): each node publishes
     and subscribes exactly its topics (docs/ARCHITECTURE.md); parameter services are answered, never requested
     by another enclave; /idc/task and /idc/engage come from the operator enclave only. docs/THREAT_MODEL.md -->
<policy version="0.2.0">
  <enclaves>
    <enclave path="/idc/planner">
      <profiles>
        <profile ns="/" node="planner">
            <topics publish="ALLOW">
              <topic>idc/candidate_paths</topic>
              <topic>idc/candidate_paths/markers</topic>
              <topic>rosout</topic>
              <topic>parameter_events</topic>
              <topic>/diagnostics</topic>
            </topics>
            <topics subscribe="ALLOW">
              <topic>idc/task</topic>
              <topic>idc/ego_state</topic>
              <topic>parameter_events</topic>
            </topics>
            <services reply="ALLOW">
              <service>~/describe_parameters</service>
              <service>~/get_parameter_types</service>
              <service>~/get_parameters</service>
              <service>~/list_parameters</service>
              <service>~/set_parameters</service>
              <service>~/set_parameters_atomically</service>
              <service>~/get_type_description</service>
            </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/idc/tracker">
      <profiles>
        <profile ns="/" node="tracker">
            <topics publish="ALLOW">
              <topic>idc/control_cmd</topic>
              <topic>idc/selected_path</topic>
              <topic>idc/tracker/markers</topic>
              <topic>rosout</topic>
              <topic>parameter_events</topic>
              <topic>/diagnostics</topic>
            </topics>
            <topics subscribe="ALLOW">
              <topic>idc/ego_state</topic>
              <topic>idc/surrounding_vehicles</topic>
              <topic>idc/traffic_lights</topic>
              <topic>idc/candidate_paths</topic>
              <topic>idc/task</topic>
              <topic>parameter_events</topic>
            </topics>
            <services reply="ALLOW">
              <service>~/describe_parameters</service>
              <service>~/get_parameter_types</service>
              <service>~/get_parameters</service>
              <service>~/list_parameters</service>
              <service>~/set_parameters</service>
              <service>~/set_parameters_atomically</service>
              <service>~/get_type_description</service>
            </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/idc/bridge">
      <profiles>
        <profile ns="/" node="bridge">
            <topics publish="ALLOW">
              <topic>/clock</topic>
              <topic>idc/ego_state</topic>
              <topic>idc/surrounding_vehicles</topic>
              <topic>idc/traffic_lights</topic>
              <topic>idc/episode</topic>
              <topic>idc/engage_state</topic>
              <topic>rosout</topic>
              <topic>parameter_events</topic>
              <topic>/diagnostics</topic>
            </topics>
            <topics subscribe="ALLOW">
              <topic>idc/control_cmd</topic>
              <topic>idc/engage</topic>
              <topic>parameter_events</topic>
            </topics>
            <services reply="ALLOW">
              <service>~/describe_parameters</service>
              <service>~/get_parameter_types</service>
              <service>~/get_parameters</service>
              <service>~/list_parameters</service>
              <service>~/set_parameters</service>
              <service>~/set_parameters_atomically</service>
              <service>~/get_type_description</service>
            </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/idc/operator">
      <profiles>
        <profile ns="/" node="operator">
            <topics publish="ALLOW">
              <topic>idc/task</topic>
              <topic>idc/engage</topic>
              <topic>rosout</topic>
              <topic>parameter_events</topic>
              <topic>/diagnostics</topic>
            </topics>
            <topics subscribe="ALLOW">
              <topic>idc/engage_state</topic>
              <topic>/diagnostics</topic>
              <topic>idc/selected_path</topic>
              <topic>parameter_events</topic>
            </topics>
        </profile>
      </profiles>
    </enclave>
  </enclaves>
</policy>
