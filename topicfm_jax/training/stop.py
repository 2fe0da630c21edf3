"""Stopping a run: SIGINT/SIGTERM ask for a stop, at the next step boundary (one process) or at the next
stop check the processes agree at (several: every `loop.STOP_CHECK_EVERY` steps).

Also the test hooks that inject a signal or an error at a given step (environment variables read
when the loop starts; tests set them on train.py subprocesses or in-process).
"""

from __future__ import annotations

import os
import signal

from topicfm_jax.utils.stop import StopOnSignal


class StopRequest(StopOnSignal):
    """`utils.stop.StopOnSignal` for the training loop, installed when made: the first signal lets the step in
    flight finish and the run save; the second aborts without saving.

    `agreed(step)` is the loop's check at the boundary before `step`. One process: true as soon as a signal
    came. `n_proc` processes: they agree only at the steps that are multiples of `every` (the same steps on
    every process), through one small all-gather, which is true on every process as soon as any process was
    signalled; so all stop and save at the same step, at most `every - 1` steps after the signal, and the
    all-gather (a wait for every process, and for the step in flight) runs once every `every` steps.
    """

    def __init__(self, n_proc: int = 1, every: int = 1):
        if not isinstance(every, int) or every < 1:
            raise ValueError(f"every: {every!r} is not a positive integer (steps between the stop checks)")
        self.n_proc, self.every = n_proc, every
        several = n_proc > 1 and every > 1
        super().__init__("the step in flight" + (f" and the steps up to the next multiple of {every}, where the "
                                                 f"{n_proc} processes stop together" if several else "")
                         + ", then saving")
        self.install()

    def agreed(self, step: int) -> bool:
        if self.n_proc == 1:
            return bool(self.requested)
        if step % self.every:
            return False
        if any_process(bool(self.requested)) and not self.requested:
            self.requested = "a signal to another process"
        return bool(self.requested)


def any_process(flag: bool) -> bool:
    """Whether `flag` is true on any process of the run: one all-gather of one int32 per process (every process
    must call it, at the same point of its program)."""
    import numpy as np
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.int32(flag))))


def test_signal_hook():
    """Test hook: TOPICFM_TEST_SIGNAL_AT="STEP[:SIG],..." (SIG: TERM or INT, default TERM) sends this
    process the signal right after the step that starts at STEP is dispatched (its state already
    donated, its results not yet taken): the moment at which raising in the handler used to lose the
    run. An entry given twice sends the signal twice."""
    at: dict[int, list[int]] = {}
    for item in os.environ.get("TOPICFM_TEST_SIGNAL_AT", "").split(","):
        if item.strip():
            k, _, name = item.strip().partition(":")
            at.setdefault(int(k), []).append(getattr(signal, f"SIG{name or 'TERM'}"))

    def hook(step, new_state, metrics):
        for sig in at.get(step, ()):
            os.kill(os.getpid(), sig)
        return new_state, metrics

    return hook


def test_fail_hook():
    """Test hook: TOPICFM_TEST_FAIL_AT=STEP raises an unexpected error in the loop once STEP is reached."""
    at = os.environ.get("TOPICFM_TEST_FAIL_AT")

    def hook(step):
        if at is not None and step == int(at):
            raise RuntimeError(f"test failure injected at step {step} (TOPICFM_TEST_FAIL_AT)")

    return hook
