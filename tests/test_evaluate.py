"""The evaluation: success definitions on constructed states and trajectories, explicit layouts, the
environment's layout hooks and episode records, the sequential test's stage clock, `mujica eval`
end to end on two-iteration policies of both algorithms, and its input checks."""

import json
import math
import os

import pytest
import torch

from mujica import cli, rotations
from mujica.config import ConfigError
from mujica.skills import REGISTRY, SKILLS, default_skills
from mujica.env.success import SuccessTracker, is_on_platform, is_standing
from mujica.evaluate.run import EvalConfig, evaluate_policy, make_task_env
from mujica.evaluate.sequential import StageClock, course, run_sequential
from mujica.evaluate.tasks import TASK, TaskConfig, place_robots, task_layout
from mujica.terrain import STEP_WIDTH, Feature, Layout, pit_depth, slope_grade, stairs_step_height

DT = 0.02
# the specification a policy carries, reduced to what the environment reads (defaults elsewhere)
SPEC = {"control_dt": 0.02, "action": {"clip": 10.0}, "observation": {"scales": {}}, "motor": {},
        "skill_indicators": {"move": 0.0, "climb": 1.0, "recover": -1.0}}


@pytest.fixture(scope="module")
def policies(tiny_runs):
    """{algo: policy.pt} of two-iteration runs of the cpu (P3O) and ppo presets."""
    return {algo: os.path.join(runner.log_dir, "policy.pt") for algo, runner in tiny_runs.items()}


# --- goals on constructed states ---------------------------------------------------------------------
UP = torch.tensor([[0.0, 0.0, -1.0]])


def tilted(angle: float) -> torch.Tensor:
    return torch.tensor([[math.sin(angle), 0.0, -math.cos(angle)]])


def test_standing_needs_upright_the_pose_and_a_still_base():
    kw = dict(upright_angle=0.35, pose_tolerance=0.5, max_ang_vel=0.5)
    pose, still = torch.zeros(1, 12), torch.zeros(1, 3)
    assert is_standing(UP, pose, still, **kw).item()
    assert not is_standing(tilted(0.4), pose, still, **kw).item()  # past 20 degrees
    assert is_standing(tilted(0.3), pose, still, **kw).item()
    assert not is_standing(UP, torch.full((1, 12), 0.15), still, **kw).item()  # norm 0.52 > 0.5
    assert is_standing(UP, torch.full((1, 12), 0.14), still, **kw).item()
    assert not is_standing(UP, pose, torch.tensor([[0.0, 0.6, 0.0]]), **kw).item()


def test_on_platform_needs_the_rim_upright_and_no_trunk_contact():
    kw = dict(upright_angle=0.35)
    rim, clear = torch.tensor([0.5]), torch.tensor([False])
    assert is_on_platform(torch.tensor([0.5]), rim, UP, clear, **kw).item()
    assert not is_on_platform(torch.tensor([0.49]), rim, UP, clear, **kw).item()
    assert not is_on_platform(torch.tensor([0.6]), rim, tilted(0.5), clear, **kw).item()
    assert not is_on_platform(torch.tensor([0.6]), rim, UP, torch.tensor([True]), **kw).item()
    assert not is_on_platform(torch.tensor([0.6]), torch.tensor([math.nan]), UP, clear, **kw).item()  # no platform


# --- the tracker on constructed trajectories -----------------------------------------------------------
def run_goal(skill: str, goal_steps: set[int], length_s: float, cfg=None) -> bool:
    """Drive one robot's tracker through an episode where the goal holds at goal_steps (1-based)."""
    cfg = cfg or default_skills()
    tracker = SuccessTracker(cfg, REGISTRY, torch.tensor([SKILLS.index(skill)]), DT)
    for step in range(1, round(length_s / DT) + 1):
        tracker.update_from(torch.tensor([step in goal_steps]), torch.tensor([step]), torch.zeros(1))
    return bool(tracker.success(torch.tensor([0]), torch.tensor([True])))


def held(from_s: float, for_s: float) -> set[int]:
    """Steps whose states are at the goal: the first at time from_s, for for_s seconds."""
    first = round(from_s / DT)
    return set(range(first, first + round(for_s / DT)))


