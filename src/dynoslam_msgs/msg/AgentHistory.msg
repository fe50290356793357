# Position history of one agent on a uniform time grid, oldest first.
uint32 id
geometry_msgs/Point[] positions
