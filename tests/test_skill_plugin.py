"""A skill is one module: a fourth skill defined here alone - its config, its own reward term, its own
terrain rows, its own success rule and evaluation task - trains with the cpu preset, is evaluated on
its task and exported to ONNX, with nothing in the package changed."""

import dataclasses
import json

import pytest
import torch

from mujica.config import ConfigError, param
from mujica.env import rewards as terms
from mujica.skills import SKILLS, Skill, SkillConfig, grid_rows, register, unregister
from mujica.skills.task import Task
from mujica.terrain import Feature


def crouch_depth(env) -> torch.Tensor:
    """The toy's own reward term: how far the base is below its standing height (m, >= 0)."""
    return (0.42 - env.base_height).clamp(min=0.0)


@dataclasses.dataclass
class CrouchConfig(SkillConfig):
    REWARDS = {"crouch_depth": 2.0, "action_rate": -0.01}

    indicator: float = param(2.0)
    episode_length_s: float = param(1.0, gt=0)
    rows: int = param(1, ge=0, doc="flat rows of the training grid")
    success_within_s: float = param(0.5, gt=0)
    success_hold_s: float = param(0.1, gt=0)
    low: float = param(0.5, gt=0, doc="m: the base below this is crouching")


def crouching(env) -> torch.Tensor:
    return env.base_height < env.cfg.skills.crouch.low


TASK = Task("flat_crouch", "crouch", "flat", 99, lambda level: [Feature("flat", 6.0)],
            lambda level, u, cfg: 2.0 + 0.5 * u, single_level=True)
CROUCH = Skill("crouch", CrouchConfig, start="standing", terminates_on_trunk_contact=True, costs=("collision",),
               commands=lambda env, ids, mine: torch.zeros(len(ids), 3), goal=crouching, curriculum="goal",
               rows=lambda cfg: ["flat"] * cfg.rows, grid_order=3, tasks=(TASK,))


@pytest.fixture
def crouch():
    terms.register(crouch_depth, sign=1)
    register(CROUCH)
    try:
        yield CROUCH
    finally:
        unregister("crouch")
        del terms.REWARDS["crouch_depth"]


def test_a_skill_registered_outside_the_package_gets_a_config_rows_and_a_task(crouch):
    from mujica.env import EnvConfig
    from mujica.evaluate.tasks import TASK as TASKS_NOW

    cfg = EnvConfig()
    assert list(SKILLS)[-1] == "crouch" and cfg.skills.crouch.rewards.nonzero() == CrouchConfig.REWARDS
    assert cfg.override("skills.crouch.rewards.crouch_depth=1.0").skills["crouch"].rewards.crouch_depth == 1.0
    assert cfg.skills.move.rewards.crouch_depth == 0.0  # every skill can weight every registered term
    with pytest.raises(ConfigError, match="CrouchConfig.rewards.crouch_depth"):
        cfg.override("skills.crouch.rewards.crouch_depth=-1.0")  # a reward's weight is >= 0
    assert grid_rows(cfg.skills)[-1] == ("crouch", "flat")
    assert TASKS_NOW["flat_crouch"] is TASK and list(TASKS_NOW)[-1] == "flat_crouch"


def test_the_toy_skill_trains_evaluates_and_exports(crouch, tmp_path):
    from mujica.deploy.export import export_onnx
    from mujica.evaluate.run import EvalConfig, evaluate_policy
    from mujica.presets import preset
    from mujica.train import train

    cfg = preset("cpu")
    for item in ("env.num_envs=8", "env.num_threads=1", "num_steps_per_env=8", "iterations=2", "device='cpu'",
                 "env.terrain.num_levels=2", "env.skills.move.rows=(1, 0, 0, 0, 0, 0)",
                 "env.skills.recover.rows=(1, 0, 0, 0, 0, 0)", "env.skills.climb.rows=0",
                 f"log_root={str(tmp_path)!r}"):
        cfg = cfg.override(item)
    runner = train(cfg)
    env = runner.env
    assert [s for s, _ in env.terrain.rows] == ["move", "recover", "crouch"]
    crouching_robots = env.is_skill["crouch"]
    assert bool(crouching_robots.any()) and "crouch/crouch_depth" in env.episode_sums
    assert torch.all(env.zeta[crouching_robots, 0] == 2.0)
    policy = f"{runner.log_dir}/policy.pt"

    results = evaluate_policy(policy, str(tmp_path / "eval"), EvalConfig(tasks=("flat_crouch",), levels=(1,), seeds=1,
                                                                        robots=2, num_threads=1), quiet=True)
    (cell,) = results["cells"]
    assert cell["task"] == "flat_crouch" and cell["episodes"] == 2 and 0.0 <= cell["success"] <= 1.0

    out = tmp_path / "crouch.onnx"
    export_onnx(policy, str(out))
    import onnx

    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert json.loads(props["skill_indicators"])["crouch"] == 2.0


@pytest.mark.parametrize("first", ["mujica.skills", "mujica.skills.climb", "mujica.env.success", "mujica.env.config"])
def test_the_skills_and_the_env_config_import_in_either_order(first):
    import subprocess
    import sys

    code = f"import {first}; from mujica.env import EnvConfig; print(list(EnvConfig().skills.items())[0][0])"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip() == "move", result.stderr
