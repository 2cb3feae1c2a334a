"""The guide planner's thread: plans the guide path beside the control loop (guiding.py).

The control loop hands it the latest `GuideRequest` (a newer one replaces one not yet begun)
and takes the finished `GuidePath` at a later tick; a plan takes a few milliseconds of numpy,
which this thread spends outside the tick (it waits while a tick runs, like the feed and the
publisher: gate.py). A request whose flight has ended is planned for nothing and dropped.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.control.guide import GuidePath, GuideRequest

log = logging.getLogger(__name__)


class GuideWorker:
    def __init__(self, gate: Any = None) -> None:
        self._cv = threading.Condition()
        self._job: tuple[SmpcController, GuideRequest] | None = None
        self._done: tuple[SmpcController, GuidePath] | None = None
        self._previous: dict[int, GuidePath] = {}
        self._stop = False
        self._gate = gate
        self.planned = self.failures = 0
        self._thread = threading.Thread(target=self._run, name="guide", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, controller: SmpcController, request: GuideRequest) -> None:
        with self._cv:
            self._job = (controller, request)
            self._cv.notify()

    def take(self, controller: SmpcController) -> GuidePath | None:
        """The guide planned for this controller since the last take, if any."""
        with self._cv:
            done, self._done = self._done, None
        return done[1] if done is not None and done[0] is controller else None

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        if self._thread.is_alive():
            self._thread.join(2.0)

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                assert self._job is not None
                ctl, req = self._job
                self._job = None
            if self._gate is not None:
                self._gate.wait_idle()
            try:
                path = ctl.plan_guide(req, self._previous.get(id(ctl)))
            except Exception as e:  # a planner bug must not stop the guide, nor the flight: the last one stays
                self.failures += 1
                log.warning("guide planning failed: %s", e)
                continue
            self._previous = {id(ctl): path}
            self.planned += 1
            with self._cv:
                self._done = (ctl, path)
