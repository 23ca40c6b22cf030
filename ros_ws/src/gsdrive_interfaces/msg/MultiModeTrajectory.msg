# Several candidate futures of the ego, one per mode, with a score per mode.
# header.frame_id is the ego frame at header.stamp (the stamp of the observation planned on).
std_msgs/Header header
# Points per mode and the time between consecutive points [s]: the trajectory spec.
uint32 num_points
float32 dt_s
# Row-major [num_modes, num_points, 2] (x, y) [m]; num_modes = len(mode_scores).
float32[] points_xy
# Mode probabilities (non-negative); len(points_xy) == len(mode_scores) * num_points * 2.
float32[] mode_scores
# Index of the mode that the policy chose to follow (-1: none chosen).
int32 chosen_mode
