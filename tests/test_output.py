"""mujica.output: a file or a set of files appears whole or not at all, whatever stops the writing."""

import os
import signal

import pytest

from mujica.output import atomic_file, signals_held, staged_set


def test_a_set_is_moved_in_whole_replacing_the_old_one_and_its_extras(tmp_path):
    folder = tmp_path / "out"
    folder.mkdir()
    for name in ("a.pt", "a.json", "other.txt"):
        (folder / name).write_text("old")
    (folder / "a_eval").mkdir()
    with staged_set(str(folder), replace=("a.pt", "a.json", "a_eval"), last=("a.json",)) as stage:
        for name in ("a.pt", "a.json"):
            (tmp_path / "out" / os.path.basename(stage) / name).write_text("new")
    assert sorted(os.listdir(folder)) == ["a.json", "a.pt", "other.txt"]  # a_eval went with the old set
    assert (folder / "a.pt").read_text() == "new" and (folder / "other.txt").read_text() == "old"


@pytest.mark.parametrize("exists", [True, False])
def test_an_interrupted_set_leaves_the_folder_as_it_was_or_unmade(tmp_path, exists):
    folder = tmp_path / "deep" / "out"
    if exists:
        folder.mkdir(parents=True)
        (folder / "results.json").write_text("old")
    with pytest.raises(KeyboardInterrupt) as caught:
        with staged_set(str(folder), replace=("results.json",)) as stage:
            open(os.path.join(stage, "results.json"), "w").write("half")
            raise KeyboardInterrupt
    if exists:
        assert os.listdir(folder) == ["results.json"] and (folder / "results.json").read_text() == "old"
        assert caught.value.__notes__ == [f"'{folder}' is as it was"]
    else:
        assert not (tmp_path / "deep").exists()  # not even the folders above it
        assert caught.value.__notes__ == [f"'{folder}' was not made"]


def test_a_signal_while_a_set_moves_in_waits_for_the_move(tmp_path):
    moved = []
    with pytest.raises(KeyboardInterrupt) as caught:
        with signals_held("written whole"):
            signal.raise_signal(signal.SIGINT)
            moved.append(True)  # the block goes on to its end
    assert moved == [True] and caught.value.__notes__ == ["written whole"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_file_replaces_the_old_one_only_when_whole_and_a_partial_one_can_be_kept(tmp_path):
    path = tmp_path / "v.mp4"
    path.write_text("old video")
    with atomic_file(str(path)) as tmp:
        assert tmp.endswith(".mp4") and os.path.dirname(tmp) == str(tmp_path)
        open(tmp, "w").write("new video")
    assert path.read_text() == "new video" and os.listdir(tmp_path) == ["v.mp4"]
    with pytest.raises(KeyboardInterrupt) as caught:
        with atomic_file(str(path), keep_partial=True) as tmp:
            open(tmp, "w").write("2 s of 20")
            raise KeyboardInterrupt
    assert path.read_text() == "new video" and (tmp_path / "v.partial.mp4").read_text() == "2 s of 20"
    assert "v.partial.mp4" in caught.value.__notes__[0] and "is as it was" in caught.value.__notes__[0]
    with pytest.raises(ValueError):
        with atomic_file(str(tmp_path / "w.csv")) as tmp:
            open(tmp, "w").write("half")
            raise ValueError("disk full")
    assert sorted(os.listdir(tmp_path)) == ["v.mp4", "v.partial.mp4"]  # the unfinished one removed
