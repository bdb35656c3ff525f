"""Stage 2 (paper Sec. IV-D, V-A): the skill selector over the frozen stage-1 policy.

The selector reads the last H = 6 policy observations without zeta and outputs a categorical
distribution over the skills (skills.REGISTRY order); the chosen skill's indicator is the zeta the
frozen stage-1 policy observes that step. Asymmetric actor-critic: the critic reads the privileged
observation (Eq. 3). Trained with rsl_rl's PPO, its MLPModel and rollout storage, the selector's
output distribution being `SkillDistribution`; `SelectorEnv` wraps `MujicaEnv` and the frozen
policy as the environment PPO sees, `SelectorRunner` is the loop, with stage 1's run folders,
checkpoints, exact resume, TensorBoard and progress bar (mujica/train.py runs both stages).

Stage 2's environment (`stage2_env`): the stage-1 terrain grid, every row as in stage 1 (robots start
fallen, in pits, on stairs, on slopes), every robot commanded (a fallen one too) and rewarded by
velocity tracking alone (the paper's unified reward), and a fall ends no episode: getting up is how
a fallen robot earns its reward again.

Modules, each importing only those before it: model (the distribution, the observation window,
`Selector` inference), env (`stage2_env`, `SelectorEnv`), config (`SelectorConfig`), io (the selector
file, the warm start's checkpoint, the pairing with the policy), imitation (DAgger and the anchor),
runner (`SelectorRunner`). What the selector reads of an observation (`SELECTOR_OBS`,
`selector_input`) is in mujica/env/observations.py, `fallen` in mujica/env/success.py.
"""

from mujica.learn.selector.config import SelectorConfig
from mujica.learn.selector.env import SelectorEnv, stage2_env
from mujica.learn.selector.io import (SELECTOR_SCHEMA, check_pairing, load_selector, read_selector_start,
                                      save_selector, selector_spec)
from mujica.learn.selector.model import NUM_SKILLS, Selector, SkillDistribution, SkillObservations
from mujica.learn.selector.runner import SelectorRunner

__all__ = ["NUM_SKILLS", "SELECTOR_SCHEMA", "Selector", "SelectorConfig", "SelectorEnv", "SelectorRunner",
           "SkillDistribution", "SkillObservations", "check_pairing", "load_selector", "read_selector_start",
           "save_selector", "selector_spec", "stage2_env"]
