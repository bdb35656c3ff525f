"""The skill selector's switching behaviour, measured from each step's choice: what `mujica eval`,
the sequential test and `mujica play` report of a selector (one definition for all three).

A run records per policy step and robot the chosen skill (an index into skills.SKILLS) and three
masks: `counted` (the robot-steps measured: motors on, in the episode under test), `fallen`
(mujica/learn/selector.py `fallen`) and `climbing` (a climbing command in the observation the
choice was made from). From them:

- choice: the share of counted robot-steps choosing each skill;
- switches: changes of choice between consecutive counted steps, per episode and per second of
  counted time. Nothing smooths the choice: a chattering selector shows here;
- fall response: for each fall onset - a counted robot fallen after a step it was not (a fall, or
  the end of a dropped robot's passive fall with the robot still down) - the delay until the
  selector first chooses "recover" while the fall lasts. Up again, or the episode over, before it
  did: never (an infinite delay);
- climb response: the same from the start of a climbing command to the first choice of "climb".

A response is reported as the share of events answered within RESPONSE_S, the median delay (the
lower middle one; none when more than half are never answered) and the share never answered.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from mujica.skills import CLIMB, RECOVER, SKILLS  # the selector answers falls with recovery, the wall with climbing

RESPONSE_S = 0.5  # s: the "within half a second"


def onsets(mask: torch.Tensor) -> torch.Tensor:
    """(T, N) bool -> (T, N) bool: the first step of each run of True along time."""
    before = torch.cat([torch.zeros_like(mask[:1]), mask[:-1]])
    return mask & ~before


def response_delays(choice: torch.Tensor, mask: torch.Tensor, skill: int) -> torch.Tensor:
    """Steps from each onset of `mask` (T, N) to the first step of that run of True where `choice`
    (T, N) is `skill`; inf when the run ends first. Ordered by onset time, then robot."""
    hit = mask & (choice == skill)
    ahead = torch.empty(mask.shape)
    delay = torch.full(mask.shape[1:], math.inf)
    for t in reversed(range(len(mask))):  # steps to the next hit, counted back from the run's end
        delay = torch.where(hit[t], 0.0, torch.where(mask[t], delay + 1.0, math.inf))
        ahead[t] = delay
    return ahead[onsets(mask)]


def choice_shares(choice: torch.Tensor, mask: torch.Tensor) -> dict[str, float] | None:
    """{skill: share of the masked robot-steps choosing it}; None when no step is masked."""
    chosen = choice[mask].long()
    if not len(chosen):
        return None
    counts = torch.bincount(chosen, minlength=len(SKILLS)).float()
    return {s: round(float(c / len(chosen)), 4) for s, c in zip(SKILLS, counts)}


def _response(delays_s: torch.Tensor) -> dict:
    n = len(delays_s)
    if not n:
        return {"events": 0, "within_s": RESPONSE_S, "share_within": None, "median_delay_s": None, "share_never": None}
    median = float(delays_s.median())  # the lower middle value: finite unless more than half are never
    return {"events": n, "within_s": RESPONSE_S,
            "share_within": round(float((delays_s <= RESPONSE_S + 1e-9).float().mean()), 4),
            "median_delay_s": round(median, 3) if math.isfinite(median) else None,
            "share_never": round(float(torch.isinf(delays_s).float().mean()), 4)}


@dataclasses.dataclass
class Switching:
    """The measurements of one run or several pooled (`+`): the robot-steps choosing each skill,
    each episode's switches and counted seconds, each fall's and each climbing command's delay (s)."""

    choices: torch.Tensor  # (3,) counted robot-steps per skill
    switches: torch.Tensor  # (E,)
    seconds: torch.Tensor  # (E,)
    fall_delays: torch.Tensor  # (F,) s, inf: never answered
    climb_delays: torch.Tensor | None  # (C,) s; None: no climbing command in the run

    def __add__(self, other: Switching) -> Switching:
        climbs = [d for d in (self.climb_delays, other.climb_delays) if d is not None]
        return Switching(self.choices + other.choices, torch.cat([self.switches, other.switches]),
                         torch.cat([self.seconds, other.seconds]), torch.cat([self.fall_delays, other.fall_delays]),
                         torch.cat(climbs) if climbs else None)

    def summary(self) -> dict:
        """What results.json and sequential.json carry."""
        steps = float(self.choices.sum())
        seconds = float(self.seconds.sum())
        return {"choice": {s: round(float(c) / steps, 4) if steps else None for s, c in zip(SKILLS, self.choices)},
                "robot_steps": int(steps), "episodes": len(self.switches),
                "switches_per_episode": round(float(self.switches.mean()), 3) if len(self.switches) else None,
                "switches_per_s": round(float(self.switches.sum()) / seconds, 3) if seconds else None,
                "fall_response": _response(self.fall_delays),
                "climb_response": None if self.climb_delays is None else _response(self.climb_delays)}


def measure(choice: torch.Tensor, counted: torch.Tensor, fallen: torch.Tensor, dt: float,
            climbing: torch.Tensor | None = None) -> Switching:
    """A run's `Switching` from (T, N) tensors: the choice, and the counted, fallen and climbing
    masks (fallen and climbing count only where counted). One episode per robot with a counted step."""
    choice = choice.long()
    changed = counted[1:] & counted[:-1] & (choice[1:] != choice[:-1])
    robots = counted.any(0)
    return Switching(
        choices=torch.bincount(choice[counted], minlength=len(SKILLS)).float(),
        switches=changed.sum(0)[robots].float(), seconds=counted.sum(0)[robots].float() * dt,
        fall_delays=response_delays(choice, fallen & counted, RECOVER) * dt,
        climb_delays=None if climbing is None else response_delays(choice, climbing & counted, CLIMB) * dt)


class ChoiceLog:
    """A run's per-step choices and masks, kept on the CPU and stacked into (T, N) for `measure`."""

    def __init__(self):
        self.steps: dict[str, list[torch.Tensor]] = {"choice": [], "counted": [], "fallen": [], "climbing": []}

    def add(self, choice: torch.Tensor, counted: torch.Tensor, fallen: torch.Tensor,
            climbing: torch.Tensor | None = None) -> None:
        for key, value in (("choice", choice.to(torch.int8)), ("counted", counted), ("fallen", fallen),
                           ("climbing", climbing)):
            if value is not None:
                self.steps[key].append(value.cpu())

    def __len__(self) -> int:
        return len(self.steps["choice"])

    def stacked(self, key: str) -> torch.Tensor | None:
        return torch.stack(self.steps[key]) if self.steps[key] else None

    def measure(self, dt: float) -> Switching:
        return measure(self.stacked("choice"), self.stacked("counted"), self.stacked("fallen"), dt,
                       self.stacked("climbing"))


def describe(summary: dict) -> str:
    """One line of a `Switching.summary` for the terminal: the choices, the switching, the responses."""
    def response(name: str, r: dict | None) -> str:
        if not r or not r["events"]:
            return f"{name}: none"
        median = "never" if r["median_delay_s"] is None else f"{r['median_delay_s']:.2f} s"
        return f"{name}: {r['share_within']:.2f} within {r['within_s']:g} s (median {median}, of {r['events']})"

    chosen = " ".join(f"{s} {v:.2f}" for s, v in summary["choice"].items() if v is not None)
    parts = [f"selector chose {chosen}",
             f"switches {summary['switches_per_episode']}/episode {summary['switches_per_s']}/s",
             response("falls -> recover", summary["fall_response"])]
    if summary["climb_response"] is not None:
        parts.append(response("climbing command -> climb", summary["climb_response"]))
    return "  ".join(parts)