def test_recovery_succeeds_on_a_stand_held_half_a_second_begun_within_the_paper_s_4_s():
    # 2 s of passive fall, then 3.5 s to begin a 0.5 s stand; episodes run 8 s here, so only the window decides
    assert run_goal("recover", held(4.0, 0.5), 8.0)
    assert run_goal("recover", held(5.5, 0.5), 8.0)  # begun at 2 + 3.5 s: the last moment
    assert not run_goal("recover", held(5.52, 2.0), 8.0)  # one step later: too late, however long it holds
    assert not run_goal("recover", held(3.0, 0.48), 8.0)  # held 0.48 s only
    assert not run_goal("recover", held(3.0, 0.3) | held(3.32, 0.3), 8.0)  # broken: no 0.5 s stretch


def test_climbing_succeeds_on_the_platform_within_3_s_held_1_s():
    assert run_goal("climb", held(2.0, 1.0), 8.0)
    assert run_goal("climb", held(3.0, 1.0), 8.0)  # begun at 3 s
    assert not run_goal("climb", held(3.02, 4.0), 8.0)
    assert not run_goal("climb", held(1.0, 0.98), 8.0)


def track(errors: list[float], full_length: bool = True) -> bool:
    tracker = SuccessTracker(default_skills(), REGISTRY, torch.tensor([SKILLS.index("move")]), DT)
    for step, error in enumerate(errors, 1):
        tracker.update_from(torch.tensor([False]), torch.tensor([step]), torch.tensor([error]))
    return bool(tracker.success(torch.tensor([0]), torch.tensor([full_length])))


def test_moving_holds_the_velocity_after_the_first_second_and_never_falls():
    settle = round(1.0 / DT)
    rest = 1000 - settle
    assert track([20.0] * settle + [0.24] * rest)  # the start from rest does not count
    assert not track([0.0] * settle + [0.26] * rest)
    assert not track([0.0] * settle + [0.1] * rest, full_length=False)  # fell, or did not run the 20 s
    assert not track([20.0] * (settle + 1) + [0.24] * (rest - 1))  # the first step after settling counts


# --- layouts -----------------------------------------------------------------------------------------
def test_features_build_stairs_slopes_and_walls_where_they_say():
    lane = [Feature("flat", 1.0), Feature("stairs_up", 3 * STEP_WIDTH, level=10), Feature("flat", 1.0),
            Feature("step", height=0.5), Feature("slope_down", 2.0, level=20)]
    layout = Layout([lane, [Feature("flat", 1.0)]], lane_width=2.0)
    h = lambda d, lane=0: float(layout.height(layout.point(lane, d)))  # noqa: E731
    rise = stairs_step_height(10)
    assert h(0.5) == 0.0
    assert h(1.15) == pytest.approx(rise) and h(1.45) == pytest.approx(2 * rise) and h(1.75) == pytest.approx(3 * rise)
    assert h(2.5) == pytest.approx(3 * rise)
    assert h(2.85) == pytest.approx(3 * rise)  # the wall stands at 2.9 m
    assert h(2.95) == pytest.approx(3 * rise + 0.5 - slope_grade(20) * 0.05, abs=1e-5)  # on it the slope begins
    assert h(3.95) == pytest.approx(3 * rise + 0.5 - slope_grade(20) * 1.05, abs=1e-5)
    assert h(2.5, lane=1) == 0.0  # the other lane is flat
    with pytest.raises(ValueError, match="treads"):
        Feature("stairs_up", 1.0)
    with pytest.raises(ValueError, match="unknown feature"):
        Feature("ramp", 1.0)


def test_task_layouts_put_moving_robots_before_the_terrain_and_climbers_facing_the_wall():
    cfg, gen = TaskConfig(), torch.Generator().manual_seed(0)
    task = TASK["platform_climbing"]
    layout = task_layout(task, [1, 10], cfg)
    starts = place_robots(task, [1, 10], 3, layout, cfg, gen)
    wall_x = layout.border + 3.0
    assert torch.allclose(starts["xy"][:, 0], torch.full((6,), wall_x - cfg.climb_start_distance))
    assert starts["platform_height"].tolist() == pytest.approx([pit_depth(2)] * 3 + [pit_depth(20)] * 3)
    for k, level in enumerate((1, 10)):
        ahead = layout.point(k, 3.0 + 0.2)
        assert float(layout.height(ahead)) == pytest.approx(pit_depth(2 * level))
    moving = TASK["stairs_moving"]
    layout = task_layout(moving, [3], cfg)
    starts = place_robots(moving, [3], 16, layout, cfg, gen)
    assert float(layout.height(starts["xy"]).abs().max()) == 0.0  # on the flat lead
    assert layout.length > 1.5 + 20.0 + 1.0  # more than 20 s at 1 m/s


