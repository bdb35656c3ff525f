"""`mujica eval --sequential`: the paper's sequential test (Sec. V-C, Table III).

One course at the middle difficulty (evaluation level 5 of 10, training level 10), the same for
every episode: a flat lead, a flight of 12 treads of 0.14 m, a 1 m landing, a 0.55 m wall (the
training pit of that level) and the platform. Every robot is dropped over the middle of the flight
(random orientation and leg posture, motors off for the 2 s fall) and must, in order:

1. stair recovery: stand (mujica/env/success.py `is_standing`) for the recovery hold, begun within
   the recovery window after the fall - the single-task recovery rule, so this stage reads like
   Fig. 6's stairs recovery;
2. stair climbing: commanded `move_speed` forward (heading held up the stairs), reach the landing
   (base over it, upright) within `stage_window_s` of that command;
3. high-platform climbing: commanded `climb_speed` at the wall, be on the platform
   (`is_on_platform`) for the climbing hold, begun within `stage_window_s` of that command.

Failure: a stage's objective not reached in its window, or a base collision (the env's
terminate_on_contact segments) during stages 2 and 3 (the paper). The next stage's command and
indicator follow the moment a stage is done. The indicator is the course stage's skill (oracle), a
fixed skill's, zero (policies trained without one), or the stage-2 selector's choice every step
(selector): then sequential.json also says which skill it chose in each stage, how often it
switched and how fast it answered falls with recovery and the wall with climbing
(mujica/evaluate/switching.py).
"""

from __future__ import annotations

import json
import os
import time

import torch
from tqdm import tqdm

from mujica import robot
from mujica.config import ConfigError, check_output_dir
from mujica.env.rewards import tilt
from mujica.skills import SKILLS
from mujica.env.success import fallen, is_on_platform, is_standing
from mujica.evaluate.folder import check_out
from mujica.evaluate.run import EvalConfig, check_selector, env_config, policy_record, selector_record
from mujica.evaluate.switching import ChoiceLog, choice_shares
from mujica.evaluate.tasks import LEAD, TASK, training_level
from mujica.learn.policy import load_policy
from mujica.learn.selector import load_selector
from mujica.output import staged_set
from mujica.terrain import STEP_WIDTH, Feature, Layout, pit_depth, stairs_step_height

STAGES = ("stair_recovery", "stair_climbing", "platform_climbing")
STAGE_SKILLS = ("recover", "move", "climb")
LEVEL = 5
TREADS, DROP_TREAD, LANDING = 12, 6, 1.0
INDICATORS = ("oracle", "none", "selector", *SKILLS)
SEQUENTIAL_FORMAT = "mujica-sequential"


def course(level: int = LEVEL, edges: str = "vertical") -> tuple[Layout, dict]:
    """The course's layout and the distances and heights its stages test (edges: TaskConfig.edges)."""
    t = training_level(level)
    wall = pit_depth(t)
    flight = TREADS * STEP_WIDTH
    lane = [Feature("flat", LEAD), Feature("stairs_up", flight, t), Feature("flat", LANDING),
            Feature("step", height=wall), Feature("flat", 3.0)]
    top = TREADS * stairs_step_height(t)
    return Layout([lane], lane_width=4.0, edges=edges), {
        "drop": LEAD + (DROP_TREAD + 0.5) * STEP_WIDTH, "landing": LEAD + flight, "wall": LEAD + flight + LANDING,
        "landing_height": top, "platform_height": top + wall}


