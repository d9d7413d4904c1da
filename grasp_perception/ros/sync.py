"""
Hand-over of frames in the node: a newest-frame slot and single-flight shared results.

Both are thread-safe and keep bounded state, so a slow consumer drops (and counts)
old frames instead of queueing them. Colour and depth are paired before, by
:class:`grasp_perception.sync.ApproximateTimeSync` (shared with ``process``).
"""
from __future__ import annotations

import threading
from typing import Any, Generic, TypeVar

T = TypeVar('T')
R = TypeVar('R')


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

    def newest(self) -> T | None:
        """Return the newest item, taken or not (None before the first)."""
        with self._cond:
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
    Results of frames keyed by arrival order, each computed once (single flight).

    A consumer calls :meth:`begin` before computing frame ``key``: True means it must
    compute and then :meth:`finish`; False means the frame (or a newer one) is done or
    being computed by someone else. :meth:`running` names the frames in progress and
    :meth:`wait` returns the result of a frame or a newer one. Only the newest result
    is kept, so the state stays bounded.
    """

    def __init__(self) -> None:
        """Start with no result."""
        self._cond = threading.Condition()
        self._running: dict[int, Any] = {}
        self._key: int | None = None
        self._result: R | None = None

    def begin(self, key: int, info: Any = None) -> bool:
        """Claim frame ``key`` (``info``: what :meth:`running` reports of it)."""
        with self._cond:
            if key in self._running or (self._key is not None and self._key >= key):
                return False
            self._running[key] = info
            return True

    def finish(self, key: int, result: R) -> None:
        """Publish the result of a claimed frame and wake the waiters."""
        with self._cond:
            self._running.pop(key, None)
            if self._key is None or key >= self._key:
                self._key, self._result = key, result
            self._cond.notify_all()

    def latest(self) -> tuple[int | None, R | None]:
        """``(key, result)`` of the newest finished frame, or ``(None, None)``."""
        with self._cond:
            return self._key, self._result

    def running(self) -> dict[int, Any]:
        """Return ``{key: info}`` of the frames being computed now."""
        with self._cond:
            return dict(self._running)

    def wait(self, key: int, timeout: float | None) -> R | None:
        """Wait for the result of frame ``key`` or a newer one; None on timeout."""
        with self._cond:
            if self._cond.wait_for(lambda: self._key is not None and self._key >= key,
                                   timeout):
                return self._result
            return None