def test_env_on_a_layout_starts_robots_where_told_and_follows_the_command_script():
    cfg = EvalConfig(levels=(1, 10), robots=2, num_threads=1)
    env, lane, obs = make_task_env(SPEC, TASK["slope_moving"], cfg, seed=0)
    assert env.num_envs == 4 and lane.tolist() == [0, 0, 1, 1]
    heading = rotations_yaw(env)
    assert torch.allclose(heading, torch.zeros(4), atol=1e-5)
    # the first observation already carries the script's command for the new state: 1 m/s along +x
    assert torch.allclose(obs["policy"][:, 6:9], torch.tensor([2.0, 0.0, 0.0]), atol=1e-4)  # scales 2, 2, 0.25
    for _ in range(30):
        obs, _, _, extras = env.step(torch.randn(4, 16, generator=torch.Generator().manual_seed(0)))
    heading = rotations_yaw(env)
    assert float(heading.abs().max()) > 1e-3  # the robots turned, so the commands below are not trivial
    expected = torch.stack([torch.cos(heading), -torch.sin(heading), (0.5 * -heading).clamp(-1, 1)], 1)
    assert torch.allclose(env.commands, expected, atol=1e-5)  # world +x in the body frame, the heading hold
    assert torch.allclose(obs["policy"][:, 6:9], expected * torch.tensor([2.0, 2.0, 0.25]), atol=1e-4)


def rotations_yaw(env):
    return rotations.yaw(env.base_quat)


def test_episode_records_carry_success_falls_tracking_and_violations():
    cfg = EvalConfig(levels=(1,), robots=3, num_threads=1)
    env, _, obs = make_task_env(SPEC, TASK["platform_climbing"], cfg, seed=0)
    records = None
    for _ in range(env.max_episode_length):
        obs, _, dones, extras = env.step(torch.zeros(3, 16))
        if len(extras["episodes"]["env_ids"]):
            records = extras["episodes"]
            break
    assert records is not None and set(records) >= {"success", "fall", "tracking_error", "violation_rate", "length_s"}
    assert records["length_s"].tolist() == pytest.approx([5.0] * 3)  # the climbing evaluation's 5 s
    assert not records["success"].any()  # standing still at the wall does not climb it
    assert ((records["violation_rate"] >= 0) & (records["violation_rate"] <= 1)).all()


