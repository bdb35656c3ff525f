"""The evaluation report: envelope shares of thigh samples, their summary, and report.md with its
figures from synthetic evaluation folders; bad folders refused before anything is written."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from mujica import robot
from mujica.config import ConfigError
from mujica.evaluate import report, torque_speed

PEAK = robot.PEAK_TORQUE[robot.THIGH_IDS[0]]  # 23.7 N*m
W0 = robot.NO_LOAD_SPEED[robot.THIGH_IDS[0]]  # 30.1 rad/s
STALL = PEAK / (1 - 0.5)  # the back-EMF line's zero-speed torque at knee_fraction 0.5


def _tau_max(qd: float) -> float:
    return STALL * (1 - qd / W0)


# (qd, tau) samples with a known answer, from the envelope's definition in mujica/motor.py
INSIDE = [
    (0.0, 10.0),  # clearly inside
    (5.0, -5.0),
    (0.0, PEAK),  # on the flat boundary
    (0.0, -PEAK),
    (20.0, _tau_max(20.0)),  # on the back-EMF line (float32 rounding absorbed by the tolerance)
    (25.0, -PEAK),  # braking at high speed: full peak available
    (-25.0, PEAK),  # braking the other way
    (-20.0, -_tau_max(20.0)),  # on the back-EMF line, negative side
]
OUTSIDE = [
    (25.0, 20.0),  # back-EMF region: only ~8 N*m left at 25 rad/s
    (-25.0, -20.0),
    (0.0, 30.0),  # above peak at zero speed
    (0.0, -30.0),
    (0.0, PEAK + 0.01),  # just past the tolerance
    (25.0, -PEAK - 1.0),  # braking, but beyond peak
    (35.0, 0.0),  # past no-load speed even zero torque is out of reach
    (-35.0, 0.0),
]


def _columns(outside_counts: list[int], n: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, qd, tau), each (n, 4) float32: column j holds outside_counts[j] outside samples."""
    qd = np.zeros((n, 4), np.float32)
    tau = np.zeros((n, 4), np.float32)
    for j, k in enumerate(outside_counts):
        pts = OUTSIDE[:k] + INSIDE[: n - k]
        qd[:, j], tau[:, j] = np.array(pts, np.float32).T
    # the thigh's limit does not depend on its angle: any angles give the same shares
    q = np.random.default_rng(1).uniform(-1.5, 3.4, (n, 4)).astype(np.float32)
    return q, qd, tau


def test_share_outside_counts_each_kind_of_sample_exactly():
    q, qd, tau = _columns([0, 2, 4, 8])
    np.testing.assert_array_equal(torque_speed.share_outside(q, qd, tau), [0.0, 0.25, 0.5, 1.0])
    # every single constructed sample on its own
    for pts, expected in ((INSIDE, 0.0), (OUTSIDE, 1.0)):
        for qd_i, tau_i in pts:
            one = np.array([[qd_i] * 4], np.float32)
            share = torque_speed.share_outside(np.zeros((1, 4)), one, np.array([[tau_i] * 4], np.float32))
            assert (share == expected).all(), (qd_i, tau_i)


def test_share_outside_rejects_bad_shapes_and_empty_gives_nan():
    with pytest.raises(ValueError):
        torque_speed.share_outside(np.zeros((3, 16)), np.zeros((3, 16)), np.zeros((3, 16)))
    assert np.isnan(torque_speed.share_outside(np.zeros((0, 4)), np.zeros((0, 4)), np.zeros((0, 4)))).all()


# task: (outside applied samples per joint, outside desired samples per joint), out of 8
KNOWN = {"platform_climbing": ([0, 0, 1, 0], [2, 4, 6, 8]), "stairs_moving": ([0, 2, 4, 8], [8, 8, 8, 8])}


def _write_npz(path, tile: int = 1) -> None:
    """Known samples; `tile` repeats them (shares unchanged) to give the figure some points."""
    arrays = {}
    for task, (applied, desired) in KNOWN.items():
        q, qd, tau = _columns(applied)
        des = tau.copy()
        for j, m in enumerate(desired):
            des[:m, j] += 100.0  # the outside samples come first, so this makes exactly m outside
        for name, a in (("q", q), ("qd", qd), ("tau", tau), ("desired", des)):
            arrays[f"{task}/{name}"] = np.tile(a, (tile, 1))
    np.savez(path, **arrays)


