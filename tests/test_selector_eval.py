"""The skill selector where the indicator went: `mujica eval --selector` (the protocol and the
sequential test), its switching measures (mujica/evaluate/switching.py) on hand-made sequences, the
report's Table III rows and switching table, and `mujica play --selector`."""

import json
import math
import os

import pytest
import torch

from mujica import cli
from mujica.skills import SKILLS
from mujica.evaluate.run import EvalConfig, evaluate_policy
from mujica.evaluate.sequential import run_sequential
from mujica.evaluate.switching import measure, response_delays
from mujica.learn.policy import Policy
from mujica.learn.selector import load_selector, save_selector

TINY = dict(levels=(1,), seeds=1, robots=2, num_threads=1)


def fixed_selector(path: str, out, skill: str) -> str:
    """A copy of the selector at `path` that always picks `skill`: its last layer's weights zeroed,
    its bias favouring `skill`."""
    selector = load_selector(path)
    last = [m for m in selector.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.nn.functional.one_hot(torch.tensor(SKILLS.index(skill)), len(SKILLS)) * 5.0)
    target = str(out / f"always_{skill}.pt")
    save_selector(target, selector)
    return target


@pytest.fixture
def given_zetas(monkeypatch):
    """Every skill_indicator the stage-1 policy is called with, as a flat list."""
    seen: list[float] = []
    call = Policy.__call__

    def spy(self, obs, skill_indicator=None):
        seen.extend(torch.as_tensor(skill_indicator).flatten().tolist())
        return call(self, obs, skill_indicator)

    monkeypatch.setattr(Policy, "__call__", spy)
    return seen


# --- switching on hand-made sequences -----------------------------------------------------------------
M, C, R = (SKILLS.index(s) for s in ("move", "climb", "recover"))


def test_fall_response_times_each_fall_until_the_first_recover_choice():
    # robot 0 falls at step 2, chooses recover at 4; up at 5, falls again at 7 and is never answered.
    # robot 1 is down from the start (a dropped robot's passive fall ended) and answers at once
    choice = torch.tensor([[M, R], [M, R], [M, R], [M, R], [R, M], [M, M], [M, M], [M, M], [R, M]])
    fallen = torch.tensor([[0, 1], [0, 1], [1, 0], [1, 0], [1, 0], [0, 0], [0, 0], [1, 0], [1, 0]]).bool()
    assert response_delays(choice, fallen, R).tolist() == [0.0, 2.0, 1.0]  # onset order: step, then robot
    fallen[7:, 0] = False
    fallen[7, 0] = True  # a fall of one step, never answered within it
    assert response_delays(choice, fallen, R).tolist() == [0.0, 2.0, math.inf]
    s = measure(choice, torch.ones(9, 2, dtype=torch.bool), fallen, dt=0.25).summary()
    fall = s["fall_response"]
    assert fall["events"] == 3 and fall["share_within"] == pytest.approx(2 / 3, abs=1e-3)  # 0 s and 0.5 s, not inf
    assert fall["median_delay_s"] == 0.5 and fall["share_never"] == pytest.approx(1 / 3, abs=1e-3)
    assert s["switches_per_episode"] == 2.0  # robot 0: M->R->M ... M->R, robot 1: R->M
    assert s["switches_per_s"] == pytest.approx(4 / (18 * 0.25), abs=1e-3)
    assert s["choice"] == {"move": pytest.approx(12 / 18, abs=1e-3), "climb": 0.0,
                           "recover": pytest.approx(6 / 18, abs=1e-3)}
    assert s["climb_response"] is None


def test_only_counted_steps_are_measured_and_a_median_over_mostly_never_is_none():
    choice = torch.tensor([[R, C], [M, C], [M, M], [M, C]])
    counted = torch.tensor([[0, 1], [1, 1], [1, 1], [1, 0]]).bool()  # robot 0's passive fall, robot 1's end
    fallen = torch.tensor([[1, 0], [1, 1], [1, 1], [1, 1]]).bool()
    s = measure(choice, counted, fallen, dt=0.5, climbing=counted).summary()
    # robot 0's fall counts from its first motors-on step (1) and is never answered (the R came before);
    # robot 1's from step 1, never answered either
    assert s["fall_response"]["events"] == 2 and s["fall_response"]["median_delay_s"] is None
    assert s["fall_response"]["share_never"] == 1.0
    # climbing from each robot's first counted step: robot 1 at once, robot 0 never
    assert s["climb_response"]["events"] == 2 and s["climb_response"]["share_within"] == 0.5
    assert s["switches_per_episode"] == 0.5 and s["robot_steps"] == 6 and s["episodes"] == 2


