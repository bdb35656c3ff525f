"""`mujica curves`: every checkpoint of a run scored by the evaluation protocol, plotted."""

import json
import os
import shutil

import pytest

from mujica.config import ConfigError
from mujica.evaluate.curves import checkpoints, learning_curves, parse_runs, read_scalars, scalar


def test_checkpoints_scored_by_the_protocol_and_plotted(tiny_runs, tmp_path, monkeypatch):
    source = tiny_runs["p3o"].log_dir
    assert [it for it, _ in checkpoints(source)] == [1, 2]
    assert [it for it, _ in checkpoints(source, every=5)] == [1, 2]  # the first, every 5th, and the last
    run = str(tmp_path / "run")
    shutil.copytree(source, run)
    os.remove(os.path.join(run, "model_1.pt"))  # one checkpoint keeps the test short
    runs = parse_runs([f"tiny={run}"])
    assert runs == {"tiny": [run]}
    out = str(tmp_path / "curves.png")
    import mujica.evaluate.run as evaluate_run
    seeds, real = [], evaluate_run.run_task
    monkeypatch.setattr(evaluate_run, "run_task", lambda *a, seed, **k: seeds.append(seed) or real(*a, seed=seed, **k))
    # scored on a seed the final evaluation does not use: choosing a checkpoint does not peek at the report's episodes
    curves = learning_curves(runs, ["slope_recovery"], [1], robots=1, tags=["p3o/mean_cost_*"], out=out, seed=100)
    assert seeds == [100] and curves["seed"] == 100
    assert os.path.getsize(out) > 10_000
    assert [(s["iteration"], s["steps"]) for s in curves["scores"]] == [(2, 2 * 16 * 8)]  # its own budget
    success = curves["scores"][0]["slope_recovery"]["success"]
    assert len(success) == 1 and success[0] in (0.0, 1.0)
    with open(tmp_path / "curves.json") as f:
        assert json.load(f)["tasks"] == ["slope_recovery"]
    assert (tmp_path / "curves.csv").read_text().count("\n") == 2  # header + one checkpoint
    # the wildcard averages the matching tags (here: the two costs' rates)
    scalars = read_scalars(run)
    tags = [t for t in scalars if t.startswith("p3o/mean_cost_")]
    assert len(tags) == 3  # the recipe's three constraints
    steps, mean = scalar(scalars, "p3o/mean_cost_*")
    first = [dict(zip(*scalars[t]))[steps[0]] for t in tags]
    assert mean[0] == pytest.approx(sum(first) / len(first))
    assert scalar(scalars, "no/such/*") is None


def test_bad_runs_are_named(tmp_path):
    with pytest.raises(ConfigError, match="no run folder"):
        parse_runs([str(tmp_path / "missing")])
    with pytest.raises(ConfigError, match="holds no checkpoint"):
        parse_runs([f"x={tmp_path}"])


def test_a_stage2_run_is_scored_with_its_selector_choosing(tiny_selector, tmp_path):
    selector_pt, _ = tiny_selector
    run = os.path.dirname(selector_pt)
    out = str(tmp_path / "selector.png")
    curves = learning_curves({"selector": [run]}, ["slope_recovery"], [1], robots=2,
                             tags=["selector/choice_by_situation/fallen/recover"], out=out, every=2)
    score = curves["scores"][-1]["slope_recovery"]
    assert len(score["success"]) == 1
    assert score["fall_response"] is None or 0.0 <= score["fall_response"] <= 1.0
    assert os.path.getsize(out) > 10_000


def test_a_stage2_run_is_scored_on_the_sequential_course(tiny_selector, tmp_path):
    from mujica.evaluate.sequential import STAGES

    run = os.path.dirname(tiny_selector[0])
    out = str(tmp_path / "course.png")
    curves = learning_curves({"selector": [run]}, [], [1], robots=1, tags=[], out=out, seed=3, sequential=4)
    course = curves["scores"][-1]["sequential"]
    assert len(course["success"]) == len(STAGES) and course["success"] == sorted(course["success"], reverse=True)
    assert all(0.0 <= v <= 1.0 for v in course["success"])  # stage-wise: each column needs the ones before it
    assert sum(course["failures"].values()) == round(4 * (1 - course["success"][-1]))
    assert course["fall_response"] is None or 0.0 <= course["fall_response"] <= 1.0
    rows = [r.split(",") for r in (tmp_path / "course.csv").read_text().splitlines()[1:]]
    assert [r[5] for r in rows if r[4] == "sequential"][:3] == list(STAGES)
    assert os.path.getsize(out) > 10_000