def test_summarize_gives_per_task_per_joint_shares(tmp_path):
    path = tmp_path / "torque_speed.npz"
    _write_npz(path, tile=3)
    summary = torque_speed.summarize(str(path))
    assert list(summary) == ["stairs_moving", "platform_climbing"]  # the evaluation's task order
    for task, (applied, desired) in KNOWN.items():
        assert summary[task] == {"applied": [k / 8 for k in applied], "desired": [m / 8 for m in desired],
                                 "samples": 24}
    json.dumps(summary, allow_nan=False)  # goes into results.json as it is


def _cells(task: str, base: float, estimator: bool) -> list[dict]:
    cells = []
    for level in range(1, 11):
        s = max(0.0, base - 0.08 * level)
        cells.append({"task": task, "level": level, "success": s, "success_std": 0.05,
                      "success_per_seed": [s] * 4, "fall_rate": 1 - s, "violation_rate": 0.01,
                      "tracking_error": None if "recovery" in task else 0.1 * level,
                      "estimator": {"velocity_error": 0.1, "collision_accuracy": 0.9,
                                    "wheel_distance_error": 0.02} if estimator else None,
                      "episodes": 64})
    return cells


def _results(label: str | None, algo: str, steps: int, base: float, estimator: bool) -> dict:
    policy = {"path": f"runs/{algo}/model.pt", "algo": algo,
              "budget": {"env_steps": steps, "wall_s": 5400.0, "code_revision": "abc1234",
                         "machine": {"host": "vm", "cores": 16, "gpu": "NVIDIA H100"}}}
    if label is not None:
        policy["label"] = label
    return {"format": "mujica-eval", "schema": 1, "policy": policy,
            "protocol": {"tasks": ["stairs_moving", "slope_recovery"], "levels": list(range(1, 11)),
                         "seeds": [0, 1, 2, 3], "robots": 64, "backend": "cpu", "indicator": "oracle",
                         "quick": False},
            "time_s": 600.0,
            "cells": _cells("slope_recovery", base, estimator) + _cells("stairs_moving", base, estimator),
            "torque_speed": {"file": "torque_speed.npz", "share_outside": {}}}


def _folder(root, name: str, results: dict | None, sequential: dict | None = None, npz: bool = False) -> str:
    d = root / name
    d.mkdir()
    if results is not None:
        (d / "results.json").write_text(json.dumps(results))
    if sequential is not None:
        (d / "sequential.json").write_text(json.dumps(sequential))
    if npz:
        _write_npz(d / "torque_speed.npz", tile=50)
    return str(d)


def _is_png(path) -> bool:
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(path) > 10_000


def test_write_report_writes_markdown_and_figures(tmp_path):
    seq = {"stages": ["stair_recovery", "stair_climbing", "platform_climbing"], "episodes": 100,
           "stage_success": [0.95, 0.95, 0.91], "indicator": "selector", "policy": {}}
    a = _folder(tmp_path, "eval_a", _results("MUJICA", "p3o", 123_456_789, 1.0, True), seq, npz=True)
    b = _folder(tmp_path, "eval_b", _results(None, "ppo", 98_000, 0.6, False))  # no label: folder name
    out = tmp_path / "report"
    path = report.write_report([a, b], str(out))
    assert path == str(out / "report.md")
    for png in ("success_vs_level.png", "torque_speed_MUJICA.png"):
        assert _is_png(out / png), png
    assert not (out / "torque_speed_eval_b.png").exists()  # b has no samples
    text = open(path).read()
    for needle in ("MUJICA", "eval_b", "123,456,789", "98,000", "90.0 min", "abc1234",
                   "| with skill selector (ours) | MUJICA | 95% | 95% | 91% | 100 |", "Stair Recovery", "High Platform Climbing",
                   "](success_vs_level.png)", "](torque_speed_MUJICA.png)", "mujica/env/success.py",
                   "### stairs_moving", "### slope_recovery", "0.92 ± 0.05"):
        assert needle in text, needle
    # stairs_moving: front = mean(FR 0, FL 25%), rear = mean(RR 50%, RL 100%); desired all outside
    assert "| stairs_moving | MUJICA | 12.5% | 100% | 75% | 100% | 400 |" in text
    assert text.index("### stairs_moving") < text.index("### slope_recovery")  # evaluation order


def test_labels_are_made_unique(tmp_path):
    a = _folder(tmp_path, "a", _results("same", "p3o", 1, 1.0, False))
    b = _folder(tmp_path, "b", _results("same", "p3o", 2, 1.0, False))
    text = open(report.write_report([a, b], str(tmp_path / "out"))).read()
    assert "| same |" in text and "| same (2) |" in text


