"""GSDrive-ROS wire contract: `core` (pure types) and `ros` (names, QoS, codecs, MCAP)."""
