"""An rclpy ActionClient that cannot lose a response to its own request.

rclpy 7.1 (Jazzy) sends a goal, cancel or result request first and records its sequence
number after; on a MultiThreadedExecutor another thread can take the server's answer in
between, find no record, log "Ignoring unexpected goal response" and drop it, and the request's
future never completes. CI saw it once: the bridge asked view_planner to re-plan, the answer
(NO_PLAN) came back 8 ms later and was dropped, and the bridge waited out its whole
``replan_timeout_s``. rclpy's service Client holds a lock across sending and recording; this
class does the same for the action's three requests, and the response handler waits for it.
"""

from __future__ import annotations

import threading

from rclpy.action import ActionClient


class RecordedRequestActionClient(ActionClient):
    """ActionClient whose requests are recorded before their responses can be handled."""

    def __init__(self, *args, **kwargs):
        self._sending = threading.Lock()
        super().__init__(*args, **kwargs)

    def send_goal_async(self, *args, **kwargs):
        with self._sending:
            return super().send_goal_async(*args, **kwargs)

    def _cancel_goal_async(self, goal_handle):
        with self._sending:
            return super()._cancel_goal_async(goal_handle)

    def _get_result_async(self, goal_handle):
        with self._sending:
            return super()._get_result_async(goal_handle)

    async def execute(self, taken_data):
        # A response taken while its request is being recorded waits for the record; the lock
        # is not held across the feedback callbacks the handler awaits.
        with self._sending:
            pass
        await super().execute(taken_data)
