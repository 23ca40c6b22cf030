# The surround camera rig. header.frame_id is the ego frame; published latched.
std_msgs/Header header
CameraExtrinsic[] cameras
