"""Delivery of a session's telemetry samples and events: synchronous callbacks and bounded async queues.

Callbacks run inside the read handler (a control law answers a sample at once); their exceptions
are logged and swallowed. Each kind also has one async consumer at a time whose bounded queue
drops the oldest item when it falls behind.
"""

from __future__ import annotations

import asyncio
import logging
from typing import AsyncIterator, Callable, Generic, TypeVar

__all__ = ["Fanout", "put_dropping_oldest"]

_LOG = logging.getLogger(__name__)
T = TypeVar("T")


class Fanout(Generic[T]):
    """Callbacks plus one async consumer for items of one kind.

    Parameters
    ----------
    name : str
        What the items are (for log lines).
    queue_len : int
        Capacity of the consumer's queue.
    always_queue : bool
        Queue items even while nobody iterates (events); otherwise only during an iteration
        (telemetry: a late consumer starts from fresh samples).
    """

    def __init__(self, name: str, queue_len: int, *, always_queue: bool) -> None:
        self.name = name
        self.queue_len = queue_len
        self.callbacks: list[Callable[[T], None]] = []
        self._queue: asyncio.Queue | None = asyncio.Queue(queue_len) if always_queue else None
        self._always = always_queue
        self._closed = False
        self.overflows = 0

    def publish(self, item: T) -> None:
        """Call every callback with ``item`` and queue it (dropping the oldest when full)."""
        for cb in self.callbacks:
            try:
                cb(item)
            except Exception:
                _LOG.exception("%s callback failed on %s", self.name, item)
        if self._queue is not None and not put_dropping_oldest(self._queue, item):
            self.overflows += 1

    def close(self) -> None:
        """End the current iteration (and refuse new ones)."""
        self._closed = True
        if self._queue is not None:
            put_dropping_oldest(self._queue, None)

    async def iterate(self) -> AsyncIterator[T]:
        """The items as an async iterator; a new call ends the previous one (non-queueing kind)."""
        if self._always:
            queue = self._queue
        else:
            if self._queue is not None:
                put_dropping_oldest(self._queue, None)
            if self._closed:
                return
            queue = self._queue = asyncio.Queue(self.queue_len)
        try:
            while True:
                item = await queue.get()
                if item is None:
                    return
                yield item
        finally:
            if not self._always and self._queue is queue:
                self._queue = None

    async def next(self, timeout_s: float) -> T | None:
        """The next queued item, or None after ``timeout_s`` (or when closed)."""
        if self._queue is None:
            return None
        try:
            return await asyncio.wait_for(self._queue.get(), timeout_s)
        except TimeoutError:
            return None


def put_dropping_oldest(queue: asyncio.Queue, item: object) -> bool:
    """Put without blocking; when full drop the oldest item. False if something was dropped."""
    try:
        queue.put_nowait(item)
        return True
    except asyncio.QueueFull:
        try:
            queue.get_nowait()
        except asyncio.QueueEmpty:
            pass
        queue.put_nowait(item)
        return False
