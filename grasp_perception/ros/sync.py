"""
ROS-free frame synchronisation: approximate-time pairing and a newest-frame slot.

``message_filters`` is not on PyPI, so the node pairs colour and depth here. Both
classes are thread-safe and keep bounded state, so a slow consumer drops (and
counts) old frames instead of queueing them.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import threading
import time
from typing import Any, Generic, TypeVar

T = TypeVar('T')
R = TypeVar('R')


@dataclass
class SyncStats:
    """Counters of an :class:`ApproximateTimeSync`."""

    pairs: int = 0
    #: Messages discarded without a partner (queue overflow or older than a pair).
    dropped: int = 0
    #: Times the stamps jumped backwards (bag loop, sim reset) and the queues were reset.
    resets: int = 0


class ApproximateTimeSync:
    """
    Pair colour and depth messages whose stamps differ by at most ``slop_ns``.

    Each arriving message is matched against the other stream's queue; the closest
    partner within the slop forms a pair, and everything queued at or before the
    pair is discarded (a later message cannot pair with an older one). Unmatched
    messages wait in bounded queues of ``queue_size``.

    Parameters
    ----------
    slop_ns : int
        Largest stamp difference of a pair (nanoseconds, >= 0).
    queue_size : int
        Unpaired messages kept per stream (>= 1).
    max_wait_s : float
        An unpaired message older than this (by arrival, not stamp) is dropped: its
        partner is lost, and it should not hold an image's memory for ever.

    """

    STREAMS = ('color', 'depth')

    def __init__(self, *, slop_ns: int, queue_size: int = 10, max_wait_s: float = 2.0) -> None:
        """Start with empty queues."""
        if not max_wait_s > 0:
            raise ValueError(f'max_wait_s={max_wait_s} must be > 0')
        self._max_wait_ns = int(max_wait_s * 1e9)
        self._lock = threading.Lock()
        self.stats = SyncStats()
        self._queues: dict[str, deque] = {}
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
                old = self._queues.get(name, ())
                self._queues[name] = deque(old, maxlen=self.queue_size)
                self.stats.dropped += max(0, len(old) - self.queue_size)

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
                self.stats.dropped += sum(len(q) for q in self._queues.values())
                for q in self._queues.values():
                    q.clear()
                self._last_pair_ns = None
            now = time.monotonic_ns()
            for q in self._queues.values():
                while q and now - q[0][2] > self._max_wait_ns:
                    q.popleft()
                    self.stats.dropped += 1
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
                keep = [e for e in queue if e[0] >= stamp_ns - self.slop_ns]
                self.stats.dropped += len(queue) - len(keep)
                queue.clear()
                queue.extend(keep)
                mine = self._queues[stream]
                if len(mine) == mine.maxlen:
                    self.stats.dropped += 1
                mine.append((stamp_ns, item, now))
                return None
            partner_stamp, partner, _ = queue[best[0]]
            # Discard what can no longer pair: the partner and everything older in both.
            newest = max(stamp_ns, partner_stamp)
            for name in self.STREAMS:
                q = self._queues[name]
                keep = [e for e in q if e[0] > newest]
                self.stats.dropped += len(q) - len(keep) - (1 if name == other else 0)
                q.clear()
                q.extend(keep)
            self.stats.pairs += 1
            self._last_pair_ns = newest
            if stream == 'color':
                return stamp_ns, item, partner
            return partner_stamp, partner, item


class LatestSlot(Generic[T]):
    """
    Holds the newest item for a consumer thread; older unconsumed items are dropped.

    ``put`` never blocks (it is called from subscription callbacks); ``take`` waits
    for an item that has not been taken yet. ``newest`` always returns the last item
    put, taken or not (for on-demand requests).
    """

    def __init__(self) -> None:
        """Start empty."""
        self._cond = threading.Condition()
        self._item: T | None = None
        self._fresh = False
        self._closed = False
        #: Items replaced before the consumer took them.
        self.dropped = 0
        #: Items put in total.
        self.received = 0

    def put(self, item: T) -> None:
        """Store ``item`` as the newest, dropping an untaken older one."""
        with self._cond:
            if self._fresh:
                self.dropped += 1
            self._item, self._fresh = item, True
            self.received += 1
            self._cond.notify_all()

    def take(self, timeout: float | None = None) -> T | None:
        """Wait up to ``timeout`` s for an untaken item; None on timeout or when closed."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._fresh or self._closed, timeout):
                return None
            if self._closed:
                return None
            self._fresh = False
            return self._item

    def newest(self, timeout: float | None = 0.0) -> T | None:
        """Return the newest item, taken or not, waiting up to ``timeout`` s for a first."""
        with self._cond:
            self._cond.wait_for(lambda: self._item is not None or self._closed, timeout)
            return self._item

    def claim(self, item: T) -> bool:
        """Mark ``item`` taken if it is the untaken newest; True if this call took it."""
        with self._cond:
            if self._fresh and self._item is item:
                self._fresh = False
                return True
            return False

    def close(self) -> None:
        """Wake every waiter; later ``take`` calls return None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class SharedResults(Generic[R]):
    """
    Results of frames keyed by stamp, computed once however many ask (single flight).

    A consumer calls :meth:`begin` before computing frame ``key``: True means it must
    compute and then :meth:`finish`; False means the frame (or a newer one) is done or
    being computed by someone else, whose result :meth:`wait` returns. Only the newest
    result is kept, so the state stays bounded.
    """

    def __init__(self) -> None:
        """Start with no result."""
        self._cond = threading.Condition()
        self._running: set[int] = set()
        self._key: int | None = None
        self._result: R | None = None

    def begin(self, key: int) -> bool:
        """Claim frame ``key``; False when it or a newer frame is done or in progress."""
        with self._cond:
            if key in self._running or (self._key is not None and self._key >= key):
                return False
            self._running.add(key)
            return True

    def finish(self, key: int, result: R) -> None:
        """Publish the result of a claimed frame and wake the waiters."""
        with self._cond:
            self._running.discard(key)
            if self._key is None or key >= self._key:
                self._key, self._result = key, result
            self._cond.notify_all()

    def latest(self) -> tuple[int | None, R | None]:
        """``(key, result)`` of the newest finished frame, or ``(None, None)``."""
        with self._cond:
            return self._key, self._result

    def wait(self, key: int, timeout: float | None) -> R | None:
        """
        Wait for the result of frame ``key`` or a newer one; None on timeout.

        Also None when nobody is computing ``key`` and no result as new exists.
        """
        def ready() -> bool:
            return (self._key is not None and self._key >= key) or key not in self._running

        with self._cond:
            self._cond.wait_for(ready, timeout)
            if self._key is not None and self._key >= key:
                return self._result
            return None