# --- the sequential test's clock -------------------------------------------------------------------
def test_the_stage_clock_advances_in_order_and_fails_late_or_crashed_robots():
    n = 4
    clock = StageClock(n, first_start=100, hold=(25, 1, 50), window=(175, 150, 150))
    goal = torch.zeros(n, 3, dtype=torch.bool)
    trunk, bad = torch.zeros(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
    for step in range(1, 900):
        g = goal.clone()
        stage = clock.stage
        g[:, 0] = step >= 150  # every robot stands from 1 s after the fall
        # robot 0 then reaches the landing 1 s later and the platform 1 s after that; robot 1 never
        # reaches the landing; robot 2 hits the stairs with its base; robot 3 climbs the platform late
        g[0, 1] = g[2, 1] = g[3, 1] = bool(stage[0] >= 1) and step >= 225
        g[0, 2] = step >= 300
        g[3, 2] = step >= 600
        t = trunk.clone()
        t[2] = step == 200
        clock.advance(step, g, t, bad)
    done = clock.completed()
    assert done[0].tolist() == [True, True, True]
    assert done[1].tolist() == [True, False, False] and "stair_climbing: too late" in clock.failure[1]
    assert done[2].tolist() == [True, False, False] and "base collision" in clock.failure[2]
    assert done[3].tolist() == [True, True, False] and "platform_climbing: too late" in clock.failure[3]


def test_the_sequential_course_is_level_5():
    layout, where = course()
    top = 12 * stairs_step_height(10)
    assert float(layout.height(layout.point(0, where["landing"] + 0.5))) == pytest.approx(top)
    assert float(layout.height(layout.point(0, where["wall"] + 0.5))) == pytest.approx(top + pit_depth(10))
    assert where["landing"] - where["drop"] < 3.0  # the stairs left after the drop take < 3 s at 1 m/s


# --- end to end ----------------------------------------------------------------------------------------
def test_eval_scores_an_untrained_policy_near_zero_on_climbing_and_writes_its_files(policies, tmp_path):
    cfg = EvalConfig(tasks=("platform_climbing", "stairs_recovery"), levels=(1, 10), seeds=2, robots=4, num_threads=1)
    out = tmp_path / "eval"
    result = evaluate_policy(policies["p3o"], str(out), cfg, quiet=True)
    assert {p.name for p in out.iterdir()} == {"results.json", "results.csv", "torque_speed.npz"}
    saved = json.loads((out / "results.json").read_text())
    assert saved["format"] == "mujica-eval" and saved["policy"]["budget"]["env_steps"] > 0
    cells = {(c["task"], c["level"]): c for c in saved["cells"]}
    assert set(cells) == {(t, lv) for t in cfg.tasks for lv in (1, 10)}
    for cell in cells.values():
        assert cell["episodes"] == 8 and len(cell["success_per_seed"]) == 2
        assert cell["estimator"] is not None and cell["estimator"]["velocity_error"] > 0
    assert max(cells[("platform_climbing", lv)]["success"] for lv in (1, 10)) <= 0.25
    assert set(saved["torque_speed"]["share_outside"]) == set(cfg.tasks)
    assert (out / "results.csv").read_text().count("\n") == 1 + len(cells)
    assert result["cells"] == saved["cells"]


def test_a_robot_that_leaves_its_lane_sideways_is_off_lane():
    layout = Layout([[Feature("flat", 5.0)], [Feature("flat", 5.0)]], lane_width=4.0)
    lane = torch.tensor([0, 0, 0, 0, 1])
    centre = layout.point(lane, 1.0)
    xy = centre + torch.tensor([[0.0, 0.0], [0.0, 1.9], [0.0, -1.9], [0.0, 2.1], [0.0, -2.1]])
    assert layout.off_lane(lane, xy).tolist() == [False, False, False, True, True]  # the last: on lane 0's side


def test_leaving_the_lane_is_counted_and_is_not_a_divergence(policies, tmp_path):
    from mujica.evaluate.run import _off_lane_counted

    ended = {"env_ids": torch.arange(3), "success": torch.tensor([True, True, False]),
             "diverged": torch.tensor([False, False, True])}
    counted = _off_lane_counted(ended, torch.tensor([False, True, True]))
    assert counted["success"].tolist() == [True, True, False]  # the paper's success: velocity tracking
    assert counted["diverged"].tolist() == [False, False, False]  # fell off the layout's edge after leaving
    assert counted["off_lane"].tolist() == [False, True, True]
    # wired through the evaluation: on a lane one 0.1 m cell wide every dropped robot leaves it while it falls
    task = TaskConfig(lane_width=0.1, drop_lateral=0.0)
    cfg = EvalConfig(tasks=("slope_recovery",), levels=(1,), seeds=1, robots=2, num_threads=1, task=task)
    cell = evaluate_policy(policies["p3o"], str(tmp_path / "narrow"), cfg, quiet=True)["cells"][0]
    assert cell["off_lane_rate"] == 1.0
    wide = EvalConfig(tasks=("slope_recovery",), levels=(1,), seeds=1, robots=2, num_threads=1)
    assert evaluate_policy(policies["p3o"], str(tmp_path / "wide"), wide, quiet=True)["cells"][0]["off_lane_rate"] == 0.0


def test_eval_runs_a_ppo_checkpoint_with_tracking_error_on_moving(policies, tmp_path):
    cfg = EvalConfig(tasks=("slope_moving",), levels=(1,), seeds=1, robots=2, num_threads=1)
    result = evaluate_policy(policies["ppo"], str(tmp_path), cfg, quiet=True)
    cell = result["cells"][0]
    assert cell["estimator"] is None and cell["tracking_error"] is not None and cell["tracking_error"] > 0
    assert result["policy"]["algo"] == "ppo"


def test_sequential_writes_the_stage_table(policies, tmp_path):
    result = run_sequential(policies["p3o"], str(tmp_path), episodes=3, cfg=EvalConfig(num_threads=1), quiet=True)
    saved = json.loads((tmp_path / "sequential.json").read_text())
    assert saved["seed"] == 0
    assert saved["stages"] == ["stair_recovery", "stair_climbing", "platform_climbing"] and saved["episodes"] == 3
    assert sum(saved["failures"].values()) + round(saved["stage_success"][2] * 3) == 3  # each episode decided
    assert all(reason.split(":")[0] in saved["stages"] for reason in saved["failures"])
    assert result["course"]["level"] == 5


@pytest.mark.parametrize("args, message", [
    (["--tasks", "running"], "unknown task 'running'"),
    (["--levels", "0"], "evaluation level 0 is outside 1-10"),
    (["--levels", "11"], "evaluation level 11 is outside 1-10"),
    (["--indicator", "sometimes"], "indicator"),
    (["--levels", "1", "1"], "level 1 is given twice"),
    (["--tasks", "slope_moving", "slope_moving"], "task slope_moving is given twice"),
])
def test_eval_refuses_bad_input_in_one_line_before_any_work(policies, tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["eval", "--policy", policies["p3o"], "--out", str(tmp_path / "e"), *args])
    assert message in str(exit_.value) and "\n" not in str(exit_.value)
    assert not (tmp_path / "e").exists()


def test_eval_refuses_a_file_that_is_not_a_policy_and_an_output_that_is_a_file(tmp_path, policies):
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    with pytest.raises(SystemExit, match="cannot be read"):
        cli.main(["eval", "--policy", str(junk), "--out", str(tmp_path / "e")])
    with pytest.raises(SystemExit, match="no policy file"):
        cli.main(["eval", "--policy", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "e")])
    blocker = tmp_path / "afile"
    blocker.write_text("")
    with pytest.raises(SystemExit, match="is a file"):
        cli.main(["eval", "--policy", policies["p3o"], "--out", str(blocker / "e")])
    with pytest.raises(ConfigError, match="indicator"):
        run_sequential(policies["p3o"], str(tmp_path / "s"), indicator="maybe")