def test_pooled_measures_add_up():
    choice = torch.tensor([[M], [R]])
    one = measure(choice, torch.ones(2, 1, dtype=torch.bool), torch.ones(2, 1, dtype=torch.bool), dt=0.1)
    both = (one + one).summary()
    assert both["episodes"] == 2 and both["fall_response"]["events"] == 2 and both["switches_per_episode"] == 1.0
    assert both["fall_response"]["median_delay_s"] == 0.1


# --- mujica eval --selector -----------------------------------------------------------------------------
def test_eval_with_the_selector_records_its_choices(tiny_selector, tmp_path):
    selector, policy = tiny_selector
    cfg = EvalConfig(tasks=("platform_climbing", "stairs_recovery"), indicator="selector", selector=selector, **TINY)
    result = evaluate_policy(policy, str(tmp_path), cfg, quiet=True)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["protocol"]["indicator"] == "selector" and saved["selector"]["path"].endswith("selector.pt")
    assert saved["selector"]["budget"]["env_steps"] > 0
    for task in cfg.tasks:
        s = saved["selector"]["tasks"][task]
        assert sum(s["choice"].values()) == pytest.approx(1.0, abs=1e-3) and s["episodes"] == 2
        assert s["switches_per_episode"] >= 0 and s["switches_per_s"] >= 0
    assert saved["selector"]["tasks"]["platform_climbing"]["climb_response"]["events"] == 2  # one per robot
    assert saved["selector"]["tasks"]["stairs_recovery"]["climb_response"] is None
    assert result["cells"] == saved["cells"] and len(saved["cells"]) == 2


def test_a_selector_that_always_climbs_gives_the_policy_climbing_s_zeta(tiny_selector, tmp_path, given_zetas):
    selector, policy = tiny_selector
    always = fixed_selector(selector, tmp_path, "climb")
    cfg = EvalConfig(tasks=("stairs_recovery",), indicator="selector", selector=always, **TINY)
    result = evaluate_policy(policy, str(tmp_path / "eval"), cfg, quiet=True)
    climb_zeta = load_selector(always).zetas[C].item()
    assert given_zetas and set(given_zetas) == {climb_zeta}
    s = result["selector"]["tasks"]["stairs_recovery"]
    assert s["choice"] == {"move": 0.0, "climb": 1.0, "recover": 0.0} and s["switches_per_episode"] == 0.0
    fall = s["fall_response"]
    assert fall["events"] >= 1 and fall["share_never"] == 1.0 and fall["median_delay_s"] is None


# --- the sequential test ----------------------------------------------------------------------------------
def test_sequential_with_the_selector_records_each_stage_s_choices(tiny_selector, tmp_path):
    selector, policy = tiny_selector
    result = run_sequential(policy, str(tmp_path), episodes=2, indicator="selector", selector=selector,
                            cfg=EvalConfig(num_threads=1), quiet=True)
    saved = json.loads((tmp_path / "sequential.json").read_text())
    assert saved["indicator"] == "selector" and saved["selector"]["path"].endswith("selector.pt")
    s = saved["selector"]
    assert s["episodes"] == 2 and s["switches_per_episode"] >= 0 and s["fall_response"]["events"] >= 0
    assert set(s["stage_choice"]) == set(saved["stages"])
    first = s["stage_choice"]["stair_recovery"]  # every robot starts there, once its passive fall ends
    assert first is not None and sum(first.values()) == pytest.approx(1.0, abs=1e-3)
    assert s["climb_response"]["events"] <= round(2 * result["stage_success"][1])  # one per robot at the wall


# --- mujica play --selector -------------------------------------------------------------------------------
def test_play_with_the_selector_writes_its_choice_on_the_frames(tiny_selector, tmp_path, monkeypatch):
    import imageio.v2 as imageio

    from mujica.evaluate.play import play
    from mujica.evaluate.video import VideoRecorder

    selector, policy = tiny_selector
    always = fixed_selector(selector, tmp_path, "recover")
    captions = []
    capture = VideoRecorder.capture
    monkeypatch.setattr(VideoRecorder, "capture", lambda self, qpos, lines=(): (captions.append(lines),
                                                                               capture(self, qpos, lines)))
    video = tmp_path / "climb.mp4"
    result = play(policy, "platform_climbing", 1, out=str(video), seconds=0.2, fps=25, width=320, height=240,
                  selector=always)
    assert len(imageio.mimread(str(video))) == 5
    assert all("skill: recover (zeta -1), the selector's choice" in lines for lines in captions)
    assert all(any(line.startswith("selector: move 0.") for line in lines) for lines in captions)
    s = result["selector"]
    assert s["choice"]["recover"] == 1.0 and s["switches_per_episode"] == 0.0
    assert s["climb_response"]["events"] == 1 and s["climb_response"]["share_never"] == 1.0  # the wall: never climb


