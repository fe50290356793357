"""HSFM crowd simulator: a ROS-free numpy core and the `hsfm_sim` node that wraps it."""
