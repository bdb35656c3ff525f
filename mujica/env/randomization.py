"""Domain randomization (paper Table II), per environment, uniform in the configured ranges.

At every episode start: friction, base mass and motor gains are drawn and written to the simulator.
MuJoCo has one Coulomb coefficient for sticking and sliding alike, so the static and dynamic draws
are averaged into it: the contact gets the middle of the two (0.5-0.9 over the paper's ranges).
During the episode: an external force on the base, redrawn every 2-3 s and held in between; and a push
(a velocity change along world x or y) every 8-12 s. Each robot keeps its own timers.
"""

from __future__ import annotations

import torch

from mujica import robot
from mujica.env.config import RandomizationConfig
from mujica.sim import Simulator


class DomainRandomizer:
    def __init__(self, cfg: RandomizationConfig, sim: Simulator, dt: float, generator: torch.Generator):
        self.cfg, self.sim, self.dt, self.generator = cfg, sim, dt, generator
        n = sim.num_envs
        self.friction = torch.full((n,), float("nan"))  # nan: nominal model value
        self.base_mass_bias = torch.zeros(n)
        self.motor_gain = torch.ones(n, robot.NUM_JOINTS)
        self.force = torch.zeros(n, 3)
        self.force_timer = torch.full((n,), float("inf"))
        self.push_timer = torch.full((n,), float("inf"))
        self.pushes_total = 0

    def _uniform(self, bounds: tuple[float, float], *shape: int) -> torch.Tensor:
        lo, hi = bounds
        return lo + (hi - lo) * torch.rand(*shape, generator=self.generator)

    def reset(self, env_ids: torch.Tensor) -> None:
        """New parameters and timers for the robots starting an episode."""
        c, n = self.cfg, len(env_ids)
        if n == 0:
            return
        params = {}
        if c.friction:
            static, dynamic = self._uniform(c.static_friction, n), self._uniform(c.dynamic_friction, n)
            self.friction[env_ids] = params["friction"] = 0.5 * (static + dynamic)
        if c.base_mass:
            self.base_mass_bias[env_ids] = params["base_mass_offset"] = self._uniform(c.base_mass_bias, n)
        if c.motor_gain:
            self.motor_gain[env_ids] = params["motor_gain"] = self._uniform(c.motor_gain_range, n, robot.NUM_JOINTS)
        if params:
            self.sim.set_params(env_ids, **params)
        if c.external_force:
            self.force[env_ids] = self._uniform(c.force_range, n, 3)
            self.force_timer[env_ids] = self._uniform(c.force_interval_s, n)
        if c.push:
            self.push_timer[env_ids] = self._uniform(c.push_interval_s, n)

    def step(self) -> None:
        """Once per policy step, before the physics: redraw due forces, push due robots."""
        c = self.cfg
        if c.external_force:
            self.force_timer -= self.dt
            due = (self.force_timer <= 0).nonzero().flatten()
            if len(due):
                self.force[due] = self._uniform(c.force_range, len(due), 3)
                self.force_timer[due] += self._uniform(c.force_interval_s, len(due))
            self.sim.set_base_force(self.force)  # every step: a reset clears the simulator's copy
        if c.push:
            self.push_timer -= self.dt
            due = (self.push_timer <= 0).nonzero().flatten()
            if len(due):
                delta = torch.zeros(len(due), 3)
                axis = torch.randint(0, 2, (len(due),), generator=self.generator)
                delta[torch.arange(len(due)), axis] = self._uniform(c.push_velocity, len(due))
                self.sim.add_base_velocity(due, delta)
                self.push_timer[due] += self._uniform(c.push_interval_s, len(due))
                self.pushes_total += len(due)
