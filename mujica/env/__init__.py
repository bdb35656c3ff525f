from mujica.env.config import EnvConfig
from mujica.env.env import MujicaEnv

__all__ = ["EnvConfig", "MujicaEnv"]
