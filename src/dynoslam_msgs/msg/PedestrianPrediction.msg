# Forecast of one pedestrian: positions at steps 1..T after the PredictionArray's header.stamp.
uint32 id
float64 dt                    # seconds between steps
geometry_msgs/Point[] mean    # T positions
float64[] covariance          # 4*T values, row-major 2x2 per step, each symmetric positive definite
