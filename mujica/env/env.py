"""`MujicaEnv`: the Go2-W task as an rsl_rl `VecEnv`, batched over environments.

One step: clip the action, turn it into PD targets, then for each of the 4 physics substeps compute
the PD torque, clip it to the DC-motor envelope and step the physics; then read the state once,
compute rewards, costs and terminations, reset finished environments and build observations.

Every robot has one of the registered skills (mujica/skills/), fixed by its terrain row (or
`EnvConfig.flat_skill` on flat ground): its indicator zeta, its commands, its episode length, its
reward terms, its costs, its termination rule, its success detector and its own per-robot state
(`skill_states`).
"""

from __future__ import annotations

import contextlib
import dataclasses

import torch
from tensordict import TensorDict
from rsl_rl.env import VecEnv

from mujica import robot
from mujica.env import rewards as terms
from mujica import rotations
from mujica.env.config import EnvConfig
from mujica.env import observations
from mujica.env.curriculum import Curriculum, commanded_displacement
from mujica.env.randomization import DomainRandomizer
from mujica.env.success import SuccessTracker, episode_record
from mujica.motor import Motor, configure_actuators
from mujica.sim import ResetState, make_simulator
from mujica.sim.scene import build_model
from mujica.skills import REGISTRY, by_name, grid_rows, per_robot
from mujica.terrain import FlatGround, Ground, Layout, TerrainGrid

# Where a recovery robot is dropped, the ground is sampled over a leg's reach (0.6 m) around it.
_REACH = torch.linspace(-0.6, 0.6, 5)
MAX_POSTURE_DRAWS = 10  # 19 % of uniform postures self-collide (2,000 drawn): 10 draws leave ~6e-8
DROP_CLEARANCE_POINTS = torch.stack(torch.meshgrid(_REACH, _REACH, indexing="ij"), -1).reshape(-1, 2)


