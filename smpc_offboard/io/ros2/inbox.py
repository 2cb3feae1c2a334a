"""The bridge's inbox: what Zenoh delivers, queued per publisher and served in turn.

Zenoh calls a subscription's callback on its own thread, in arrival order; decoding there
lets one publisher that sends faster than the bridge decodes (a flood, a misconfigured
detector) hold up every other one behind it, until the perception stack's real detections
reach the tracker seconds late or not at all. So the callback only files the payload under
its publisher (the GID in rmw_zenoh's attachment) and a worker serves the publishers round
robin, one message each: every publisher gets its share of the decoding. A publisher's queue
holds its newest `depth` messages; an older one pushed out is shed (counted, never decoded:
it would be stale by the time it is reached).
"""

from __future__ import annotations

import threading
from collections import OrderedDict, deque
from typing import Generic, TypeVar

T = TypeVar("T")


class FairInbox(Generic[T]):
    def __init__(self, depth: int, max_sources: int = 256) -> None:
        self.depth, self.max_sources = depth, max_sources
        self._queues: OrderedDict[bytes, deque[T]] = OrderedDict()
        self._cond = threading.Condition()
        self._closed = False
        self.shed = 0

    def put(self, source: bytes, item: T) -> bool:
        """File `item` under `source`; False when an older item of that source was shed for it."""
        with self._cond:
            q = self._queues.get(source)
            if q is None:
                if len(self._queues) >= self.max_sources:   # per-source state bounded: the idlest goes
                    idle = next((k for k, v in self._queues.items() if not v), None)
                    if idle is None:
                        self.shed += 1
                        return False
                    del self._queues[idle]
                q = self._queues[source] = deque(maxlen=self.depth)
            full = len(q) == self.depth
            q.append(item)
            self.shed += full
            self._cond.notify()
            return not full

    def get(self, timeout_s: float) -> T | None:
        """The next item, the sources taken in turn; None after the timeout or once closed."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._closed or any(self._queues.values()), timeout_s):
                return None
            if self._closed:
                return None
            for source, q in self._queues.items():
                if q:
                    self._queues.move_to_end(source)   # served: last in turn
                    return q.popleft()
        return None

    def pending(self) -> int:
        with self._cond:
            return sum(len(q) for q in self._queues.values())

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
