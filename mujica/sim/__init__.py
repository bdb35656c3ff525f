"""Physics backends behind one `Simulator` protocol. Nothing above this folder imports a backend's
physics library; `make_simulator` picks one by name."""

from __future__ import annotations

from mujica.sim.base import ResetState, Simulator


def make_simulator(backend: str, model, num_envs: int, **kwargs) -> Simulator:
    """`model`: an MjModel (see mujica.sim.scene.build_model) or an MJCF path. "warp" takes `device`
    (default: CUDA when available) and needs the `gpu` extra."""
    if backend == "cpu":
        from mujica.sim.cpu import BatchSimulator

        kwargs.pop("device", None)
        return BatchSimulator(model, num_envs, **kwargs)
    if backend == "warp":
        try:
            from mujica.sim.warp import WarpSimulator
        except ImportError as err:
            raise ImportError(f"the warp backend needs the gpu extra (pip install -e '.[gpu]'): {err}") from err
        return WarpSimulator(model, num_envs, **kwargs)
    raise ValueError(f"unknown simulator backend '{backend}' (available: cpu, warp)")


def default_backend() -> str:
    """warp when CUDA and MuJoCo Warp are both there, else cpu."""
    import importlib.util

    import torch

    return "warp" if torch.cuda.is_available() and importlib.util.find_spec("mujoco_warp") else "cpu"


__all__ = ["ResetState", "Simulator", "default_backend", "make_simulator"]
