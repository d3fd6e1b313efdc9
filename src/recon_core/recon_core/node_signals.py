"""Stopping a node process on SIGINT or SIGTERM from its main thread, without rclpy's handlers.

rclpy's default handlers (``rclpy.init()``) shut the context down from a thread of their own
and then trigger each executor's guard condition, while the main thread, woken by the
shutdown, is already tearing its executor down: the trigger can hit a guard condition just
destroyed. CI saw it once, a segfault in ``rcl_trigger_guard_condition`` when sim_camera was
sent SIGINT (rclpy 7.1.5). The nodes therefore init rclpy with
``signal_handler_options=SignalHandlerOptions.NO`` and spin with ``spin_until_signalled``: the
signal only sets a flag, and the main thread then shuts down in order (context, executor,
node). Duck-typed on the executor, so the core imports no rclpy. ``GoalTracker`` ends a
node's running action goals before that shutdown, with an answer to each client.
"""

from __future__ import annotations

import os
import signal
import threading
import time

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals rclpy's default handlers catch, and so the ones a launch file sends."""


def spin_until_signalled(executor, poll_s: float = 0.1) -> int | None:
    """Spin ``executor`` until SIGINT or SIGTERM arrives (its number is returned) or the
    executor's context is shut down by someone else (None).

    ``poll_s`` bounds how long a signal waits for the executor's wait to return. The first
    signal puts the process's old handlers back, so a second one forces the exit (Python's
    KeyboardInterrupt for SIGINT) even while a long callback holds a single-threaded
    executor. Raises what ``spin_once`` raises."""
    received: list[int] = []
    stop = threading.Event()
    previous: dict = {}

    def restore_handlers():
        for signum, handler in previous.items():
            signal.signal(signum, handler)

    def on_signal(signum, _frame):
        received.append(signum)
        stop.set()
        restore_handlers()

    context = getattr(executor, "context", None)  # rclpy's MultiThreadedExecutor swallows
    previous.update({signum: signal.signal(signum, on_signal) for signum in STOP_SIGNALS})
    try:  # ExternalShutdownException, so the context is also asked
        while not stop.is_set() and (context is None or context.ok()):
            executor.spin_once(timeout_sec=poll_s)
    finally:
        restore_handlers()
    return received[0] if received else None


class GoalTracker:
    """The action goals a node is running, so that a stop ends them first.

    A node's main calls ``stop(executor)`` after the spinning ends and before the context
    shuts down: ``stopping`` tells each goal's loop to give up, and the executor spins on
    until every goal has ended and its answer has gone out (rclpy sends an action's result
    from an executor task, so an answer made after the last spin never reaches the client).
    Ctrl-C thus ends a process within seconds, not when a 10-minute plan or a flight is done,
    and each client hears why."""

    def __init__(self):
        self.stopping = threading.Event()
        """Set by stop(): goals end at their next check."""
        self._running = 0
        self._lock = threading.Lock()

    @property
    def running(self) -> int:
        with self._lock:
            return self._running

    def counted(self, execute):
        """``execute`` (an action server's execute callback), counted while it runs."""
        def run(goal_handle):
            with self._lock:
                self._running += 1
            try:
                return execute(goal_handle)
            finally:
                with self._lock:
                    self._running -= 1
        return run

    def stop(self, executor, timeout_s: float = 5.0, answer_s: float = 0.3) -> bool:
        """Set ``stopping`` and spin ``executor`` until no goal has run for ``answer_s`` (a goal
        accepted just before the stop starts late; the answers go out meanwhile), at most
        ``timeout_s``; False if a goal still runs. Nothing is spun once the context is down,
        and a second SIGINT meanwhile exits the process at once (its goals' threads would
        otherwise hold the interpreter's exit)."""
        self.stopping.set()
        context = getattr(executor, "context", None)
        deadline = time.monotonic() + timeout_s
        quiet_since = None
        try:
            while time.monotonic() < deadline and (context is None or context.ok()):
                now = time.monotonic()
                if self.running:
                    quiet_since = None
                elif quiet_since is None:
                    quiet_since = now
                elif now - quiet_since >= answer_s:
                    break
                executor.spin_once(timeout_sec=0.05)
        except KeyboardInterrupt:
            os._exit(130)
        return self.running == 0
