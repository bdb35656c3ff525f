"""The Go2-W task. `MujicaEnv` is imported on first use only, so that configs and observation
functions (mujica.env.config, mujica.env.observations) load without the simulator."""

from mujica.env.config import EnvConfig


def __getattr__(name: str):
    if name == "MujicaEnv":
        from mujica.env.env import MujicaEnv

        return MujicaEnv
    raise AttributeError(f"module 'mujica.env' has no attribute {name!r}")


__all__ = ["EnvConfig", "MujicaEnv"]
