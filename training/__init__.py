"""Offline training of GSDrive policies: IL from MCAP logs, PPO with probing, evaluation."""