class StageClock:
    """Where each robot is on the course: its stage (0-2 under way, 3 done, -1 failed), when the
    stage began, how long its objective has held. `advance` takes one step's objectives."""

    def __init__(self, n: int, first_start: int, hold: tuple[int, int, int], window: tuple[int, int, int]):
        self.stage = torch.zeros(n, dtype=torch.long)
        self.streak = torch.zeros(n, dtype=torch.long)
        self.stage_start = torch.full((n,), first_start)  # the recovery window counts from the fall's end
        self.hold, self.window = torch.tensor(hold), torch.tensor(window)
        self.reached_at = torch.full((n, 3), -1)  # steps from each stage's start to its objective held
        self.failure = [""] * n

    @property
    def running(self) -> torch.Tensor:
        return (self.stage >= 0) & (self.stage <= 2)

    def advance(self, step: int, goal: torch.Tensor, trunk_contact: torch.Tensor, diverged: torch.Tensor) -> None:
        """After policy step `step` (1, 2, ...): goal (n, 3) each stage's objective now, trunk_contact
        a base collision, diverged a failed simulation."""
        n = len(self.stage)
        running, s = self.running, self.stage.clamp(0, 2)
        counts = goal[torch.arange(n), s] & running & (step > self.stage_start)  # not during the passive fall
        self.streak = torch.where(counts, self.streak + 1, 0)
        began = step - self.streak + 1 - self.stage_start  # steps from the stage's start to the streak's start
        hold, window = self.hold[s], self.window[s]
        crashed = running & (s >= 1) & trunk_contact
        failed = running & diverged
        late = running & (self.streak < hold) & (step - self.stage_start - self.streak >= window)
        done = running & (self.streak >= hold) & (began <= window) & ~crashed & ~failed
        for i in (crashed | late | failed).nonzero().flatten().tolist():
            why = "simulation failed" if failed[i] else "base collision" if crashed[i] else "too late"
            self.failure[i] = f"{STAGES[int(s[i])]}: {why}"
        self.reached_at[done, s[done]] = step - self.stage_start[done]
        self.stage = torch.where(crashed | late | failed, -1, torch.where(done, self.stage + 1, self.stage))
        # the next stage's command reaches the policy's observation one step later: its clock starts then
        self.stage_start = torch.where(done, step + 1, self.stage_start)
        self.streak = torch.where(done, 0, self.streak)

    def completed(self) -> torch.Tensor:
        """(n, 3) bool: stages 1..k all completed, in order."""
        return (self.reached_at >= 0).cumprod(1).bool()


def selector_choices(choices: ChoiceLog, stages: torch.Tensor, dt: float) -> dict:
    """The selector's choices on the course: overall (switching.Switching.summary: the climb response
    from the wall stage's command) and each stage's shares of the skills, from its (T, n) stages."""
    counted, choice = choices.stacked("counted"), choices.stacked("choice")
    return {**choices.measure(dt).summary(),
            "stage_choice": {name: choice_shares(choice, counted & (stages == k)) for k, name in enumerate(STAGES)}}


