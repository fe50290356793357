# Planar state of one agent (the robot has id 0 in ground truth).
uint32 id
geometry_msgs/Point position
geometry_msgs/Vector3 velocity
float64 heading
float64[4] covariance  # row-major 2x2 position covariance; zeros where unknown
