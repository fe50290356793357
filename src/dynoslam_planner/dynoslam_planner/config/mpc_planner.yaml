# Defaults of the mpc_planner node (the single source; `dynoslam launch` overrides goal with the scenario's).
mpc_planner:
  ros__parameters:
    goal: [0.0, 0.0]          # [m] map-frame goal (x, y)
    rate: 10.0                # [Hz] cmd_vel rate, on the node clock (sim time under the launcher)
    max_forecast_age: 0.5     # [s] a forecast this old (header stamp vs node clock) is shifted by its age; older: stop
    cvm_fallback: true        # predictions late or missing: CVM forecasts of slam/pedestrians (if that fresh)
    pose_timeout: 0.5         # [s] no slam/robot_pose this recent: stop
    goal_radius: 0.1          # [m] within it (estimated pose) the robot stops: PlannerConfig.stop_radius
    max_speed: 1.8            # [m/s] PlannerConfig.max_speed
    confidence: 0.3935         # PlannerConfig.confidence: probability mass of each prediction kept clear
    max_pedestrians: 30       # PlannerConfig.max_pedestrians: obstacles per solve, the nearest over the horizon
