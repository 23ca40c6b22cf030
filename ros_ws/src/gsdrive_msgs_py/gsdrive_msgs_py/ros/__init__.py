"""ROS 2 side of the wire contract: names, QoS presets, codecs, MCAP record/replay."""
