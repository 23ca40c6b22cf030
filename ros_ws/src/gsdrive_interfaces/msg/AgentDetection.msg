# One agent as an oriented 3D box, in the frame of the enclosing AgentDetectionArray header.

# Box centre [m].
geometry_msgs/Point center
# Box extent [m]: x = length (along the heading), y = width, z = height.
geometry_msgs/Vector3 size
# Heading about +z [rad], counter-clockwise from +x.
float64 yaw_rad
# Velocity of the box centre [m/s], same frame.
geometry_msgs/Vector3 velocity
# Class name, e.g. "car", "truck", "pedestrian", "cyclist", "barrier".
string category
# Identity that stays the same across frames of one episode.
uint32 track_id
# Confidence in [0, 1] (1 for ground-truth labels).
float32 score
