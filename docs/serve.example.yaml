# An example configuration for `serve --config FILE` and `plan-mission FILE --config FILE`:
# a quadrotor surveying at up to 8 m/s over hundreds of metres. Every key is optional; a key
# left out keeps its default (shown in the comments). serve and plan-mission check the file
# before anything starts: a bad key or value is named with its line. Try it with
#   python -m mission_server plan-mission ../shared/missions/survey-k12.plan --config docs/serve.example.yaml

server:
  vehicle: udpout:127.0.0.1:14560      # the autopilot's MAVLink link (--vehicle wins)
  gcs: udpout:127.0.0.1:14550          # the ground station's link (QGroundControl's default port)
  state_dir: none                      # plans and flight records kept for a restart (default: XDG state dir)

mission_spec:                          # how an uploaded mission becomes the MTL specification
  vehicle: quadrotor                   # quadrotor, car (planned as the exact unicycle it drives),
                                       # unicycle, car_linearized (the seed paper's) or double_integrator
  dt: 1.0                              # s per step (0.5): longer steps, fewer of them, for long flights
  auto_dt: true                        # a mission too long for dt: planned at a longer step, with a note
  default_radius: 2.0                  # m, a task's radius when the item gives none (1.0)
  ordered: false                       # true: the tasks in mission order (!T2 U T1 ...)
  end_at_home: true                    # end at the rally point (else home)
  vehicle_config:                      # merged over the shipped quadrotor block, key by key
    bounds:
      velocity: 8.0                    # m/s along each axis (2.0)
      angle: 0.35                      # rad of tilt, about g tan(0.35) = 3.6 m/s^2 of acceleration (0.3)
      z: [0.5, 60.0]                   # m above home, the altitude band (0.5 .. 3.0); the flight
                                       # altitude is the mission's (NAV_TAKEOFF, else the first task's)
  max_distance: 5000.0                 # m, farthest task accepted from home (20000)

mission_manager:                       # how the mission is planned and flown
  time_limit: 30.0                     # s for the first plan, everything included (30)
  margin: 0.3                          # m into task areas and clear of no-fly zones and fence (0.2)
  derate: 0.75                         # share of the velocity bounds the plan may use (0.75)
  improve_time: 10.0                   # s of full-MILP improvement for plans up to 200 steps (15)
  backend: scip                        # solver of the staged plan's windows (scip)
  replan_backend: scip                 # solver of the in-flight window replans (scip)
  window: 20                           # steps of an in-flight replan window (10)
  window_milp: background              # its MILP after the replan (background) or inside it (inline)
  resurvey: false                      # true or a number: fly the survey again and again
  push_geofence: true                  # give the fence and rally plans to the autopilot too (false)

traffic:                               # ADS-B aircraft become moving no-fly zones
  radius: 30.0                         # m around each aircraft (15)
  height: 15.0                         # m above and below it (15)
