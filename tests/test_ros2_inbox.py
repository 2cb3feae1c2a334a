"""The bridge's inbox: publishers served in turn, a flooding one shed from its own queue only."""

from __future__ import annotations

import threading

from smpc_offboard.io.ros2.inbox import FairInbox


def test_publishers_are_served_in_turn_and_a_flood_sheds_only_its_own() -> None:
    box: FairInbox[str] = FairInbox(depth=4)
    for i in range(100):                     # a flood from one publisher...
        box.put(b"flood", f"f{i}")
    assert box.put(b"camera", "c0") and box.put(b"camera", "c1")   # ...and a detector's two messages
    assert box.shed == 96 and box.pending() == 6
    got = [box.get(0.1) for _ in range(6)]
    # the flood's newest four, the detector's two, alternating from the first publisher heard
    assert got == ["f96", "c0", "f97", "c1", "f98", "f99"]
    assert box.get(0.01) is None


def test_the_number_of_publishers_is_bounded() -> None:
    box: FairInbox[int] = FairInbox(depth=2, max_sources=3)
    for s in (b"a", b"b", b"c"):
        box.put(s, 1)
    assert not box.put(b"d", 1) and box.shed == 1          # all three busy: the newcomer waits its turn
    assert box.get(0.1) == 1                               # a is served, so idle
    assert box.put(b"d", 2) and box.pending() == 3         # and gives its place


def test_close_wakes_a_waiting_worker() -> None:
    box: FairInbox[int] = FairInbox(depth=2)
    out: list[int | None] = []
    th = threading.Thread(target=lambda: out.append(box.get(30.0)))
    th.start()
    box.close()
    th.join(5.0)
    assert out == [None] and not th.is_alive()
