"""The daemon's Zenoh outputs on a thread of their own: the tick queues, this thread puts."""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any

from smpc_offboard.app.gate import NoGate, TickGate

log = logging.getLogger(__name__)


class Publisher:
    """State, plan and tracks from the control loop (offer: never blocks the tick) to the
    session's publishers (zenoh_feed.Outputs), after the tick in progress (the gate)."""

    def __init__(self, outputs: Any, gate: TickGate | NoGate, maxsize: int = 1000) -> None:
        self.outputs, self.gate = outputs, gate
        self.q: queue.Queue[tuple[str, bytes] | None] = queue.Queue(maxsize=maxsize)
        self.thread = threading.Thread(target=self._run, name="zenoh-pub", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def offer(self, what: str, payload: bytes) -> None:
        try:
            self.q.put_nowait((what, payload))
        except queue.Full:
            pass  # decimation under load: the next one carries newer data

    def stop(self) -> None:
        """The thread ends after what is queued; the outputs are closed."""
        self.q.put(None)
        self.thread.join(2.0)
        try:
            self.outputs.close()
        except Exception as e:  # a closing session must not hide the summary
            log.warning("zenoh close: %s", e)

    def _run(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            what, payload = item
            self.gate.wait_idle()
            try:
                getattr(self.outputs, what).put(payload)
            except Exception as e:
                log.warning("zenoh publish %s failed: %s", what, e)
