"""Physics backends behind one `Simulator` protocol. Nothing above this folder imports a backend's
physics library; `make_simulator` picks one by name."""

from __future__ import annotations

from mujica.sim.base import ResetState, Simulator


def make_simulator(backend: str, model, num_envs: int, **kwargs) -> Simulator:
    """`model`: an MjModel (see mujica.sim.scene.build_model) or an MJCF path."""
    if backend == "cpu":
        from mujica.sim.cpu import BatchSimulator

        return BatchSimulator(model, num_envs, **kwargs)
    raise ValueError(f"unknown simulator backend '{backend}' (available: cpu)")


__all__ = ["ResetState", "Simulator", "make_simulator"]
