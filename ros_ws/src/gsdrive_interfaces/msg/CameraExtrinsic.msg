# One camera of the rig: its name, its optical frame and where it sits on the vehicle.
string name
# Optical frame id (z forward, x right, y down); CameraInfo and Image carry the same id.
string frame_id
# Pose of the optical frame in the ego frame: p_ego = R * p_cam + t.
geometry_msgs/Transform transform_ego_camera
# Image size [px] and the 3x3 row-major intrinsic matrix K the rig was defined with.
uint32 width
uint32 height
float64[9] k
