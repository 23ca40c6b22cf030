# The policy's action: one anchor on each axis of the anchor grid, i.e. the next waypoint.
# header.stamp is the stamp of the observation this action answers (lockstep uses it);
# header.frame_id is the ego frame at that instant.
std_msgs/Header header
uint32 anchor_x_index
uint32 anchor_y_index
# The waypoint the indices select [m], ego frame (x forward, y left).
float64 waypoint_x_m
float64 waypoint_y_m
# Hash of the anchor grid the indices refer to; a receiver with another grid rejects it.
string anchor_grid_hash
