"""The flight: the mission manager (manager) and its parts (start_gate, plan_runner, link_watch,
commander, reference_output, cycle_flight, resurvey_loop, resume, status_reporter;
docs/flight.md), its settings and records, the vehicle's telemetry, the setpoint stream,
receding replans in flight (replans), traffic (traffic, traffic_response), flight margins, the
cycles' records and clearances (cycles), and the mission planner that turns uploaded plans into
a verified plan (mission_planner).
"""
