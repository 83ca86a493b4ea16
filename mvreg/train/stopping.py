"""When a training call stops early: its wall-clock budget (:class:`TimeBudget`) and SIGINT / SIGTERM
(:class:`StopSignals`); the loop checks both between steps and writes a checkpoint before it stops."""

from __future__ import annotations

import signal
import sys
import time


class TimeBudget:
    """A wall-clock budget for one training call. ``exhausted()`` says whether one more step would leave too
    little time for what must follow it: a validation and the checkpoints, each estimated by its last measured
    duration, plus the steps until the next point where processes can agree to stop (every step for one process;
    every ``log_every`` steps under DDP, where the decision costs a collective)."""

    def __init__(self, t_start: float, seconds: float, distributed: bool):
        self.t_start, self.seconds, self.distributed = t_start, float(seconds), distributed
        self.validation_s = 0.0
        self.save_s = 0.0
        self.step_s = 0.0  # moving average of one step's wall time
        self._t_prev: float | None = None

    def step_done(self, now: float) -> None:
        if self._t_prev is not None:
            dt = now - self._t_prev
            self.step_s = dt if self.step_s == 0 else 0.8 * self.step_s + 0.2 * dt
        self._t_prev = now

    def paused(self, now: float) -> None:
        """Validation or a checkpoint ran: the next step's time starts afresh."""
        self._t_prev = now

    def exhausted(self, now: float, steps_to_decision: int) -> bool:
        reserve = self.validation_s + self.save_s + (steps_to_decision + 1) * self.step_s
        return now - self.t_start + reserve >= self.seconds

    def elapsed(self) -> float:
        return time.perf_counter() - self.t_start


class StopSignals:
    """SIGINT / SIGTERM set a flag that the loop checks between steps (a checkpoint is then written); a second
    signal interrupts at once."""

    def __init__(self):
        self.flag = False
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: leave the default handlers
                pass
        return self

    def _handle(self, signum, frame):
        if self.flag:
            raise KeyboardInterrupt
        self.flag = True
        print(
            f"\n[mvreg.train] received signal {signum}: finishing this step, writing a checkpoint, stopping "
            "(send it again to stop at once)",
            file=sys.stderr,
            flush=True,
        )

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False