def test_tags_alone_up_to_an_iteration_and_smoothed(tiny_runs, tmp_path):
    """No tasks: nothing is scored, the training scalars are plotted; `until` cuts every run at one
    iteration (runs of different lengths compared alike) and `smooth` is a trailing mean."""
    import numpy as np

    from mujica.evaluate.curves import smoothed

    run = tiny_runs["p3o"].log_dir
    out = str(tmp_path / "tags.png")
    curves = learning_curves(parse_runs([f"a={run}"]), [], [1], robots=1, tags=["p3o/kl"], out=out, until=0)
    assert curves["scores"] == [] and os.path.getsize(out) > 5_000
    (series,) = curves["tags"]["p3o/kl"]
    assert series["steps"] == [16 * 8]  # iteration 0 only
    assert [it for it, _ in checkpoints(run, until=1)] == [1]
    np.testing.assert_allclose(smoothed(np.array([1.0, 3.0, 5.0, 7.0]), 2), [1.0, 2.0, 4.0, 6.0])
    np.testing.assert_allclose(smoothed(np.array([1.0, 3.0]), 1), [1.0, 3.0])


def test_curves_needs_something_to_show(tiny_runs, tmp_path):
    from mujica import cli

    with pytest.raises(SystemExit, match="needs --tasks or --sequential to score checkpoints, --tags to plot, or both"):
        cli.main(["curves", tiny_runs["p3o"].log_dir, "--out", str(tmp_path / "c.png")])
    assert not (tmp_path / "c.png").exists()


def test_an_unreadable_checkpoint_is_skipped_and_the_scores_are_written_as_they_come(tiny_runs, tmp_path, monkeypatch,
                                                                                      capsys):
    """One broken checkpoint costs only itself; a stop keeps every score computed before it."""
    import mujica.evaluate.curves as curves_module

    run = str(tmp_path / "run")
    shutil.copytree(tiny_runs["p3o"].log_dir, run)
    with open(os.path.join(run, "model_1.pt"), "wb") as f:
        f.write(b"half a checkpoint")
    shutil.copy(os.path.join(run, "model_2.pt"), os.path.join(run, "model_3.pt"))
    real, calls = curves_module.score_checkpoint, []

    def stopped_at_the_third(path, *args):
        calls.append(path)
        if path.endswith("model_3.pt"):
            raise KeyboardInterrupt  # Ctrl-C while the last checkpoint is scored
        return real(path, *args)

    monkeypatch.setattr(curves_module, "score_checkpoint", stopped_at_the_third)
    out = str(tmp_path / "c.png")
    with pytest.raises(KeyboardInterrupt) as caught:
        learning_curves(parse_runs([f"a={run}"]), ["slope_recovery"], [1], robots=1, tags=[], out=out)
    assert "the scores of 1 checkpoints are in" in caught.value.__notes__[0]
    assert len(calls) == 3  # the broken one tried and skipped, the run went on to the next
    saved = json.load(open(tmp_path / "c.json"))
    assert [s["iteration"] for s in saved["scores"]] == [2]
    assert [s["iteration"] for s in saved["skipped"]] == [1] and "cannot be read" in saved["skipped"][0]["why"]
    assert "skipped iteration 1" in capsys.readouterr().err
    assert (tmp_path / "c.csv").read_text().count("\n") == 2 and not os.path.exists(out)


def test_a_tag_no_run_logged_is_refused_in_one_line_before_any_scoring(tiny_runs, tmp_path):
    from mujica import cli

    with pytest.raises(SystemExit) as exit_:
        cli.main(["curves", tiny_runs["p3o"].log_dir, "--tasks", "slope_recovery", "--tags", "nosuchtag",
                  "--out", str(tmp_path / "c.png")])
    message = str(exit_.value)
    assert message.startswith("mujica: config error: --tags 'nosuchtag': no run logged it") and "\n" not in message
    assert os.listdir(tmp_path) == []
