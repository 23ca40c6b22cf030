"""GSDrive simulator: Gaussian scenes, rasterizer, dynamics, rewards (core) and the sim node (ros)."""
