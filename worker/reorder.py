"""Putting one vehicle's received frames back in sequence order before they are served.

Zenoh keeps one publisher's order on one path, but a vehicle that publishes from several threads, a link that
reconnects, or a replay can deliver a duplicate or swap two frames. Served as they came, one swapped pair restarts
the pairing three times (a gap, a sequence going backwards, another gap). Instead (docs/streaming.md, "Order"):

- a **duplicate** (the same header bytes as a frame seen among the last ``window`` sequence numbers; the header
  holds every blob's CRC-32) is dropped without an answer: the first copy is answered;
- a frame that comes after a **hole** is held up to ``wait_s`` for the missing ones; the frames before the hole are
  served at once, the held ones in order as soon as the hole fills, or anyway when the wait is over (then the hole
  is a gap, reported by the pairing as before);
- a frame that comes **late**, after frames following it were served, is answered ``skipped`` (never paired
  backwards), when it is at most ``window`` behind, was never seen and was captured no later than the newest
  frame seen;
- anything else going backwards (further than ``window``, or a sequence number seen with other bytes) is the
  vehicle restarting its sequence: what is held is served first, then the new sequence starts;
- a served frame that was **rejected** for its content (truncated, corrupt: ``reopen``) does not block a copy: the
  next copy of that sequence number, arriving before any later frame is served, is a **retry**, served as the
  frame itself.

Pure logic (no zenoh, no clock of its own): the worker's processing thread owns one ``Reorder`` per vehicle.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Literal

Verdict = Literal["accepted", "duplicate", "late", "restart", "retry"]


def fingerprint(header_bytes: bytes) -> bytes:
    """What identifies a frame's copies: a digest of its prefix and JSON header (which hold every blob's CRC)."""
    return hashlib.blake2b(header_bytes, digest_size=16).digest()


@dataclass
class Arrival:
    """A frame with a readable header, as the reorder buffer keeps it."""

    seq: int
    received: float  # worker clock, seconds
    item: Any  # what the worker serves (its Pending and FrameHeader)
    retry: bool = False  # another copy of a served frame that was rejected (``Reorder.reopen``)


class Reorder:
    """Sequence order for one vehicle's frames (``offer`` each arrival, then ``release`` what can be served)."""

    def __init__(self, window: int, wait_s: float) -> None:
        self.window = window
        self.wait_s = wait_s
        self.next_seq: int | None = None  # the sequence number the next served frame should have
        self._seen: OrderedDict[int, bytes] = OrderedDict()  # seq -> fingerprint, the last `window` seen
        self._held: list[Arrival] = []
        self._ready: list[Arrival] = []  # to serve before anything held (frames from before a restart)
        self._newest_capture = float("-inf")
        self._reopened: int | None = None  # a served sequence number whose next copy is a retry

    def offer(self, arrival: Arrival, print_: bytes, capture_time: float) -> Verdict:
        """Classify one arrival; an accepted one is kept until ``release`` gives it back in order."""
        seq = arrival.seq
        if seq == self._reopened and self.next_seq == seq + 1 and seq not in self._seen:
            self._reopened = None
            arrival.retry = True
            self._remember(seq, print_)
            self._ready.append(arrival)  # before anything held: it comes before them
            return "retry"
        seen = self._seen.get(seq)
        if seen == print_:
            return "duplicate"
        behind = self.next_seq is not None and seq < self.next_seq
        if behind and seen is None and self.next_seq - seq <= self.window and capture_time <= self._newest_capture:
            self._remember(seq, print_)
            return "late"
        verdict: Verdict = "accepted"
        if behind or seen is not None:  # a sequence number reused with other bytes, or far back: a restart
            ready = self.release(float("inf"))[0]  # (release replaces self._ready)
            self._ready = ready
            self._seen.clear()
            self.next_seq = None
            self._newest_capture = float("-inf")
            verdict = "restart"
        self._newest_capture = max(self._newest_capture, capture_time)
        self._remember(seq, print_)
        self._held.append(arrival)
        return verdict

    def release(self, now: float) -> tuple[list[Arrival], float | None]:
        """The frames to serve now, in order, and when the ones still held must be served anyway (or None).

        Served: everything up to the first hole, and everything after it once the oldest frame waiting behind the
        hole arrived ``wait_s`` before ``now``.
        """
        out, self._ready = self._ready, []
        if not self._held:
            return out, None
        held = sorted(self._held, key=lambda a: a.seq)
        expected = held[0].seq if self.next_seq is None else self.next_seq
        cut = 0
        while cut < len(held) and held[cut].seq == expected:
            cut += 1
            expected += 1
        rest = held[cut:]
        deadline = min(a.received for a in rest) + self.wait_s if rest else None
        if deadline is not None and now < deadline:
            released, self._held = held[:cut], rest
        else:
            released, self._held, deadline = held, [], None
        if released:
            self.next_seq = released[-1].seq + 1
        return out + released, deadline

    def reopen(self, seq: int) -> None:
        """The served frame ``seq`` was rejected for its content: its next copy, if it comes before any later frame
        is served, is served again (``offer`` says ``retry``); a later one is ``late`` as any other."""
        self._seen.pop(seq, None)
        self._reopened = seq

    def drain(self) -> list[Arrival]:
        """Everything not served yet (the vehicle is leaving this worker), in order."""
        out = self._ready + sorted(self._held, key=lambda a: a.seq)
        self._ready, self._held = [], []
        return out

    def _remember(self, seq: int, print_: bytes) -> None:
        self._seen[seq] = print_
        self._seen.move_to_end(seq)
        while len(self._seen) > self.window:
            self._seen.popitem(last=False)
