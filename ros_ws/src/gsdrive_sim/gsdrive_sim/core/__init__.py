"""Simulator core: pure torch/numpy, never imports rclpy or message modules."""
