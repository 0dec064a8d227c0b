"""A run directory nothing can spoil: one live run per directory (a lock), no silent overwrite
of a finished run, and files written whole (a temporary name, then a rename).

Hydra's default run directories are timestamped and so always new; these guards matter for
the runs given an explicit `hydra.run.dir`, which is how scripts and Slurm jobs run them.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

from mfsjax.stopping import StopSignals

LOCK = ".lock"
# what makes a directory a run's: its records, checkpoints and the loggers' folders (a new run
# beside old event files would draw both as one curve)
RUN_FILES = ("metrics.jsonl", "results.json", "checkpoints", "tensorboard", "wandb")


class RunDirError(RuntimeError):
    """A run directory that cannot be used as asked; its message is one line."""


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write `data` to path so that a kill mid-write leaves the old file whole."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def run_files(run_dir: Path, depth: int = 1) -> list[Path]:
    """The files and folders in run_dir that a run left (metrics, results, checkpoints,
    actors), and the subfolders, `depth` levels down, that hold one (an experiment's method
    runs)."""
    run_dir = Path(run_dir)
    found = [run_dir / name for name in RUN_FILES if (run_dir / name).exists()]
    found += sorted(run_dir.glob("actor*.msgpack"))
    if depth > 0 and run_dir.is_dir():
        found += [sub for sub in sorted(run_dir.iterdir())
                  if sub.is_dir() and sub not in found and run_files(sub, depth - 1)]
    return found


def claim(run_dir: Path, resume: bool, overwrite: bool) -> list[str]:
    """Check that a run may start in run_dir -> the names removed (with overwrite).

    A directory that holds a run is refused unless resume (continue it) or overwrite (start
    over: the run's files are removed); resume and overwrite together are refused too."""
    if resume and overwrite:
        raise RunDirError("resume=true and overwrite=true together are invalid: allowed one of "
                          "them (continue the run, or start over)")
    found = run_files(run_dir)
    if not found or resume:
        return []
    if not overwrite:
        raise RunDirError(f"{run_dir} holds a run ({', '.join(p.name for p in found)}): "
                          f"resume=true continues it, overwrite=true starts over")
    for path in found:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    return [path.name for path in found]


@contextlib.contextmanager
def hold(run_dir: Path, resume: bool = False, overwrite: bool = False) -> Iterator[StopSignals]:
    """Own run_dir for one run, the one place that does so: its lock (a killed run's taken over,
    with a one-line note), the `claim` (resume, overwrite: what was removed is noted), and
    SIGTERM / SIGINT as one-line stops -> that `StopSignals`. Entered again in the process that
    holds it (the runner, then `train` in the same directory) it claims nothing again; its
    StopSignals nest, the outer one's handlers back on exit."""
    lock = RunLock(run_dir)
    with lock:
        if not lock.reentered:
            if lock.taken_over:
                print(f"took over {lock.path} from process {lock.taken_over}, which is gone",
                      file=sys.stderr, flush=True)
            removed = claim(run_dir, resume, overwrite)
            if removed:
                print(f"overwrite=true: removed {', '.join(removed)} from {run_dir}",
                      file=sys.stderr, flush=True)
        with StopSignals() as stop:
            yield stop


class RunLock:
    """An exclusive lock on run_dir/.lock held while a run writes there (fcntl.flock: the
    kernel drops it when the process dies, so a killed run's lock is taken over). Entering it
    again in the process that holds it is allowed (`reentered`)."""

    _held: dict[Path, int] = {}  # lock path -> how many times this process entered it

    def __init__(self, run_dir: Path):
        self.path = (Path(run_dir) / LOCK).absolute()
        self._file = None
        self.taken_over: str | None = None  # "pid@host" of a run that died holding the lock
        self.reentered = False  # this process held it already

    def __enter__(self) -> RunLock:
        if self.path in RunLock._held:
            RunLock._held[self.path] += 1
            self.reentered = True
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        file = open(self.path, "a+")
        try:
            fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            file.seek(0)
            holder = file.read().strip() or "unknown"
            file.close()
            raise RunDirError(f"{self.path.parent} is in use by process {holder} (it holds "
                              f"{self.path}): wait for it to end, or use another "
                              f"hydra.run.dir") from None
        file.seek(0)
        self.taken_over = file.read().strip() or None
        file.seek(0)
        file.truncate()
        file.write(f"{os.getpid()}@{socket.gethostname()}")
        file.flush()
        self._file = file
        RunLock._held[self.path] = 1
        return self

    def __exit__(self, *exc) -> None:
        RunLock._held[self.path] -= 1
        if RunLock._held[self.path]:
            return
        del RunLock._held[self.path]
        self._file.truncate(0)  # emptied, not removed: a process waiting on it keeps one file
        self._file.flush()
        fcntl.flock(self._file, fcntl.LOCK_UN)
        self._file.close()
        self._file = None


def differences(saved, now, prefix: str = "") -> list[str]:
    """"field: <now> now, <saved> in the run" for each leaf that differs between two nested
    config dicts (a field only one of them has reads as missing)."""
    if isinstance(saved, dict) and isinstance(now, dict):
        out = []
        for key in sorted(set(saved) | set(now)):
            missing = "(missing)"
            out += differences(saved.get(key, missing), now.get(key, missing),
                               f"{prefix}{key}.")
        return out
    if saved == now:
        return []
    return [f"{prefix[:-1]}: {now} now, {saved} in the run"]
