# Defaults of the dynamic_slam node. Override any of them with `dynoslam launch -p dynamic_slam.NAME:=VALUE`
# or a params file of your own. Names that map to BackendConfig fields keep the field's name.
dynamic_slam:
  ros__parameters:
    window_steps: 20                 # sliding window of the smoother [steps]
    motion_prior: cvm                # pedestrian motion prior: none | cvm | learned (from predictor_service)
    acceleration_std: 1.5            # [m/s^2] CVM white-noise acceleration
    huber_k: 0.0                     # > 0: Huber-robust detections with this threshold [sigmas]
    max_missed_steps: 5              # track a pedestrian through this many missed detections
    landmark_ids: [500000, 1000000]  # [low, high): detection ids of static landmarks (the sim's posts); [0, 0]: none
    association: ids                 # ids: the detections' own | none: ids ignored, each sweep associated here (tracks from 100000, posts from 500000)
    sensor_range: 0.0                # [m] association none: the sensor's range (the launcher sets the sim's): a landmark in view and undetected 10 sweeps in a row leaves the map; 0: unknown, every landmark kept
    sensor_field_of_view: 6.283185307179586  # [rad] association none: the sensor's full width, centred on the heading
    initial_pose: [0.0, 0.0, 0.0]    # [m, m, rad] robot pose of the first step in map (the launcher sets the sim's)
    initial_pose_std: [0.001, 0.001, 0.001]  # x, y [m], theta [rad]
    fallback_odom_speed_std: 0.05    # [m/s] sigma of v when the odometry's twist covariance[0] is 0
    fallback_odom_angular_speed_std: 0.05  # [rad/s] sigma of omega when twist covariance[35] is 0
    min_track_detections: 2          # publish only pedestrians detected at least this often
    publish_predictions: true        # CVM forecasts on `predictions` (false when motion_predictor publishes them)
    forecast_horizon: 20             # CVM forecast on `predictions` [steps]
    forecast_dt: 0.1                 # [s] between forecast steps
    forecast_acceleration_density: 0.3  # [m^2/s^3] forecast white-noise acceleration q
    predictor_service: predict       # learned prior: the Predict service asked after every step (never awaited)
    prior_history_steps: 8           # learned prior: positions of history sent per pedestrian
    prior_samples: 32                # learned prior: Monte-Carlo samples asked of a stochastic model
    learned_velocity_std: 0.15       # [m/s] learned prior: sigma of a deterministic model's velocity
    learned_min_velocity_std: 0.05   # [m/s] learned prior: floor of a stochastic model's velocity sigmas
    fallback_velocity_std: 0.5       # [m/s] learned prior missing for a pedestrian: CVM guess with this sigma
    prior_gate: 0.0                  # > 0: a learned prior farther than this (squared Mahalanobis) from its detection gets the CVM guess instead (recommended 13.82)
    learned_prior_steps: undetected  # learned prior: undetected steps only (detected ones get constant velocity) | all (BackendConfig.learned_prior_steps)
    odom_timeout: 0.3                # [s wall] detections wait this long for their odometry, then step without it
    time_jump_reset: 1.0             # [s] detections this much older than the last step, confirmed by the next sweep, restart the graph (bag loop)
    time_jump_forward: 10.0          # [s] detections this much after the last step: dropped, unless the next sweep confirms (then a restart)
    max_detections: 30               # per sweep; the farthest beyond this are dropped with a warning (bounds a step's time and memory)
    publish_after_subscribers: 0     # hold the outputs until each output topic has this many subscribers ...
    publish_timeout: 15.0            # [s wall] ... or this long, then publish anyway (with a warning)
