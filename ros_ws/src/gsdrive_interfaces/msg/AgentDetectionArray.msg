# All agents seen at one instant. header.frame_id is the frame of every box (the ego frame,
# "base_link", for the simulator and the policy); header.stamp is the observation time.
std_msgs/Header header
AgentDetection[] detections
