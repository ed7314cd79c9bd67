"""semloco: semantic-aware legged locomotion in clutter (Unitree Go2, MuJoCo, TorchRL)."""

__version__ = "0.1.0"