def _files(folder) -> dict:
    return {f: open(os.path.join(folder, f), "rb").read() for f in sorted(os.listdir(folder))}


def test_eval_never_replaces_an_evaluation_nor_mixes_two_policies_in_a_folder_unless_forced(policies, tmp_path):
    cfg = EvalConfig(tasks=("slope_recovery",), levels=(1,), seeds=1, robots=1, num_threads=1)
    out = str(tmp_path / "eval")
    evaluate_policy(policies["p3o"], out, cfg, quiet=True)
    before = _files(out)
    with pytest.raises(ConfigError, match="holds an evaluation already .*results.json.*--force"):
        evaluate_policy(policies["p3o"], out, cfg, quiet=True)
    with pytest.raises(ConfigError, match="holds an evaluation of another policy .*one policy per folder"):
        run_sequential(policies["ppo"], out, episodes=1, cfg=cfg, quiet=True)
    assert _files(out) == before
    run_sequential(policies["p3o"], out, episodes=1, cfg=cfg, quiet=True)  # the same policy's course: beside it
    assert set(_files(out)) == {"results.json", "results.csv", "torque_speed.npz", "sequential.json"}
    evaluate_policy(policies["ppo"], out, cfg, quiet=True, force=True)  # forced: the other policy's pieces go
    assert set(_files(out)) == {"results.json", "results.csv", "torque_speed.npz"}
    assert json.loads(_files(out)["results.json"])["policy"]["algo"] == "ppo"


def test_an_interrupted_eval_writes_nothing_not_even_its_folder_and_says_so(policies, tmp_path, monkeypatch, capsys):
    import mujica.evaluate.run as run

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(run, "run_task", interrupted)
    with pytest.raises(SystemExit) as exit_:
        cli.main(["eval", "--policy", policies["p3o"], "--out", str(tmp_path / "e"), "--quick"])
    assert exit_.value.code == 130 and not (tmp_path / "e").exists()
    last = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar's
    assert last == "mujica eval: stopped by SIGINT: nothing was written to --out (an evaluation is written whole at its end)"


