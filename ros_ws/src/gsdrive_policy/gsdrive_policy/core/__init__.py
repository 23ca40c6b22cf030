"""Policy core: pure torch, never imports rclpy or message modules."""
