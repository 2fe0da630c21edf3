"""Stopping a run: SIGINT/SIGTERM ask for a stop at the next step boundary, agreed by all processes.

Also the test hooks that inject a signal or an error at a given step (environment variables read
when the loop starts; tests set them on train.py subprocesses or in-process).
"""

from __future__ import annotations

import os
import signal

from topicfm_jax.utils.stop import StopOnSignal


class StopRequest(StopOnSignal):
    """`utils.stop.StopOnSignal` for the training loop, installed when made: the first signal lets the step in
    flight finish and the run save; the second aborts without saving. `agreed(n_proc)` is the loop's check at
    a step boundary: with several processes it is true on every process as soon as any process was signalled
    (one small all-gather per step), so all stop and save at the same step.
    """

    def __init__(self):
        super().__init__("the step in flight, then saving")
        self.install()

    def agreed(self, n_proc: int) -> bool:
        if n_proc == 1:
            return bool(self.requested)
        import numpy as np
        from jax.experimental import multihost_utils

        flags = multihost_utils.process_allgather(np.int32(bool(self.requested)))
        if np.any(flags) and not self.requested:
            self.requested = "a signal to another process"
        return bool(self.requested)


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
