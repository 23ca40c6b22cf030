# A batch of transforms: what /tf and /tf_static carry (tf2_msgs/msg/TFMessage).
geometry_msgs/TransformStamped[] transforms