def test_report_and_video_from_a_real_evaluation(policies, tmp_path):
    from mujica.evaluate.play import play
    from mujica.evaluate.report import write_report

    cfg = EvalConfig(tasks=("platform_climbing",), levels=(1, 2), seeds=2, robots=2, num_threads=1)
    evaluate_policy(policies["p3o"], str(tmp_path / "p3o"), cfg, label="tiny-p3o", quiet=True)
    run_sequential(policies["p3o"], str(tmp_path / "p3o"), episodes=2, cfg=cfg, label="tiny-p3o", quiet=True)
    evaluate_policy(policies["ppo"], str(tmp_path / "ppo"), cfg, label="tiny-ppo", quiet=True)
    page = write_report([str(tmp_path / "p3o"), str(tmp_path / "ppo")], str(tmp_path / "report"))
    text = open(page).read()
    assert "tiny-p3o" in text and "tiny-ppo" in text and "Stair" in text
    assert (tmp_path / "report" / "success_vs_level.png").stat().st_size > 10_000
    video = tmp_path / "climb.mp4"
    result = play(policies["p3o"], "platform_climbing", 3, out=str(video), seconds=0.2, fps=25, width=320, height=240)
    import imageio.v2 as imageio

    frames = imageio.mimread(str(video))
    assert len(frames) == 5 and frames[0].shape == (240, 320, 3)
    assert result["task"] == "platform_climbing" and result["level"] == 3


def test_eval_runs_on_the_warp_backend(policies, tmp_path):
    pytest.importorskip("mujoco_warp")
    cfg = EvalConfig(tasks=("platform_climbing",), levels=(1,), seeds=1, robots=2, backend="warp", num_threads=1)
    result = evaluate_policy(policies["p3o"], str(tmp_path), cfg, quiet=True)
    assert result["protocol"]["backend"] == "warp" and result["cells"][0]["episodes"] == 2


# --- the new ground, and what a user asks on flat ground ---------------------------------------------------
def test_a_zero_action_policy_climbs_nothing_and_moves_nowhere():
    """Held at the default pose, wheels braked: no robot gets onto a 0.15 m or 0.35 m wall (vertical, a
    box face) nor covers the stairs; their episodes fail."""
    from mujica.evaluate.run import make_task_env

    cfg = EvalConfig(levels=(1, 3), seeds=1, robots=4, num_threads=1)
    for name in ("platform_climbing", "stairs_moving"):
        env, _, _ = make_task_env(SPEC, TASK[name], cfg, seed=0)
        ended = torch.zeros(env.num_envs, dtype=torch.bool)
        success = torch.zeros(env.num_envs, dtype=torch.bool)
        while not bool(ended.all()):
            _, _, _, extras = env.step(torch.zeros(env.num_envs, 16))
            ids = extras["episodes"]["env_ids"]
            fresh = ids[~ended[ids]]
            success[fresh] = extras["episodes"]["success"][~ended[ids]]
            ended[ids] = True
        assert not bool(success.any()), name


def test_flat_tracking_scores_each_command_and_the_stand_still_drift(policies, tmp_path):
    from mujica.evaluate.report import write_report
    from mujica.evaluate.tasks import FLAT_COMMANDS

    cfg = EvalConfig(tasks=("flat_tracking",), levels=(1, 5), seeds=1, robots=len(FLAT_COMMANDS), num_threads=1)
    result = evaluate_policy(policies["p3o"], str(tmp_path / "ft"), cfg, quiet=True)
    (cell,) = result["cells"]  # one level: flat ground has none
    assert cell["task"] == "flat_tracking" and cell["level"] == 1 and cell["episodes"] == len(FLAT_COMMANDS)
    commands = cell["commands"]
    assert [k["name"] for k in commands] == [n for n, _ in FLAT_COMMANDS] and all(k["episodes"] == 1 for k in commands)
    assert cell["stand_drift"] == commands[0]["tracking_error"] and commands[0]["command"] == [0.0, 0.0, 0.0]
    assert all(k["yaw_error"] is not None and k["yaw_error"] >= 0 for k in commands)
    # a policy of two iterations does not turn at 1 rad/s: the yaw commands' errors say so
    yaw = [k for k in commands if k["name"].startswith("yaw_")]
    assert min(k["yaw_error"] for k in yaw) > max(k["yaw_error"] for k in commands if k["command"][2] == 0.0)
    report = write_report([str(tmp_path / "ft")], str(tmp_path / "report"))
    text = open(report).read()
    assert "Flat-ground command tracking" in text and "| yaw_left | (0, 0, 1) |" in text