def test_training_seeds_of_a_method_become_one_line_with_their_spread(tmp_path):
    """`mujica bench methods` labels "<method> seed <k>": the report adds one line per method, the mean of
    its seeds' success rates with their std across seeds, beside the per-policy lines."""
    folders = [_folder(tmp_path, f"{m}-{k}", _results(f"{m} seed {k}", "p3o", 1, base, False))
               for m, bases in (("mujica", (1.0, 0.8)), ("vanilla-ppo", (0.5, 0.5)), ("solo", (0.5,)))
               for k, base in enumerate(bases)]
    out = tmp_path / "report"
    text = open(report.write_report(folders, str(out))).read()
    assert _is_png(out / "success_vs_level_by_method.png")
    assert "](success_vs_level_by_method.png)" in text and "| mujica seed 1 |" in text  # per policy too
    # slope_recovery, level k: max(0, base - 0.08 k); seeds 1.0 and 0.8 -> means over the 10 levels
    per_seed = [np.mean([max(0.0, b - 0.08 * k) for k in range(1, 11)]) for b in (1.0, 0.8)]
    row = f"| mujica | 2 | {np.mean(per_seed):.2f} ± {np.std(per_seed, ddof=1):.2f} |"
    assert any(line.startswith(row) for line in text.splitlines()), row
    assert "| vanilla-ppo | 2 | 0.13 ± 0.00 |" in text  # equal seeds (0.5 - 0.08 k over levels 1-6): no spread
    assert "| solo | 1 | 0.13 | 0.13 |" in text  # one seed: no spread to show
    evals = [ev for f in folders[:2] for ev in report._load(f)]
    report._assign_labels(evals)
    cells = report._method_cells(evals, "slope_recovery")
    # level 1: seeds 0.92 and 0.72; sample std of two values = |a - b| / sqrt(2)
    assert cells[0] == {"level": 1, "success": pytest.approx(0.82), "success_std": pytest.approx(0.2 / 2**0.5),
                        "seeds": 2}
    # one seed per method: nothing to pool, no such section
    single = open(report.write_report([folders[0], folders[2], folders[4]], str(tmp_path / "single"))).read()
    assert "## Success by method" not in single and not (tmp_path / "single" / "success_vs_level_by_method.png").exists()


@pytest.mark.parametrize("case", ["missing", "format", "schema"])
def test_bad_folders_raise_and_write_nothing(tmp_path, case):
    good = _folder(tmp_path, "good", _results("ok", "p3o", 1, 1.0, False))
    bad_results = {"missing": None, "format": dict(_results("x", "p3o", 1, 1.0, False), format="other"),
                   "schema": dict(_results("x", "p3o", 1, 1.0, False), schema=2)}[case]
    bad = _folder(tmp_path, "bad_folder", bad_results)
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match="bad_folder"):
        report.write_report([good, bad], str(out))
    assert not out.exists()


def test_out_dir_that_cannot_be_created_raises(tmp_path):
    good = _folder(tmp_path, "good", _results("ok", "p3o", 1, 1.0, False))
    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError):
        report.write_report([good], str(tmp_path / "file" / "out"))


def test_a_sequential_result_of_another_policy_is_not_credited_to_the_folder_s_evaluation(tmp_path):
    seq = {"stages": ["stair_recovery", "stair_climbing", "platform_climbing"], "episodes": 10,
           "stage_success": [0.5, 0.4, 0.3], "indicator": "oracle",
           "policy": {"path": "runs/other/model.pt", "label": "other", "fingerprint": "f2"}}
    results = _results("evaluated", "p3o", 1, 1.0, False)
    results["policy"]["fingerprint"] = "f1"
    text = open(report.write_report([_folder(tmp_path, "mixed", results, seq)], str(tmp_path / "r"))).read()
    assert "| oracle indicator | other | 50% | 40% | 30% | 10 |" in text  # the course's own policy
    assert "| evaluated | 50%" not in text
    same = dict(seq, policy=dict(results["policy"]))  # the same policy's course stays its row
    text = open(report.write_report([_folder(tmp_path, "one", results, same)], str(tmp_path / "r2"))).read()
    assert "| oracle indicator | evaluated | 50% | 40% | 30% | 10 |" in text


def test_a_report_written_over_an_older_one_leaves_none_of_its_figures(tmp_path):
    out = tmp_path / "report"
    out.mkdir()
    (out / "report.md").write_text("# old\n\n![old](torque_speed_gone.png)\n")
    (out / "torque_speed_gone.png").write_bytes(b"old figure")
    (out / "notes.txt").write_text("mine")  # not the report's: kept
    report.write_report([_folder(tmp_path, "a", _results("a", "p3o", 1, 1.0, False))], str(out))
    assert sorted(os.listdir(out)) == ["notes.txt", "report.md", "success_vs_level.png"]
