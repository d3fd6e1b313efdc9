"""Stopping a node process on SIGINT or SIGTERM from its main thread, without rclpy's handlers.

rclpy's default handlers (``rclpy.init()``) shut the context down from a thread of their own
and then trigger each executor's guard condition, while the main thread, woken by the
shutdown, is already tearing its executor down: the trigger can hit a guard condition just
destroyed. CI saw it once, a segfault in ``rcl_trigger_guard_condition`` when sim_camera was
sent SIGINT (rclpy 7.1.5). The nodes therefore init rclpy with
``signal_handler_options=SignalHandlerOptions.NO`` and spin with ``spin_until_signalled``: the
signal only sets a flag, and the main thread then shuts down in order (context, executor,
node). Duck-typed on the executor, so the core imports no rclpy.
"""

from __future__ import annotations

import signal
import threading

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals rclpy's default handlers catch, and so the ones a launch file sends."""


def spin_until_signalled(executor, poll_s: float = 0.1) -> int:
    """Spin ``executor`` until SIGINT or SIGTERM arrives; the signal's number.

    ``poll_s`` bounds how long a signal waits for the executor's wait to return. Raises what
    ``spin_once`` raises (rclpy's ExternalShutdownException when the context is shut down
    by someone else)."""
    received: list[int] = []
    stop = threading.Event()

    def on_signal(signum, _frame):
        received.append(signum)
        stop.set()

    previous = {signum: signal.signal(signum, on_signal) for signum in STOP_SIGNALS}
    try:
        while not stop.is_set():
            executor.spin_once(timeout_sec=poll_s)
    finally:  # a second signal during the shutdown gets the process's old handler (it forces)
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return received[0]
