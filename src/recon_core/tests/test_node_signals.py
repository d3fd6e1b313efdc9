"""spin_until_signalled and GoalTracker on stand-in executors (no rclpy): the signal stops the
spinning in the main thread, from either of the signals a launch file sends, and the old
handlers come back; a stop ends the running goals while the executor still spins."""

import os
import signal
import threading
import time

import pytest

from recon_core.node_signals import STOP_SIGNALS, GoalTracker, spin_until_signalled


class SignallingExecutor:
    """Counts spin_once calls and sends this process ``signum`` at the ``at``-th."""

    def __init__(self, signum: int, at: int):
        self.signum, self.at, self.calls, self.timeouts = signum, at, 0, []

    def spin_once(self, timeout_sec=None):
        self.calls += 1
        self.timeouts.append(timeout_sec)
        if self.calls == self.at:
            os.kill(os.getpid(), self.signum)
        if self.calls > self.at + 5:
            raise AssertionError("still spinning after the signal")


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


def test_the_first_signal_restores_the_old_handlers_so_a_second_one_forces():
    before = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    seen_inside = []

    class SignalTwice(SignallingExecutor):
        def spin_once(self, timeout_sec=None):
            super().spin_once(timeout_sec)
            if self.calls == self.at:  # the handler ran at the kill: the old ones are back
                seen_inside.append({s: signal.getsignal(s) for s in STOP_SIGNALS})

    assert spin_until_signalled(SignalTwice(signal.SIGTERM, at=2), poll_s=0.01) == signal.SIGTERM
    assert seen_inside == [before]


def test_a_shut_down_context_ends_the_spinning_without_a_signal():
    class Context:
        def __init__(self):
            self.checks = 0

        def ok(self):
            self.checks += 1
            return self.checks < 4

    class Executor:
        def __init__(self):
            self.context, self.calls = Context(), 0

        def spin_once(self, timeout_sec=None):
            self.calls += 1

    executor = Executor()
    assert spin_until_signalled(executor, poll_s=0.01) is None
    assert executor.calls == 3


class CountingExecutor:
    def __init__(self):
        self.calls = 0

    def spin_once(self, timeout_sec=None):
        self.calls += 1
        time.sleep(timeout_sec)


def test_stop_ends_the_running_goals_and_spins_on_for_their_answers():
    goals = GoalTracker()
    ended = threading.Event()
    entered = threading.Event()

    def plan(goal_handle):
        entered.set()
        while not goals.stopping.wait(0.01):
            pass
        time.sleep(0.1)  # the goal's clean-up: stop() must wait for it
        ended.set()
        return goal_handle

    runner = threading.Thread(target=goals.counted(plan), args=("goal",))
    runner.start()
    assert entered.wait(5.0) and goals.running == 1
    executor = CountingExecutor()
    started = time.monotonic()
    assert goals.stop(executor, timeout_s=5.0, answer_s=0.2)
    assert ended.is_set() and goals.running == 0
    assert 0.3 <= time.monotonic() - started < 2.0  # the goal's 0.1 s, then the 0.2 s of answers
    assert executor.calls >= 4
    runner.join(1.0)


def test_stop_gives_up_on_a_goal_that_ignores_it():
    goals = GoalTracker()
    release = threading.Event()
    runner = threading.Thread(target=goals.counted(lambda _: release.wait(10.0)), args=("goal",))
    runner.start()
    while goals.running == 0:
        time.sleep(0.01)
    started = time.monotonic()
    assert not goals.stop(CountingExecutor(), timeout_s=0.3, answer_s=0.0)
    assert 0.3 <= time.monotonic() - started < 1.5
    release.set()
    runner.join(1.0)
    assert goals.running == 0


def test_stop_waits_for_a_goal_accepted_before_it_that_starts_late():
    """A goal accepted just before the stop, whose execute task the executor runs only in the
    stop's spinning (as rclpy's does): stop() must wait for it to end."""
    goals = GoalTracker()
    ended = threading.Event()
    runner = threading.Thread(target=goals.counted(lambda _: (time.sleep(0.5), ended.set())),
                              args=("goal",))

    class LateStart(CountingExecutor):
        def spin_once(self, timeout_sec=None):
            if self.calls == 1:  # the second spin dispatches the accepted goal
                runner.start()
                while goals.running == 0 and not ended.is_set():
                    time.sleep(0.001)
            super().spin_once(timeout_sec)

    assert goals.stop(LateStart(), timeout_s=5.0, answer_s=0.3)
    assert ended.is_set()
    runner.join(1.0)


def test_stop_spins_nothing_once_the_context_is_down():
    class Down:
        def ok(self):
            return False

    executor = CountingExecutor()
    executor.context = Down()
    assert GoalTracker().stop(executor, timeout_s=1.0)
    assert executor.calls == 0
