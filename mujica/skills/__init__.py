"""The skills, one module each (paper Sec. III), registered here in the order of their indices:
moving (0), climbing (1), recovery (2). mujica/skills/base.py says what a skill is."""

from mujica.skills import climb, move, recover
from mujica.skills.base import (  # noqa: F401
    REGISTRY, SKILLS, RewardWeights, Skill, SkillConfig, SkillsConfig, by_name, default_skills, grid_rows, per_robot,
    register, skills_config_class, unregister,
)

for _module in (move, climb, recover):
    register(_module.SKILL)

# stage 2's imitation rule and the selector's responses (mujica/evaluate/switching.py) name these
MOVE, CLIMB, RECOVER = (SKILLS.index(s.SKILL.name) for s in (move, climb, recover))
