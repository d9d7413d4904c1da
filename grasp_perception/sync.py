"""
Approximate-time pairing of colour and depth images: one rule for the node and ``process``.

``message_filters`` is not on PyPI, so both pair here: the node on live streams
(``grasp_perception.ros.node``) and ``grasp-perception process`` on bags
(:mod:`grasp_perception.bag`), which feeds the messages in bag order, as a replayed
bag reaches the node, so both pair the same images. Thread-safe, bounded state.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import threading
import time
from typing import Any, Callable

#: ``on_drop(stream, stamp_ns, item)`` of a message discarded without a partner.
DropHook = Callable[[str, int, Any], None]


@dataclass
class SyncStats:
    """Counters of an :class:`ApproximateTimeSync`."""

    pairs: int = 0
    #: Messages discarded without a partner (queue overflow, expiry, older than a pair).
    dropped: int = 0
    #: Times the stamps jumped backwards (bag loop, sim reset) and the queues were reset.
    resets: int = 0


class ApproximateTimeSync:
    """
    Pair colour and depth messages whose stamps differ by at most ``slop_ns``.

    Each arriving message is matched against the other stream's queue; the closest
    partner within the slop forms a pair at once, and everything queued at or before
    the pair is discarded (a later message cannot pair with an older one). Unmatched
    messages wait in bounded queues of ``queue_size``.

    Parameters
    ----------
    slop_ns : int
        Largest stamp difference of a pair (nanoseconds, >= 0).
    queue_size : int
        Unpaired messages kept per stream (>= 1).
    max_wait_s : float or None
        Live streams: an unpaired message older than this (by arrival, not stamp) is
        dropped, so that it does not hold an image's memory for ever. None for bags,
        whose pairs must not depend on how fast they are read.
    on_drop : callable, optional
        ``on_drop(stream, stamp_ns, item)`` for each message discarded unpaired (called
        under the lock: it must not call back into the synchroniser).

    """

    STREAMS = ('color', 'depth')

    def __init__(self, *, slop_ns: int, queue_size: int = 10, max_wait_s: float | None = 2.0,
                 on_drop: DropHook | None = None) -> None:
        """Start with empty queues."""
        if max_wait_s is not None and not max_wait_s > 0:
            raise ValueError(f'max_wait_s={max_wait_s} must be > 0 (or None)')
        self._max_wait_ns = None if max_wait_s is None else int(max_wait_s * 1e9)
        self._on_drop = on_drop
        self._lock = threading.Lock()
        self.stats = SyncStats()
        # Per stream, (stamp_ns, item, arrival monotonic ns) in arrival order.
        self._queues: dict[str, deque] = {name: deque() for name in self.STREAMS}
        self._last_pair_ns: int | None = None
        self.configure(slop_ns=slop_ns, queue_size=queue_size)

    def configure(self, *, slop_ns: int, queue_size: int) -> None:
        """Change the slop and queue size (queues are kept, trimmed to the new size)."""
        if slop_ns < 0:
            raise ValueError(f'slop_ns={slop_ns} must be >= 0')
        if queue_size < 1:
            raise ValueError(f'queue_size={queue_size} must be >= 1')
        with self._lock:
            self.slop_ns = int(slop_ns)
            self.queue_size = int(queue_size)
            for name in self.STREAMS:
                self._trim(name, self.queue_size)

    def _discard(self, stream: str, entries: list) -> None:
        for stamp, item, _ in entries:
            self.stats.dropped += 1
            if self._on_drop is not None:
                self._on_drop(stream, stamp, item)

    def _trim(self, stream: str, size: int) -> None:
        """Drop the oldest messages of ``stream`` until ``size`` are left."""
        queue = self._queues[stream]
        while len(queue) > size:
            self._discard(stream, [queue.popleft()])

    def _drop_up_to(self, stream: str, stamp_ns: int) -> None:
        """Drop the messages of ``stream`` stamped at or before ``stamp_ns``."""
        queue = self._queues[stream]
        old = [e for e in queue if e[0] <= stamp_ns]
        if old:
            keep = [e for e in queue if e[0] > stamp_ns]
            queue.clear()
            queue.extend(keep)
            self._discard(stream, old)

    def drain(self) -> None:
        """Drop every queued message (the input has ended)."""
        with self._lock:
            for name in self.STREAMS:
                self._trim(name, 0)

    def add(self, stream: str, stamp_ns: int, item: Any) -> tuple[int, Any, Any] | None:
        """
        Add one message; return ``(stamp_ns, color_item, depth_item)`` when it pairs.

        The pair's stamp is the colour message's stamp.
        """
        if stream not in self.STREAMS:
            raise ValueError(f'stream must be one of {self.STREAMS}, got {stream!r}')
        other = 'depth' if stream == 'color' else 'color'
        stamp_ns = int(stamp_ns)
        with self._lock:
            if self._last_pair_ns is not None and stamp_ns < self._last_pair_ns - self.slop_ns:
                # Time went backwards (looped bag): start afresh rather than drop forever.
                self.stats.resets += 1
                for name in self.STREAMS:
                    self._trim(name, 0)
                self._last_pair_ns = None
            now = time.monotonic_ns()
            if self._max_wait_ns is not None:
                for name, queue in self._queues.items():
                    while queue and now - queue[0][2] > self._max_wait_ns:
                        self._discard(name, [queue.popleft()])
            queue = self._queues[other]
            best = None
            for index, (stamp, _, _) in enumerate(queue):
                diff = abs(stamp - stamp_ns)
                if diff <= self.slop_ns and (best is None or diff < best[1]):
                    best = (index, diff)
            if best is None:
                # Stamps only grow per stream: what the other stream queued more than the
                # slop before this message can pair with nothing any more. Dropping it
                # now keeps the queues (whole images) from sitting full for ever.
                self._drop_up_to(other, stamp_ns - self.slop_ns - 1)
                self._trim(stream, self.queue_size - 1)
                self._queues[stream].append((stamp_ns, item, now))
                return None
            partner_stamp, partner, _ = queue[best[0]]
            del queue[best[0]]
            # Discard what can no longer pair: everything as old as the pair, in both.
            newest = max(stamp_ns, partner_stamp)
            for name in self.STREAMS:
                self._drop_up_to(name, newest)
            self.stats.pairs += 1
            self._last_pair_ns = newest
            if stream == 'color':
                return stamp_ns, item, partner
            return partner_stamp, partner, item
