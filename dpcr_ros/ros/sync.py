"""Pairing of the node's inputs by header stamp: exact, or within a slop; bounded queues; every drop counted.

Pure Python (stamps are integer nanoseconds), so it is unit-tested without ROS. message_filters' approximate-time
policy is the reference behaviour but is not installable from PyPI, so this is our own, simpler rule:

* The first stream (the *pivot*, the source cloud) decides: a set is emitted when every other stream holds a message
  whose stamp is within ``slop_ns`` of a queued pivot stamp (the nearest one is taken).
* A *latched* stream (a map cloud that changes rarely) is not queued: its last message is reused for every set.
* Per stream, stamps are assumed to increase (one publisher per topic). A message that can no longer pair is dropped
  at once, with a reason, instead of waiting for its queue to overflow: a pivot is dead when some other stream has
  already moved past ``pivot + slop`` without a partner in range; a non-pivot message is dead when the pivot stream
  has moved past it the same way. A stamp that goes backwards (a bag restarted, sim time reset) clears all queues.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

# Reasons a message is dropped (keys of StampSynchronizer.drops).
DROP_OVERFLOW = "queue_overflow"
DROP_NO_PARTNER = "no_partner_within_slop"
DROP_TIME_JUMP = "time_jumped_back"
DROP_NO_LATCHED = "no_latched_message_yet"


@dataclass(frozen=True)
class Match:
    """One synchronised set: the message of every stream, their stamps (ns) and the spread of the queued ones."""

    stamp_ns: int  # the pivot's stamp: the stamp of the set
    items: dict[str, Any]
    stamps_ns: dict[str, int]
    skew_ns: int  # max - min stamp over the non-latched streams


@dataclass(frozen=True)
class Drop:
    """A message that will never be part of a set, and why."""

    stream: str
    stamp_ns: int
    reason: str
    item: Any = field(default=None, repr=False)


class StampSynchronizer:
    """Pairs messages of ``streams`` (the first is the pivot) by stamp; see the module docstring for the rule.

    ``slop_ns`` 0 means exact stamps; ``queue_size`` bounds each stream's queue (oldest dropped first);
    ``latched`` names a stream whose last message is reused for every set (or None).
    """

    def __init__(self, streams: tuple[str, ...] | list[str], slop_ns: int = 0, queue_size: int = 10,
                 latched: str | None = None) -> None:
        streams = tuple(streams)
        if len(streams) < 1 or len(set(streams)) != len(streams):
            raise ValueError(f"streams must be distinct names, got {streams}")
        if latched is not None and latched not in streams[1:]:
            raise ValueError(f"latched stream {latched!r} must be one of the non-pivot streams {streams[1:]}")
        if slop_ns < 0:
            raise ValueError(f"slop must be >= 0 ns, got {slop_ns}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.streams = streams
        self.pivot = streams[0]
        self.latched = latched
        self.slop_ns = int(slop_ns)
        self.queue_size = int(queue_size)
        self._queues: dict[str, deque[tuple[int, Any]]] = {s: deque() for s in streams if s != latched}
        self._latest_ns: dict[str, int | None] = {s: None for s in streams}
        self._latched_item: tuple[int, Any] | None = None
        self.drops: Counter[str] = Counter()
        self.drops_by_stream: Counter[str] = Counter()
        self.matches = 0

    def add(self, stream: str, stamp_ns: int, item: Any) -> tuple[list[Match], list[Drop]]:
        """Offer one message; return the sets completed by it and the messages dropped because of it."""
        if stream not in self.streams:
            raise ValueError(f"unknown stream {stream!r}; streams are {self.streams}")
        stamp_ns = int(stamp_ns)
        drops: list[Drop] = []
        latest = self._latest_ns[stream]
        if latest is not None and stamp_ns < latest:
            drops.extend(self._clear(DROP_TIME_JUMP))
        self._latest_ns[stream] = stamp_ns
        if stream == self.latched:
            self._latched_item = (stamp_ns, item)
        else:
            queue = self._queues[stream]
            queue.append((stamp_ns, item))
            while len(queue) > self.queue_size:
                old_stamp, old_item = queue.popleft()
                # Name the real cause when the set cannot complete because the latched message never came.
                reason = DROP_NO_LATCHED if self.latched is not None and self._latched_item is None else DROP_OVERFLOW
                drops.append(self._drop(stream, old_stamp, reason, old_item))
        matches = self._match()
        drops.extend(self._expire())
        return matches, drops

    def pending(self) -> dict[str, int]:
        """Number of queued messages per non-latched stream."""
        return {s: len(q) for s, q in self._queues.items()}

    def reset(self) -> list[Drop]:
        """Forget everything queued (the latched message too)."""
        drops = self._clear(DROP_TIME_JUMP)
        self._latched_item = None
        return drops

    # -- internals ---------------------------------------------------------------------------------------------

    def _drop(self, stream: str, stamp_ns: int, reason: str, item: Any) -> Drop:
        self.drops[reason] += 1
        self.drops_by_stream[stream] += 1
        return Drop(stream, stamp_ns, reason, item)

    def _clear(self, reason: str) -> list[Drop]:
        drops = []
        for stream, queue in self._queues.items():
            while queue:
                stamp, item = queue.popleft()
                drops.append(self._drop(stream, stamp, reason, item))
        self._latest_ns = {s: None for s in self.streams}
        if self._latched_item is not None:
            self._latest_ns[self.latched] = self._latched_item[0]
        return drops

    def _nearest(self, stream: str, stamp_ns: int) -> int | None:
        """Index of the queued message of ``stream`` nearest to ``stamp_ns`` within the slop, or None."""
        best, best_gap = None, None
        for index, (stamp, _) in enumerate(self._queues[stream]):
            gap = abs(stamp - stamp_ns)
            if gap <= self.slop_ns and (best_gap is None or gap < best_gap):
                best, best_gap = index, gap
        return best

    def _match(self) -> list[Match]:
        matches = []
        others = [s for s in self._queues if s != self.pivot]
        if self.latched is not None and self._latched_item is None:
            return matches
        progress = True
        while progress:
            progress = False
            for pivot_index, (pivot_stamp, pivot_item) in enumerate(self._queues[self.pivot]):
                found = {s: self._nearest(s, pivot_stamp) for s in others}
                if any(index is None for index in found.values()):
                    continue
                items = {self.pivot: pivot_item}
                stamps = {self.pivot: pivot_stamp}
                del self._queues[self.pivot][pivot_index]
                for stream, index in found.items():
                    stamps[stream], items[stream] = self._queues[stream][index]
                    del self._queues[stream][index]
                skew = max(stamps.values()) - min(stamps.values())
                if self.latched is not None:
                    stamps[self.latched], items[self.latched] = self._latched_item
                matches.append(Match(pivot_stamp, items, stamps, skew))
                self.matches += 1
                progress = True
                break
        return matches

    def _expire(self) -> list[Drop]:
        """Drop messages that cannot pair any more, given per-stream increasing stamps."""
        drops: list[Drop] = []
        others = [s for s in self._queues if s != self.pivot]
        pivot_queue = self._queues[self.pivot]
        keep: deque[tuple[int, Any]] = deque()
        for pivot_stamp, pivot_item in pivot_queue:
            dead = any(self._latest_ns[s] is not None and self._latest_ns[s] > pivot_stamp + self.slop_ns
                       and self._nearest(s, pivot_stamp) is None for s in others)
            if dead:
                drops.append(self._drop(self.pivot, pivot_stamp, DROP_NO_PARTNER, pivot_item))
            else:
                keep.append((pivot_stamp, pivot_item))
        self._queues[self.pivot] = pivot_queue = keep
        latest_pivot = self._latest_ns[self.pivot]
        if latest_pivot is None:
            return drops
        for stream in others:
            keep = deque()
            for stamp, item in self._queues[stream]:
                dead = latest_pivot > stamp + self.slop_ns and not any(
                    abs(p - stamp) <= self.slop_ns for p, _ in pivot_queue)
                if dead:
                    drops.append(self._drop(stream, stamp, DROP_NO_PARTNER, item))
                else:
                    keep.append((stamp, item))
            self._queues[stream] = keep
        return drops
