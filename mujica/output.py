"""Outputs written whole or not at all, by every command that writes results.

- `atomic_file(path)`: a file written under a temporary name beside it and renamed onto `path` when
  the writing ended without error; otherwise `path` is as it was (a video's partial file can be kept,
  named NAME.partial.SUFFIX, and said so).
- `staged_set(folder, replace)`: a set of files and folders (a shipped policy, an evaluation, a report)
  written into a hidden staging folder inside `folder`, then moved in together, the entries of the
  old set named in `replace` moved out first; an error or Ctrl-C before that leaves `folder` as it was
  (not even made, when it was not there).
- `signals_held()`: SIGINT and SIGTERM wait while a set is moved into place, then act.

An interruption these helpers handle carries a note (`BaseException.add_note`) saying what was kept:
the command line prints it as its one line.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterable, Iterator

STAGING_PREFIX = ".mujica-staging-"
_REPLACED = ".replaced"  # inside the staging folder: the old set, removed with it


@contextlib.contextmanager
def signals_held(note: str = "") -> Iterator[None]:
    """SIGINT and SIGTERM that come during the block are acted on at its end (a set is never moved in
    half); the KeyboardInterrupt they raise then carries `note`. Outside the main thread: nothing held."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: came.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
    if came:
        try:
            signal.raise_signal(came[0])  # the handler the process had: KeyboardInterrupt, or its own
        except KeyboardInterrupt as err:
            if note:
                err.add_note(note)
            raise


def _noted(err: BaseException, note: str) -> None:
    if isinstance(err, KeyboardInterrupt) and note:
        err.add_note(note)


@contextlib.contextmanager
def atomic_file(path: str, keep_partial: bool = False) -> Iterator[str]:
    """Yield the temporary path (same suffix as `path`, in its folder) to write; it replaces `path`
    when the block ends without error. On an error or interruption `path` is left as it was and the
    partial file removed, or with `keep_partial` kept as NAME.partial.SUFFIX (a video up to the stop)."""
    folder, base = os.path.split(os.path.abspath(path))
    stem, suffix = os.path.splitext(base)
    if keep_partial:  # made by its writer (a video recorder), folder included, or not at all
        tmp = os.path.join(os.path.dirname(path), f"{stem}.partial{suffix}")  # named as the user named `path`
    else:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{stem}.", suffix=f".tmp{suffix}", dir=folder)
        os.close(fd)
    try:
        yield tmp
    except BaseException as err:
        kept = keep_partial and os.path.isfile(tmp) and os.path.getsize(tmp) > 0
        if not kept and os.path.lexists(tmp):
            os.remove(tmp)
        unchanged = f"'{path}' is as it was" if os.path.exists(path) else f"'{path}' was not written"
        _noted(err, f"the partial file is '{tmp}'; {unchanged}" if kept else unchanged)
        raise
    if os.path.isfile(tmp):
        os.chmod(tmp, 0o644)  # mkstemp's owner-only mode: an output is meant to be read by others
        os.replace(tmp, path)


def _made_folders(folder: str) -> list[str]:
    """The folders `os.makedirs(folder)` is about to make, deepest first."""
    made = []
    probe = os.path.abspath(folder)
    while not os.path.exists(probe):
        made.append(probe)
        probe = os.path.dirname(probe)
    return made


@contextlib.contextmanager
def staged_set(folder: str, replace: Iterable[str] = (), last: Iterable[str] = ()) -> Iterator[str]:
    """Yield a hidden staging folder inside `folder` to write a set of entries into. When the block
    ends without error, the entries of `folder` named in `replace` and those the set brings again are
    moved out, the set is moved in (the names in `last` at the end: a card that says the set is
    there), and the old entries are deleted, all with signals held; a failed move puts everything back.
    On an error or interruption in the block the staging folder is removed and `folder` is as it was."""
    made = _made_folders(folder)
    os.makedirs(folder, exist_ok=True)
    stage = tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=folder)
    try:
        yield stage
    except BaseException as err:
        shutil.rmtree(stage, ignore_errors=True)
        for path in made:  # the folders made for this set, if nothing else came into them
            with contextlib.suppress(OSError):
                os.rmdir(path)
        _noted(err, f"'{folder}' is as it was" if not made else f"'{folder}' was not made")
        raise
    ordered = sorted(os.listdir(stage), key=lambda n: (n in set(last), n))
    with signals_held(f"'{folder}' holds the whole new set: the stop came as it was moved in"):
        _commit(stage, folder, ordered, sorted(set(replace) | set(ordered)))
    shutil.rmtree(stage, ignore_errors=True)


def _commit(stage: str, folder: str, names: list[str], old: list[str]) -> None:
    trash = os.path.join(stage, _REPLACED)
    os.mkdir(trash)
    moved_out, moved_in = [], []
    try:
        for name in old:
            if os.path.lexists(os.path.join(folder, name)):
                os.rename(os.path.join(folder, name), os.path.join(trash, name))
                moved_out.append(name)
        for name in names:
            os.rename(os.path.join(stage, name), os.path.join(folder, name))
            moved_in.append(name)
    except OSError:
        for name in reversed(moved_in):  # undo: the old set back as it was
            os.rename(os.path.join(folder, name), os.path.join(stage, name))
        for name in reversed(moved_out):
            os.rename(os.path.join(trash, name), os.path.join(folder, name))
        raise
