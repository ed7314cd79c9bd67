"""Reinforcement learning: observation and reward transforms, networks, two-stage PPO."""
