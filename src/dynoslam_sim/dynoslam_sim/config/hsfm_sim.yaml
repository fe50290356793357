# Defaults of the hsfm_sim node (evaluation-protocol.md reference scenario). Override any of them with
# `dynoslam launch -p hsfm_sim.NAME:=VALUE` or a params file of your own.
hsfm_sim:
  ros__parameters:
    seed: 0                      # episode seed: scenario, waypoints and sensor noise
    num_pedestrians: -1          # -1: uniform in [1, 15] drawn from the seed
    landmarks: 8                 # static posts, detected with ids from 500000 (0: none, the scenario before them)
    landmark_layout: perimeter   # perimeter (square ring at 5.5 m, corners first) | scattered (seeded, in that square)
    max_duration: 25.0           # [s] episode time limit; <= 0 runs until the goal is reached
    goal_radius: 0.3             # [m]
    real_time_factor: 1.0        # simulated seconds per wall second
    exit_at_episode_end: true    # end the process (and so the launch) when the episode ends
    autopilot: true              # go-to-goal controller drives the robot until the first cmd_vel arrives
    cmd_vel_timeout: 0.5         # [s] once commanded externally, stop if cmd_vel is older than this
    start_after_subscribers: 0   # wait until every published topic has this many subscribers (e.g. the recorder) ...
    start_after_sensor_subscribers: 0  # ... and odom and detections this many (e.g. recorder + backend: 2)
    start_timeout: 15.0          # [s wall] then start anyway, with a warning
    wait_for_start: false        # start paused: announce readiness once subscribed, run on SIGUSR1 (the launcher's)
    physics_dt: 0.01             # [s]
    steps_per_tick: 10           # control/sensing period = physics_dt * steps_per_tick
    speed_clip_factor: 1.5       # pedestrian |v| <= factor * desired speed; 0 disables the clip
    robot_visible: true          # pedestrians react to the robot
    odom_speed_std: 0.05         # [m/s]
    odom_angular_speed_std: 0.05 # [rad/s]
    max_range: 10.0              # [m]
    field_of_view: 6.283185307179586  # [rad] full width, centred on the robot heading
    range_std: 0.05              # [m]
    bearing_std: 0.02            # [rad]
    miss_probability: 0.0
    clutter_rate: 0.0            # mean false detections per sweep
    association: ids             # ids: every detection carries its agent's id | none: all ids 0 (dynamic_slam.association: none)
