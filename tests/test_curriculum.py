"""Curriculum moves on constructed outcomes."""

import torch

from mujica.env.curriculum import Curriculum, CurriculumConfig


def make(num_envs=6, levels=20):
    skills = ["move", "climb", "recover"]
    terrains = ["stairs_up", "pit", "rough"]
    cur = Curriculum(CurriculumConfig(), skills, terrains, num_envs, levels, torch.Generator().manual_seed(0),
                     [False, False, True], [True, False, False])  # recovery is promoted by ending at its goal
    cur.levels[:] = 5
    return cur


def outcome(cur, ids, distance, commanded, survived, recovered):
    n = len(ids)
    cur.update(torch.tensor(ids), torch.full((n,), distance), torch.full((n,), commanded),
               torch.full((n,), survived), 8.0, torch.full((n,), recovered))


def test_rows_assigned_evenly_and_start_easy():
    cur = Curriculum(CurriculumConfig(), ["move", "recover"], ["rough", "rough"], 100, 20, torch.Generator(),
                     [False, True], [True, False])
    assert torch.bincount(cur.rows).tolist() == [50, 50]
    assert int(cur.levels.max()) < 5


def test_moving_and_climbing_go_up_when_tracking_and_down_when_lagging():
    cur = make()
    outcome(cur, [0, 1], distance=5.0, commanded=10.0, survived=1.0, recovered=False)  # rows move, climb
    assert cur.levels[[0, 1]].tolist() == [6, 6]
    outcome(cur, [0, 1], distance=1.0, commanded=10.0, survived=1.0, recovered=True)
    assert cur.levels[[0, 1]].tolist() == [5, 5]
    outcome(cur, [0], distance=5.0, commanded=10.0, survived=0.3, recovered=True)  # fell early: far enough,
    assert int(cur.levels[0]) == 5  # but not tracked for long enough, and not far below the command


def test_recovery_goes_by_final_posture():
    cur = make()
    outcome(cur, [2], distance=0.0, commanded=0.0, survived=1.0, recovered=True)
    assert int(cur.levels[2]) == 6
    outcome(cur, [2], distance=9.0, commanded=0.0, survived=1.0, recovered=False)
    assert int(cur.levels[2]) == 5


def test_past_the_top_goes_to_a_random_level_and_never_below_zero():
    cur = make(num_envs=300)
    ids = list(range(0, 300, 3))  # the moving robots
    cur.levels[ids] = 19
    outcome(cur, ids, distance=8.0, commanded=8.0, survived=1.0, recovered=True)
    new = cur.levels[ids]
    assert int(new.max()) <= 19 and len(torch.unique(new)) > 5
    cur.levels[ids] = 0
    outcome(cur, ids, distance=0.0, commanded=8.0, survived=1.0, recovered=True)
    assert int(cur.levels[ids].min()) == 0


def test_log_per_skill_and_terrain():
    cur = make()
    cur.levels[0] = 19
    log = cur.log()
    assert log["/curriculum/move_stairs_up/at_top"] == 0.5  # robots 0 and 3 are on that row
    assert log["/curriculum/climb_pit/mean_level"] == 6.0


def test_rehearsal_sends_a_share_of_moving_robots_below_their_level_and_no_other_skill():
    cur = Curriculum(CurriculumConfig(rehearse_fraction=0.25), ["move", "climb", "recover"], ["slope", "pit", "rough"],
                     3000, 20, torch.Generator().manual_seed(0), [False, False, True], [True, False, False])
    cur.levels[:] = 10
    outcome(cur, list(range(3000)), distance=5.0, commanded=10.0, survived=1.0, recovered=True)  # all promoted
    move, others = cur.levels[0::3], torch.cat([cur.levels[1::3], cur.levels[2::3]])
    assert torch.all(others == 11)
    lowered = move < 11
    assert 0.2 < lowered.float().mean() < 0.3  # 1/12 of the draws land on 11 itself
    assert int(move.min()) == 0 and int(move.max()) == 11
    assert torch.equal(make().rehearses, torch.tensor([True, False, False] * 2))
