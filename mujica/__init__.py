"""mujica: multi-skill locomotion for the Unitree Go2-W (MUJICA, Li, Zhai et al.) on MuJoCo."""

__version__ = "0.1.0"
