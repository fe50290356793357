# One range-bearing detection of a pedestrian, in the robot frame (base_link).
uint32 id            # sensor-provided association id
float64 range        # metres
float64 bearing      # radians, counter-clockwise from the robot's x axis
float64 range_std    # metres
float64 bearing_std  # radians
