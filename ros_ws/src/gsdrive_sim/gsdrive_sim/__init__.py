"""GSDrive simulator: Gaussian scenes, rasterizer, dynamics, rewards (core), sim node (ros)."""