# --- the command line -------------------------------------------------------------------------------------
@pytest.mark.parametrize("args, message", [
    (["--indicator", "none"], "--selector chooses the indicator every step: it cannot be used with --indicator none"),
    (["--indicator", "oracle", "--sequential"], "cannot be used with --indicator oracle"),
    (["--policy", "ppo"], "the selector was trained over the stage-1 policy"),
])
def test_eval_refuses_a_selector_beside_another_indicator_or_policy_in_one_line(tiny_selector, tiny_runs, tmp_path,
                                                                                  args, message):
    selector, policy = tiny_selector
    if args[0] == "--policy":  # another stage-1 policy than the selector's
        policy, args = tiny_runs["ppo"].last_checkpoint, []
    with pytest.raises(SystemExit) as exit_:
        cli.main(["eval", "--policy", policy, "--selector", selector, "--out", str(tmp_path / "e"), *args])
    assert message in str(exit_.value) and "\n" not in str(exit_.value)
    assert not (tmp_path / "e").exists()


def test_eval_refuses_the_selector_indicator_without_a_selector(tiny_selector, tmp_path):
    with pytest.raises(SystemExit, match="the indicator 'selector' needs a selector file"):
        cli.main(["eval", "--policy", tiny_selector[1], "--indicator", "selector", "--out", str(tmp_path / "e")])
    with pytest.raises(SystemExit, match="needs a selector file"):
        cli.main(["eval", "--sequential", "--policy", tiny_selector[1], "--indicator", "selector",
                  "--out", str(tmp_path / "e")])
    assert not (tmp_path / "e").exists()


def test_eval_cli_with_the_selector_prints_its_choices(tiny_selector, tmp_path, capsys):
    selector, policy = tiny_selector
    cli.main(["eval", "--policy", policy, "--selector", selector, "--tasks", "slope_recovery", "--levels", "1",
              "--seeds", "1", "--robots", "1", "--num-threads", "1", "--out", str(tmp_path / "e")])
    printed = capsys.readouterr().out
    assert "slope_recovery     selector chose move" in printed and "falls -> recover:" in printed
    saved = json.loads((tmp_path / "e" / "results.json").read_text())
    assert saved["protocol"]["config"]["selector"] == selector and saved["protocol"]["indicator"] == "selector"


# --- mujica report ------------------------------------------------------------------------------------------
def test_report_has_a_table_iii_row_per_sequential_file_and_the_selector_s_table(tiny_selector, tmp_path):
    from mujica.evaluate.report import write_report

    selector, policy = tiny_selector
    ours = tmp_path / "selector"
    run_sequential(policy, str(ours), episodes=2, indicator="selector", selector=selector, label="tiny",
                   cfg=EvalConfig(num_threads=1), quiet=True)
    folders = [str(ours)]
    for name, mode, success in (("oracle", "oracle", [0.9, 0.8, 0.7]), ("move", "move", [0.1, 0.1, 0.0]),
                                ("none", "none", [0.5, 0.25, 0.125]), ("again", "move", [0.2, 0.2, 0.0])):
        (tmp_path / name).mkdir()
        (tmp_path / name / "sequential.json").write_text(json.dumps({
            "format": "mujica-sequential", "stages": ["stair_recovery", "stair_climbing", "platform_climbing"],
            "episodes": 100, "stage_success": success, "indicator": mode, "policy": {"label": "tiny"}}))
        folders.append(str(tmp_path / name))
    text = open(write_report(folders, str(tmp_path / "report"))).read()
    assert "| Indicator | Policy | Stair Recovery | Stair Climbing | High Platform Climbing | Episodes |" in text
    rows = ["| oracle indicator | tiny | 90% | 80% | 70% | 100 |", "| fixed move | tiny | 10% | 10% | 0% | 100 |",
            "| w/o indicator | tiny | 50% | 25% | 12.5% | 100 |", "| fixed move | tiny (2) | 20% | 20% | 0% | 100 |"]
    assert [text.index(row) for row in rows] == sorted(text.index(row) for row in rows)  # the folders' order
    assert "| with skill selector (ours) | tiny |" in text
    assert "## Skill selector: choices, switching and responses" in text
    run = os.path.basename(os.path.dirname(selector))  # the selector's name: its run folder
    assert f"| tiny | {run} | sequential course |" in text and f"| tiny | {run} | sequential: Stair Recovery |" in text
    assert "## Success rate" not in text and not (tmp_path / "report" / "success_vs_level.png").exists()


def test_eval_cli_runs_the_course_on_the_course_seed_asked(tiny_selector, tmp_path):
    import json

    selector, policy = tiny_selector
    cli.main(["eval", "--sequential", "--policy", policy, "--selector", selector, "--episodes", "2",
              "--course-seed", "2", "--num-threads", "1", "--out", str(tmp_path / "e")])
    saved = json.loads((tmp_path / "e" / "sequential.json").read_text())
    assert saved["seed"] == 2 and saved["episodes"] == 2
