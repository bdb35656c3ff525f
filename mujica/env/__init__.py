"""The Go2-W task. `EnvConfig` and `MujicaEnv` are imported on first use only: configs and observation
functions (mujica.env.config, mujica.env.observations) load without the simulator, and the skills
(mujica/skills/, which mujica.env.config reads) can use the env's reward terms and success rules
whichever is imported first."""


def __getattr__(name: str):
    if name == "EnvConfig":
        from mujica.env.config import EnvConfig

        return EnvConfig
    if name == "MujicaEnv":
        from mujica.env.env import MujicaEnv

        return MujicaEnv
    raise AttributeError(f"module 'mujica.env' has no attribute {name!r}")


__all__ = ["EnvConfig", "MujicaEnv"]
