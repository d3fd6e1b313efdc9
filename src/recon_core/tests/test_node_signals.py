"""spin_until_signalled on a stand-in executor (no rclpy): the signal stops the spinning in the
main thread, from either of the signals a launch file sends, and the old handlers come back."""

import os
import signal

import pytest

from recon_core.node_signals import STOP_SIGNALS, spin_until_signalled


class SignallingExecutor:
    """Counts spin_once calls and sends this process ``signum`` at the ``at``-th."""

    def __init__(self, signum: int, at: int):
        self.signum, self.at, self.calls, self.timeouts = signum, at, 0, []

    def spin_once(self, timeout_sec=None):
        self.calls += 1
        self.timeouts.append(timeout_sec)
        if self.calls == self.at:
            os.kill(os.getpid(), self.signum)


@pytest.mark.parametrize("signum", STOP_SIGNALS)
def test_a_stop_signal_ends_the_spinning_and_the_old_handlers_come_back(signum):
    before = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    executor = SignallingExecutor(signum, at=3)
    assert spin_until_signalled(executor, poll_s=0.05) == signum
    assert executor.calls == 3  # the signal is handled before the next spin_once
    assert executor.timeouts == [0.05] * 3
    assert {s: signal.getsignal(s) for s in STOP_SIGNALS} == before


def test_an_error_while_spinning_propagates_and_restores_the_handlers():
    before = {s: signal.getsignal(s) for s in STOP_SIGNALS}

    class Failing:
        def spin_once(self, timeout_sec=None):
            raise RuntimeError("context shut down")

    with pytest.raises(RuntimeError, match="context shut down"):
        spin_until_signalled(Failing())
    assert {s: signal.getsignal(s) for s in STOP_SIGNALS} == before