class MujicaEnv(VecEnv):
    """Runs on the simulator's device: the CPU for mujoco.batch, the Warp backend's device otherwise
    (every tensor, and the random generator, live there; `_on_device` makes it the default for the
    tensors the env creates).

    `layout`: explicit ground (mujica.terrain.Layout) instead of cfg.ground, for evaluation tasks and
    courses: no curriculum; the caller places the robots (`set_starts`), gives them their skills
    (`assign_skills`) and, if it likes, scripts their commands (`command_script`), then `restart()`s."""

    def __init__(self, cfg: EnvConfig, device: str | None = None, layout: Layout | None = None):
        self.cfg = cfg
        self.num_envs = cfg.num_envs
        self.num_actions = robot.NUM_JOINTS
        if layout is not None:
            self.terrain = layout
        elif cfg.ground == "grid":
            self.terrain = TerrainGrid(cfg.terrain, grid_rows(cfg.skills))
        else:
            self.terrain = FlatGround()
        ground = getattr(self.terrain, "ground", None)  # None on the MJCF's plane
        model = build_model(ground)
        configure_actuators(model, cfg.motor)  # the model's DC motors take this run's gains and envelope
        sim_kwargs = {"num_threads": cfg.num_threads, "ground": ground}
        if cfg.backend == "warp" and (device or cfg.sim_device != "auto"):
            sim_kwargs["device"] = device or cfg.sim_device
        self.sim = make_simulator(cfg.backend, model, cfg.num_envs, **sim_kwargs)
        self.device = self.sim.device
        with self._on_device():
            self._build(cfg)

    def view_model(self):
        """A model for pictures of this env's robots: the same robot, on its ground with every box a
        static geom coloured by height (each simulation holds only the boxes near its own robot)."""
        ground = getattr(self.terrain, "ground", None)
        return build_model(ground, pool=False) if isinstance(ground, Ground) else self.sim.model

    def _on_device(self):
        """Tensors created inside default to the env's device (nothing to do on the CPU)."""
        return contextlib.nullcontext() if self.device.type == "cpu" else torch.device(self.device)

    def _build(self, cfg: EnvConfig) -> None:
        self.skills = tuple(REGISTRY)  # the skills registered now: a robot's skill is an index into these
        names = self.skill_names = tuple(s.name for s in self.skills)
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.seed)
        if hasattr(self.terrain, "ground"):
            self.terrain.ground.to(self.device)
        if isinstance(self.terrain, TerrainGrid):
            skills, kinds = zip(*self.terrain.rows)
            by_goal = [by_name(s).curriculum == "goal" for s in skills]
            rehearses = [by_name(s).rehearses for s in skills]
            self.curriculum = Curriculum(cfg.curriculum, list(skills), list(kinds), cfg.num_envs,
                                         len(self.terrain.levels), self.generator, by_goal, rehearses)
            row_skill = torch.tensor([names.index(s) for s in skills])
            skill = row_skill[self.curriculum.rows]  # training: a robot's skill is its terrain row's
        else:
            self.curriculum = None
            skill = torch.full((cfg.num_envs,), names.index(cfg.flat_skill))
        self._drop_offsets = DROP_CLEARANCE_POINTS.to(self.device)
        self._down = torch.tensor([0.0, 0.0, -1.0]).expand(cfg.num_envs, 3)
        self.dt = self.sim.dt * cfg.decimation  # policy period, 0.02 s
        self.motor = Motor(cfg.motor, cfg.num_envs, self.device)
        self.randomizer = DomainRandomizer(cfg.randomization, self.sim, self.dt, self.generator)
        self.success = SuccessTracker(cfg.skills, self.skills, skill, self.dt)
        self.default_joint_pos = torch.tensor(robot.DEFAULT_JOINT_POS)
        self._trunk = [robot.SEGMENTS.index(s) for s in cfg.terminate_on_contact]
        self.skill_rewards = {s.name: s.reward_weights(cfg.skills) for s in self.skills}
        self.cost_names = tuple(terms.COSTS)
        self.assign_skills(skill)

        n = self.num_envs
        self.episode_length_buf = torch.zeros(n, dtype=torch.long)
        self.episode_step_limit = self.max_episode_steps.clone()  # this episode's length (spread_episode_starts)
        self.full_episode = torch.ones(n, dtype=torch.bool)  # runs its skill's whole length from its start
        self.commands = torch.zeros(n, 3)
        self.command_timer = torch.zeros(n)
        self.skill_states = {s.name: s.new_state(n) for s in self.skills if s.new_state is not None}
        self.actions = torch.zeros(n, self.num_actions)
        self.last_actions = torch.zeros_like(self.actions)
        self.at_torque_limit = torch.zeros(n, robot.NUM_JOINTS, dtype=torch.bool)
        self.desired_torque = torch.zeros(n, robot.NUM_JOINTS)
        self.passive = torch.zeros(n, dtype=torch.bool)
        self.diverged = torch.zeros(n, dtype=torch.bool)
        self.terminated = torch.zeros(n, dtype=torch.bool)
        self.wheel_air_time = torch.zeros(n, 4)
        self.last_wheel_air_time = torch.zeros(n, 4)
        self.wheel_first_contact = torch.zeros(n, 4, dtype=torch.bool)
        self.episode_start_xy = torch.zeros(n, 2)
        self.start_ground = torch.zeros(n)  # ground height under the spawn point
        self.commanded_xy = torch.zeros(n, 2)  # world displacement an ideal tracker of the commands would make
        self.at_limit_joint_steps = torch.zeros(n)  # this episode's joint-steps at the DC-motor limit
        self.active_joint_steps = torch.zeros(n)  # ... and with the motors on
        # without a curriculum: where each robot starts (set_starts), the height of the platform a goal
        # may need, and a command script, if any
        self.start_xy = torch.zeros(n, 2)
        self.start_yaw = torch.full((n,), torch.nan)  # NaN: a random heading
        self.platform_height = torch.zeros(n)
        self.command_script = None
        self.episode_sums = {
            f"{s}/{name}": torch.zeros(n) for s in names for name in (*self.skill_rewards[s], *self.cost_names)
        }
        self._read_state()
        self.last_joint_vel = self.joint_vel
        self.reset_envs(torch.arange(n))
        self._obs = self._observations()

    # --- skill assignment ------------------------------------------------------------------
    def assign_skills(self, skill: torch.Tensor) -> None:
        """Give every robot a skill (indices into `self.skills`): its episodes, commands, rewards,
        costs, termination and success follow it from its next reset on. Training assigns by terrain
        row; evaluation by its task. The indicator zeta is reset to each skill's own value."""
        with self._on_device():
            self._assign_skills(skill)

    def _assign_skills(self, skill: torch.Tensor) -> None:
        cfg, skills = self.cfg, self.skills
        self.skill = skill.to(self.device).long()
        self.is_skill = {s.name: self.skill == i for i, s in enumerate(skills)}
        self.zeta = per_robot(self.skill, [s.config(cfg.skills).indicator for s in skills])[:, None]
        self.max_episode_steps = per_robot(self.skill, [round(s.config(cfg.skills).episode_length_s / self.dt)
                                                        for s in skills])
        self.max_episode_length = int(self.max_episode_steps.max())
        self.passive_steps = per_robot(self.skill, [round(s.passive_s(cfg.skills) / self.dt) for s in skills])
        self.terminates_on_trunk = per_robot(self.skill, [s.terminates_on_trunk_contact for s in skills])
        self.starts_in_air = per_robot(self.skill, [s.start == "drop" for s in skills])
        self.resamples_commands = per_robot(self.skill, [s.resamples_commands for s in skills])
        # a dropped robot's height above the ground (low, span) and its spread around the tile centre
        # come from its skill's config (drop_height, spawn_spread); standing robots spread spawn_noise
        self._drop = per_robot(self.skill, [self._drop_settings(s.config(cfg.skills)) if s.start == "drop"
                                            else (0.0, 0.0, cfg.init.spawn_noise) for s in skills])
        self._cost_mask = torch.stack(
            [per_robot(self.skill, [c in s.costs for s in skills]) for c in self.cost_names], 1).float()
        self.success.assign(self.skill)

    @staticmethod
    def _drop_settings(cfg) -> tuple[float, float, float]:
        low, high = cfg.drop_height
        return low, high - low, cfg.spawn_spread

    def set_starts(self, xy: torch.Tensor, yaw: torch.Tensor | None = None,
                   platform_height: torch.Tensor | None = None) -> None:
        """Without a curriculum: every robot's start point (N, 2) on the ground (a dropped robot
        falls from above it), heading (N,) (None or NaN: random) and, for climbing, the height of
        the platform it is to climb (its success test). Applies from the next reset on."""
        if self.curriculum is not None:
            raise RuntimeError("the curriculum places robots on the training grid: set_starts is for layouts")
        n, on = self.num_envs, dict(device=self.device, dtype=torch.float32)
        self.start_xy = xy.to(**on).reshape(n, 2).clone()
        self.start_yaw = torch.full((n,), torch.nan, **on) if yaw is None else yaw.to(**on).reshape(n).clone()
        if platform_height is not None:
            self.platform_height = platform_height.to(**on).reshape(n).clone()

    def restart(self) -> TensorDict:
        """Start a new episode for every robot now (after set_starts, assign_skills or a new command
        script); the observations of that first step."""
        with self._on_device():
            self._reset_envs(torch.arange(self.num_envs))
            self._obs = self._observations()
        return self._obs

    def set_skill_indicator(self, env_ids: torch.Tensor, value: torch.Tensor | float) -> None:
        """Set the indicator zeta the policy observes for env_ids, at any step (the stage-2 selector's
        choice); the robots' tasks (rewards, commands, episodes) stay as assigned. Observations
        already returned are not changed: the next step's carry it."""
        self.zeta[env_ids.to(self.device), 0] = torch.as_tensor(value, dtype=self.zeta.dtype, device=self.device)

    def spread_episode_starts(self) -> None:
        """Start the current episodes at random points of their length (rsl_rl's init_at_random_ep_len),
        so resets spread out instead of every robot timing out together. A skill that starts with a
        passive fall keeps its fall and runs a first episode of random length instead. These first episodes are
        not full (`full_episode`): their success and curriculum moves are not counted."""
        with self._on_device():
            fraction = torch.rand(self.num_envs, generator=self.generator)
            falls = self.passive_steps > 0
            self.episode_length_buf[:] = torch.where(falls, 0, (fraction * self.max_episode_steps).long())
            # the motors-on part of a first episode runs 1 to max_episode_steps steps, so the episodes after
            # it start at every point of the cycle: capped at the episode's own motors-on part, the falls
            # bunched into two thirds of it and the recovery robots' J_C swung 0.05-0.5 with a 6 s period
            first = self.passive_steps + (fraction * self.max_episode_steps).long().clamp(min=1)
            self.episode_step_limit[:] = torch.where(falls, first, self.max_episode_steps)
            self.full_episode[:] = False

    # --- VecEnv ----------------------------------------------------------------------------
    def get_observations(self) -> TensorDict:
        return self._obs

    def action_envelope(self) -> tuple[torch.Tensor, torch.Tensor]:
        """For the next step: (N, 4, 16) its first substep's torque as an affine function of the action
        with the envelope (`Motor.action_envelope`), and (N,) which robots will have their motors on."""
        with self._on_device():
            envelope = self.motor.action_envelope(self.joint_pos, self.joint_vel, self.sim.motor_gain)
            return envelope, self.episode_length_buf >= self.passive_steps

    def step(self, actions: torch.Tensor):
        with self._on_device():
            return self._step(actions)

    def _step(self, actions: torch.Tensor):
        cfg = self.cfg
        self.last_actions = self.actions
        self.actions = actions.to(torch.float32).clamp(-cfg.clip_actions, cfg.clip_actions)
        self.last_joint_vel = self.joint_vel
        # recovery robots fall with their motors off for the first seconds
        self.passive = self.episode_length_buf < self.passive_steps
        active = ~self.passive
        target = self.motor.targets(self.actions)
        self.randomizer.step()
        # the model's DC motors run the PD law and the envelope in every substep: one physics call.
        # The DC-motor cost sees the first substep (its state is this one) and the last (left visible)
        gain = self.sim.motor_gain
        _, at_first = self.motor.saturation(target, self.joint_pos, self.joint_vel, gain)
        self.motor.write(self.sim, gain, active, self.joint_pos)
        self.sim.step(target, cfg.decimation)
        desired, at_last = self.motor.saturation(target, *self.sim.actuator_state, gain)
        self.at_torque_limit = (at_first | at_last) & active[:, None]
        self.at_limit_joint_steps += self.at_torque_limit.sum(1)
        self.active_joint_steps += active * float(robot.NUM_JOINTS)
        self.desired_torque = desired * active[:, None]
        self.diverged = diverged = self.sim.take_failed()
        self._read_state()
        self.episode_length_buf += 1
        self._track_air_time()

        self.terminated = (self.trunk_contact & self.terminates_on_trunk) | diverged
        time_outs = (self.episode_length_buf >= self.episode_step_limit) & ~self.terminated
        reward = self._rewards()
        # a cost applies to the robot-steps of the skills it constrains, with the motors on; a failed
        # simulation's state means nothing
        cost_applies = (self._cost_mask > 0) & (active & ~diverged)[:, None]
        costs = torch.stack([terms.COSTS[name](self) for name in self.cost_names], 1) * cost_applies
        for s in self.skill_names:
            for i, name in enumerate(self.cost_names):
                self.episode_sums[f"{s}/{name}"] += costs[:, i] * self.is_skill[s]
        self.success.update(self)

        self.commanded_xy += commanded_displacement(rotations.yaw(self.base_quat), self.commands, self.dt)
        dones = self.terminated | time_outs
        done_ids = dones.nonzero().flatten()
        success = torch.zeros(self.num_envs, dtype=torch.bool)
        success[done_ids] = self.success.success(done_ids, time_outs[done_ids])
        episodes = {"env_ids": done_ids, **episode_record(self, done_ids, time_outs, success[done_ids])}
        # the last observation of each ending episode, before its robot respawns (for bootstrapping
        # time-outs and for the estimator's o_{t+1}); diverged robots' states are not worth reading
        terminal = self._observations(done_ids)
        terminal["critic"][diverged[done_ids]] = 0.0
        terminal["policy"][diverged[done_ids]] = 0.0
        extras = {"time_outs": time_outs, "costs": costs, "cost_applies": cost_applies, "success": success,
                  "diverged": diverged,
                  "terminal_ids": done_ids, "terminal_obs": terminal, "episodes": episodes,
                  "log": self._episode_log(episodes)}
        # a failed simulation's position says nothing; a shortened first episode is no fair test
        self._update_curriculum(done_ids[~diverged[done_ids] & self.full_episode[done_ids]])
        self.command_timer -= self.dt
        if self.command_script is None:
            self._resample_commands((self.command_timer <= 0).nonzero().flatten())
        self.reset_envs(done_ids)
        self._follow_commands()
        self._obs = self._observations()
        return self._obs, reward, dones.long(), extras

    def _rewards(self) -> torch.Tensor:
        """Each skill's weighted terms on its own robots; none while a recovery robot falls passively,
        none for a failed simulation (its state may not even be finite)."""
        values = {}
        reward = torch.zeros(self.num_envs)
        for s in self.skill_names:
            mask = self.is_skill[s] & ~self.passive & ~self.diverged
            for name, weight in self.skill_rewards[s].items():
                if name not in values:
                    values[name] = terms.REWARDS[name](self)
                value = torch.where(mask, values[name] * (weight * self.dt), 0.0)
                self.episode_sums[f"{s}/{name}"] += value
                reward += value
        return reward

    # --- state -----------------------------------------------------------------------------
    def _read_state(self) -> None:
        """Everything rewards and observations need, read from the simulator once per step."""
        sim = self.sim
        self.joint_pos = sim.joint_pos
        self.joint_vel = sim.joint_vel
        self.base_pos = sim.base_pos
        self.base_quat = sim.base_quat
        self.base_lin_vel_b = sim.base_lin_vel_b
        self.base_ang_vel_b = sim.base_ang_vel_b
        self.projected_gravity = rotations.rotate_inverse(self.base_quat, self._down)
        self.contact = sim.contact
        self.trunk_contact = self.contact[:, self._trunk].any(1)
        self.applied_torque = sim.applied_torque
        self.base_height = self.base_pos[:, 2] - self.terrain.height(self.base_pos[:, :2])  # above the ground
        wheels = sim.segment_pos[:, -4:]  # wheel axle centres
        self.wheel_ground_distance = wheels[..., 2] - self.terrain.height(wheels[..., :2]) - robot.WHEEL_RADIUS

    def _track_air_time(self) -> None:
        """Seconds each wheel has been off the ground; which wheels touched down this step."""
        touching = self.contact[:, -4:]
        self.wheel_first_contact = touching & (self.wheel_air_time > 0)
        self.last_wheel_air_time = self.wheel_air_time + self.dt
        self.wheel_air_time = torch.where(touching, 0.0, self.last_wheel_air_time)

    def reset_envs(self, env_ids: torch.Tensor) -> None:
        """Start new episodes for env_ids, as each robot's skill starts: "standing" on the ground,
        random yaw, posture near the default, small velocities; "drop" in the air, any orientation,
        any leg posture (the drop's heights and spread are in the dropping skill's config)."""
        with self._on_device():
            self._reset_envs(env_ids.to(self.device))

    def _reset_envs(self, env_ids: torch.Tensor) -> None:
        n = len(env_ids)
        if n == 0:
            return
        init = self.cfg.init
        u = lambda *shape: 2.0 * torch.rand(*shape, generator=self.generator) - 1.0  # noqa: E731
        # every draw is made for all n robots, whatever their start: the random stream stays the same
        dropped = self.starts_in_air[env_ids]
        joint_pos = self.default_joint_pos.expand(n, -1) + init.joint_pos_noise * u(n, robot.NUM_JOINTS)
        fallen = self._random_leg_posture(n)
        joint_pos[:, : robot.NUM_LEG_JOINTS] = torch.where(dropped[:, None], fallen, joint_pos[:, : robot.NUM_LEG_JOINTS])
        joint_pos[:, list(robot.WHEEL_IDS)] = 0.0
        base_pos = torch.zeros(n, 3)
        if self.curriculum is not None:
            rows, levels = self.curriculum.rows[env_ids], self.curriculum.levels[env_ids]
            # dropped robots land anywhere on the tile, on its terrain, not only the flat centre
            spread = self._drop[env_ids, 2:3]
            base_pos[:, :2] = self.terrain.tile_origin(rows, levels) + spread * u(n, 2)
        else:
            base_pos[:, :2] = self.start_xy[env_ids]
        for i, skill in enumerate(self.skills):
            if skill.on_reset is not None:
                skill.on_reset(self, env_ids, self.skill[env_ids] == i)
        ground = self.terrain.height(base_pos[:, :2])
        # dropped: clear of the highest ground within a leg's reach, whatever the orientation
        reach = self.terrain.height(base_pos[:, None, :2] + self._drop_offsets).amax(1)
        drop = self._drop[env_ids, 0] + self._drop[env_ids, 1] * torch.rand(n, generator=self.generator)
        base_pos[:, 2] = torch.where(dropped, reach + drop, ground + init.base_height)
        tumbled = rotations.random_quat(n, self.generator)
        yaw = torch.pi * u(n)
        if self.curriculum is None:
            yaw = torch.where(torch.isnan(self.start_yaw[env_ids]), yaw, self.start_yaw[env_ids])
        quat = torch.where(dropped[:, None], tumbled, rotations.from_yaw(yaw))
        velocity = torch.where(dropped[:, None], 0.0, init.base_vel_noise)
        state = ResetState(
            base_pos=base_pos,
            base_quat=quat,
            joint_pos=joint_pos,
            joint_vel=torch.zeros(n, robot.NUM_JOINTS),
            base_lin_vel=velocity * u(n, 3),
            base_ang_vel=velocity * u(n, 3),
        )
        self.sim.reset(env_ids, state)
        self._untangle(env_ids, dropped, state)
        self.randomizer.reset(env_ids)
        self.success.reset(env_ids)
        self.episode_start_xy[env_ids] = base_pos[:, :2]
        self.start_ground[env_ids] = ground
        self.commanded_xy[env_ids] = 0.0
        self.at_limit_joint_steps[env_ids] = 0.0
        self.active_joint_steps[env_ids] = 0.0
        self.episode_length_buf[env_ids] = 0
        self.episode_step_limit[env_ids] = self.max_episode_steps[env_ids]
        self.full_episode[env_ids] = True
        self.actions[env_ids] = 0.0
        self.last_actions[env_ids] = 0.0
        self.wheel_air_time[env_ids] = 0.0
        for buf in self.episode_sums.values():
            buf[env_ids] = 0.0
        self._read_state()
        self._resample_commands(env_ids)  # after the state: scripts and climbing read the new heading

    def _random_leg_posture(self, n: int) -> torch.Tensor:
        """(n, 12) leg angles uniform in their joint ranges: a fallen robot's posture."""
        lo, hi = torch.tensor(robot.LEG_JOINT_RANGES).unbind(1)
        return lo + (hi - lo) * torch.rand(n, robot.NUM_LEG_JOINTS, generator=self.generator)

    def _untangle(self, env_ids: torch.Tensor, dropped: torch.Tensor, state: ResetState) -> None:
        """Dropped robots whose random posture puts two of their own segments inside each other (self-
        collision is on) draw again, up to MAX_POSTURE_DRAWS times; in the air, any contact is one."""
        for _ in range(MAX_POSTURE_DRAWS):
            tangled = dropped & self.sim.contact[env_ids].any(1)
            if not bool(tangled.any()):
                return
            rows = tangled.nonzero().flatten()
            state.joint_pos[rows, : robot.NUM_LEG_JOINTS] = self._random_leg_posture(len(rows))
            self.sim.reset(env_ids[rows], ResetState(*(getattr(state, f.name)[rows] for f in dataclasses.fields(state))))

    def _resample_commands(self, env_ids: torch.Tensor) -> None:
        """New commands for env_ids from each robot's skill's sampler, or from the
        command script when one is set."""
        n = len(env_ids)
        if n == 0:
            return
        if self.command_script is not None:
            self._follow_commands()
            return
        skill = self.skill[env_ids]
        commands = torch.zeros(n, 3)
        for i, s in enumerate(self.skills):
            mine = skill == i
            commands = torch.where(mine[:, None], s.commands(self, env_ids, mine), commands)
        self.commands[env_ids] = commands
        self.command_timer[env_ids] = torch.where(self.resamples_commands[env_ids], self.cfg.commands.resample_time_s,
                                                  torch.inf)
        self._follow_commands()

    def _follow_commands(self) -> None:
        """Per-step command updates: the command script's (`command_script(env)` sets env.commands of
        every robot), or those of the skills that have one (climbing's world-fixed direction)."""
        if self.command_script is not None:
            self.command_script(self)
            return
        for i, s in enumerate(self.skills):
            if s.follow_commands is not None:
                ids = (self.skill == i).nonzero().flatten()
                if len(ids):
                    s.follow_commands(self, ids)

    def _update_curriculum(self, env_ids: torch.Tensor) -> None:
        """Level changes for the robots whose episodes just ended (before they respawn)."""
        if self.curriculum is None or len(env_ids) == 0:
            return
        self.curriculum.update(
            env_ids,
            distance=(self.base_pos[env_ids, :2] - self.episode_start_xy[env_ids]).norm(dim=1),
            commanded_distance=self.commanded_xy[env_ids].norm(dim=1),
            survived_fraction=self.episode_length_buf[env_ids].float() / self.max_episode_steps[env_ids],
            tile_size=self.cfg.terrain.tile_size,
            at_goal=self._curriculum_goal()[env_ids],
        )

    def _curriculum_goal(self) -> torch.Tensor:
        """(N,) bool: each robot at its skill's curriculum goal now (its success goal unless the skill
        names another: recovery's leaves out the steadiness that exploration noise rules out)."""
        at_goal = self.success.at_goal
        for i, s in enumerate(self.skills):
            if s.curriculum_goal is not None:
                at_goal = torch.where(self.skill == i, s.curriculum_goal(self), at_goal)
        return at_goal

    # --- observations ----------------------------------------------------------------------
    def _observations(self, ids: torch.Tensor | None = None) -> TensorDict:
        """Policy (noisy, Eq. 2) and critic (exact, Eq. 3) observations of every robot, or of `ids`."""
        o = self.cfg.obs
        at = (lambda x: x) if ids is None else (lambda x: x[ids])  # noqa: E731
        exact = {
            "ang_vel": at(self.base_ang_vel_b),
            "gravity": at(self.projected_gravity),
            "joint_pos": observations.relative_joint_pos(at(self.joint_pos)),
            "joint_vel": at(self.joint_vel),
        }
        noisy = observations.add_noise(o, self.generator, **exact) if o.noise else exact
        rest = {"commands": at(self.commands), "actions": at(self.actions), "skill_indicator": at(self.zeta)}
        policy = observations.policy_observation(o, **noisy, **rest)
        base_pos = at(self.base_pos)
        ground = self.terrain.height_at(*observations.scan_points(base_pos, at(self.base_quat)))
        critic = observations.privileged_observation(
            o, observations.policy_observation(o, **exact, **rest, clip=False), lin_vel=at(self.base_lin_vel_b),
            contact=at(self.contact), wheel_distance=at(self.wheel_ground_distance), base_height=base_pos[:, 2],
            ground_at_scan=ground)
        return TensorDict({"policy": policy, "critic": critic}, batch_size=[len(base_pos)])

    # --- checkpoints -----------------------------------------------------------------------
    _PARTS = ("randomizer", "success", "curriculum", "motor")  # objects whose tensors evolve with the env

    def _stateful(self):
        yield "env", self
        for name in self._PARTS:
            if getattr(self, name) is not None:
                yield name, getattr(self, name)
        for name, state in self.skill_states.items():
            yield f"skill:{name}", state

    def _former_key(self, key: str) -> str:
        """A checkpoint key of the time skills' state lived on the env ('env.climb_velocity_w') -> today's."""
        part, name = key.split(".", 1)
        for skill, state in self.skill_states.items():
            if part == "env" and name in getattr(state, "FORMER", {}):
                return f"skill:{skill}.{state.FORMER[name]}"
        return key

    def state_dict(self) -> dict:
        """Everything that evolves, so training continues exactly: the simulation, every tensor (and
        dict of tensors) held by the env and its parts, counters, observations, the random generator."""
        tensors, counters = {}, {}
        for part, obj in self._stateful():
            for name, value in vars(obj).items():
                if isinstance(value, torch.Tensor) or (
                    isinstance(value, dict) and value and all(isinstance(v, torch.Tensor) for v in value.values())
                ):
                    tensors[f"{part}.{name}"] = {k: v.clone() for k, v in value.items()} if isinstance(value, dict) else value.clone()
        counters["randomizer.pushes_total"] = self.randomizer.pushes_total
        return {"sim": self.sim.state_dict(), "tensors": tensors, "counters": counters,
                "obs": self._obs.clone(), "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        parts = dict(self._stateful())
        for key, value in state["tensors"].items():
            part, name = self._former_key(key).split(".", 1)
            if part not in parts or not hasattr(parts[part], name):
                raise ValueError(f"environment checkpoint holds '{key}', which this environment does not have")
            setattr(parts[part], name, {k: v.clone() for k, v in value.items()} if isinstance(value, dict) else value.clone())
        self.randomizer.pushes_total = state["counters"]["randomizer.pushes_total"]
        self.sim.load_state_dict(state["sim"])
        self._obs = state["obs"].clone()
        self.generator.set_state(state["generator"])

    # --- logging ---------------------------------------------------------------------------
    def _episode_log(self, episodes: dict) -> dict:
        """Per skill, over the episodes that just ended (their records, mujica/env/success.py): every
        reward term (per second of episode), every cost (per step), the success and fall rates."""
        num_diverged = int(self.diverged.sum())
        log = {"/sim/diverged_envs": float(num_diverged), "/sim/diverged_total": float(self.sim.diverged_total),
               "/randomization/pushes_total": float(self.randomizer.pushes_total)}
        done_ids = episodes["env_ids"]
        if len(done_ids) == 0:
            return log
        steps = self.episode_length_buf.float().clamp(min=1.0)
        for i, s in enumerate(self.skill_names):
            mine = episodes["skill"] == i
            ids = done_ids[mine]
            if len(ids) == 0:
                continue
            for name in self.skill_rewards[s]:
                log[f"/reward/{s}/{name}"] = float((self.episode_sums[f"{s}/{name}"][ids] / (steps[ids] * self.dt)).mean())
            for name in self.cost_names:
                log[f"/cost/{s}/{name}"] = float((self.episode_sums[f"{s}/{name}"][ids] / steps[ids]).mean())
            full = mine & episodes["full"]  # a spread first episode's success says nothing
            if full.any():
                log[f"/success/{s}"] = float(episodes["success"][full].float().mean())
            log[f"/episode/{s}/fall_rate"] = float(episodes["fall"][mine].float().mean())
            log[f"/episode/{s}/time_out_rate"] = float(episodes["time_out"][mine].float().mean())
        if self.curriculum is not None:
            log.update(self.curriculum.log())
        return log
