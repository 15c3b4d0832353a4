"""Learned triggers (PPO with Stable-Baselines3)."""