def run_sequential(policy_path: str, out_dir: str, episodes: int = 100, indicator: str = "oracle",
                   cfg: EvalConfig | None = None, stage_window_s: float = 3.0, label: str | None = None,
                   seed: int = 0, quiet: bool = False, selector: str | None = None, force: bool = False) -> dict:
    """Run the course `episodes` times (one robot each, all at once); write sequential.json at the end.
    indicator "selector": the selector file `selector` chooses zeta. A sequential.json there already,
    or an evaluation of another policy, is refused before any work unless `force` (then replaced)."""
    from mujica.env import MujicaEnv

    if indicator not in INDICATORS:
        raise ConfigError(f"unknown indicator '{indicator}' (known: {', '.join(INDICATORS)})")
    if (indicator == "selector") != bool(selector):
        raise ConfigError("the indicator 'selector' needs a selector file (--selector)" if indicator == "selector"
                          else f"a selector file chooses the indicator: it cannot be used with the indicator {indicator!r}")
    check_output_dir(out_dir, "--out")
    cfg = cfg or EvalConfig()
    stage1 = load_policy(policy_path)
    spec = stage1.spec
    replace = check_out(out_dir, "sequential", policy_record(policy_path, stage1), force)
    if selector:
        check_selector(selector, stage1, policy_path)
    start_time = time.perf_counter()
    layout, where = course(edges=cfg.task.edges)
    recover = TASK["stairs_recovery"]
    env_cfg = env_config(spec, cfg, recover, episodes, seed)
    skills = env_cfg.skills
    fall_s, hold_r, within_r = skills.recover.free_fall_s, skills.recover.success_hold_s, skills.recover.success_within_s
    hold_c = skills.climb.success_hold_s
    length_s = fall_s + within_r + hold_r + 2 * stage_window_s + hold_c + 0.5
    env_cfg = env_cfg.override(f"skills.recover.episode_length_s={length_s}")
    env = MujicaEnv(env_cfg, layout=layout)
    n, dt = episodes, env.dt
    env.set_starts(layout.point(torch.zeros(n), torch.full((n,), where["drop"])), torch.zeros(n))
    env.assign_skills(torch.full((n,), SKILLS.index("recover")))  # dropped, passive fall, no trunk termination
    dt_steps = lambda seconds: round(seconds / dt)  # noqa: E731
    clock = StageClock(n, first_start=dt_steps(fall_s), hold=(dt_steps(hold_r), 1, dt_steps(hold_c)),
                       window=(dt_steps(within_r), dt_steps(stage_window_s), dt_steps(stage_window_s)))
    t = cfg.task
    zetas = torch.tensor([getattr(skills, s).indicator for s in STAGE_SKILLS])

    def script(env) -> None:
        s = clock.stage.clamp(0, 2).to(env.device)[:, None]
        move, climb = TASK["stairs_moving"].commands(env, t), TASK["platform_climbing"].commands(env, t)
        env.commands[:] = torch.where(s == 1, move, torch.where(s == 2, climb, 0.0))

    env.command_script = script
    obs = env.restart()
    policy = load_policy(policy_path, num_envs=n, device=str(env.device), sampled=cfg.sampled, seed=seed)
    chooser = load_selector(selector, num_envs=n, device=str(env.device)) if selector else None
    choices, stages = ChoiceLog(), []
    shown = clock.stage.clone()  # the stage whose command the current observation carries
    legs = robot.NUM_LEG_JOINTS
    landing_x = float(layout.point(0, where["landing"] + 0.2)[0])  # world x of the base 0.2 m onto the landing
    upright = env_cfg.rewards.upright_angle
    margin = skills.climb.platform_margin
    for step in tqdm(range(1, env.max_episode_length + 1), desc="sequential", disable=quiet, dynamic_ncols=True):
        stage = clock.stage.clamp(0, 2)
        if indicator == "oracle":
            zeta = zetas[stage]
        elif chooser is not None:
            skill = chooser(obs)
            zeta = chooser.indicator(skill)
            counted = clock.running & (env.episode_length_buf >= env.passive_steps).cpu()  # motors on
            choices.add(skill, counted, fallen(env), climbing=shown == 2)  # the wall's command observed
            stages.append(clock.stage.clone())
        else:
            zeta = torch.full((n,), 0.0 if indicator == "none" else getattr(skills, indicator).indicator)
        shown = clock.stage.clone()  # this step's command script reads it
        obs, _, _, extras = env.step(policy(obs, skill_indicator=zeta.to(env.device)))
        policy.reset(extras["terminal_ids"])
        if chooser is not None:
            chooser.reset(extras["terminal_ids"])
        gravity, trunk = env.projected_gravity.cpu(), env.trunk_contact.cpu()
        base = env.base_pos.cpu()
        ground = env.terrain.height(env.base_pos[:, :2]).cpu()
        goal = torch.stack([
            is_standing(gravity, (env.joint_pos[:, :legs] - env.default_joint_pos[:legs]).cpu(), env.base_ang_vel_b.cpu(),
                        upright_angle=upright, pose_tolerance=skills.recover.pose_tolerance,
                        max_ang_vel=skills.recover.max_ang_vel),
            (base[:, 0] >= landing_x) & (ground >= where["landing_height"] - margin)
            & (tilt(gravity) < upright),
            is_on_platform(ground, torch.full((n,), where["platform_height"] - margin), gravity, trunk,
                           upright_angle=upright),
        ], 1)
        clock.advance(step, goal, trunk, env.diverged.cpu())
        if not bool(clock.running.any()):
            break
    reached_at = clock.reached_at.float() * dt
    completed = clock.completed()
    results = {
        "format": SEQUENTIAL_FORMAT, "schema": 1, "stages": list(STAGES), "episodes": n, "seed": seed,
        "stage_success": [round(float(completed[:, k].float().mean()), 4) for k in range(3)],
        "indicator": indicator,
        "policy": policy_record(policy_path, policy, label),
        "course": {"level": LEVEL, "step_height": stairs_step_height(training_level(LEVEL)),
                   "wall": pit_depth(training_level(LEVEL)), "treads": TREADS, "drop_tread": DROP_TREAD,
                   "stage_window_s": stage_window_s, "recovery_window_s": within_r + hold_r},
        "median_stage_time_s": [round(float(reached_at[reached_at[:, k] >= 0, k].median()), 3)
                                if bool((reached_at[:, k] >= 0).any()) else None for k in range(3)],
        "failures": {reason: clock.failure.count(reason) for reason in sorted(set(clock.failure) - {""})},
        "time_s": round(time.perf_counter() - start_time, 1),
        "selector": None if chooser is None else {**selector_record(selector, chooser),
                                                  **selector_choices(choices, torch.stack(stages), dt)},
    }
    with staged_set(out_dir, replace) as stage:  # the folder made, and the file written, only now
        with open(os.path.join(stage, "sequential.json"), "w") as f:
            f.write(json.dumps(results, indent=1))
    return results
