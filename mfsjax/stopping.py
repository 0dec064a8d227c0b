"""Stopping on SIGTERM (Slurm's notice before preemption) or SIGINT (Ctrl-C) without losing
the work since the last checkpoint: the run finishes the epoch it is in, saves a checkpoint
and raises `Stopped`, whose one line the runner prints before it exits with 143 or 130.

Before the first epoch of a call has finished (while it compiles) there is nothing to save
yet, so a signal raises `Stopped` at once; a second signal ends the process at once.
"""

from __future__ import annotations

import gc
import os
import signal
import sys
import threading

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Stopped(Exception):
    """A run stopped by a signal, after its checkpoint (if it had one to write)."""

    def __init__(self, signum: int, cycle: int):
        self.signum, self.cycle = signum, cycle
        self.exit_code = 128 + signum  # 143 for SIGTERM, 130 for SIGINT, as a shell reports
        super().__init__(f"stopped by {signal.Signals(signum).name} at cycle {cycle}; resume "
                         f"with resume=true")


class StopSignals:
    """While entered (in the main thread; elsewhere it does nothing), SIGTERM and SIGINT
    request a stop: `requested` is the first signal's number, checked by the training loop
    between epochs; until `armed`, a signal raises Stopped(signum, cycle) at once."""

    def __init__(self, cycle: int = 0):
        self.requested: int | None = None
        self.armed = False  # set once an epoch has finished: a stop can then wait for a checkpoint
        self.cycle = cycle  # the cycle reached, for the message
        self._previous = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        if self.requested is not None:  # the second signal: now
            name = signal.Signals(signum).name
            print(f"stopped by a second {name} at cycle {self.cycle}, without a checkpoint",
                  file=sys.stderr, flush=True)
            os._exit(128 + signum)
        if not self.armed and _in_gc_callback(frame):
            # raised here, Stopped would be printed and dropped: the signal is sent again a
            # moment later, until it lands after the collector's callback has returned
            resend = threading.Timer(0.05, os.kill, (os.getpid(), signum))
            resend.daemon = True
            resend.start()
            return
        self.requested = signum
        if not self.armed:
            raise Stopped(signum, self.cycle)


def _in_gc_callback(frame) -> bool:
    """Whether `frame` runs inside a garbage-collector callback (JAX registers one)."""
    codes = {getattr(callback, "__code__", None) for callback in gc.callbacks}
    while frame is not None:
        if frame.f_code in codes:
            return True
        frame = frame.f_back
    return False
