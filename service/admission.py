"""Admission control (docs/SERVE.md, "Load and memory"): what keeps memory flat and every answer
within a bound under any offered load.

- **The door** (`Door`, in the event loop): at most `slots + queue` frame requests (/v1/frame and
  /predict) and `collab_concurrency` peer requests are admitted at once, counted before their body
  is read. One more is answered 503 with Retry-After at once.
- **The slots** (`Slots`, in the worker threads): the graphs run for at most `slots` requests at
  a time; the others wait in arrival order for at most `queue_wait_s`, then get 503. A waiting
  /v1/frame is superseded by a newer one (latest frame wins): the older gets 503 at once.

So at most `slots + queue` uploads are held in memory, and onnxruntime's arena never grows past
`slots` concurrent runs of each graph.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass


class Overloaded(RuntimeError):
    """No room now: answered 503 with Retry-After."""

    def __init__(self, kind: str, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.kind, self.reason = kind, reason


class Door:
    """Counts the requests of each kind inside the daemon (event-loop thread only)."""

    def __init__(self, limits: dict[str, int]) -> None:
        self.limits = limits
        self.inside = {kind: 0 for kind in limits}

    @contextmanager
    def enter(self, kind: str):
        if self.inside[kind] >= self.limits[kind]:
            raise Overloaded(kind, "full", f"{self.inside[kind]} {kind} requests in progress, the most this daemon "
                                           "takes; try again")
        self.inside[kind] += 1
        try:
            yield
        finally:
            self.inside[kind] -= 1


@dataclass(eq=False)
class _Ticket:
    kind: str
    superseded: bool = False


class Slots:
    """`slots` places to run the graphs; waiters are served in arrival order (thread-safe)."""

    def __init__(self, slots: int, wait_s: float) -> None:
        self.free, self.wait_s = slots, wait_s
        self._waiting: deque[_Ticket] = deque()
        self._cond = threading.Condition()

    @contextmanager
    def hold(self, kind: str, latest_wins: bool = False):
        """A slot for the block; Overloaded after `wait_s`, or at once when a newer request of the
        same kind with `latest_wins` supersedes this one while it waits."""
        ticket = _Ticket(kind)
        deadline = time.monotonic() + self.wait_s
        with self._cond:
            if latest_wins:
                for t in self._waiting:
                    if t.kind == kind:
                        t.superseded = True
                self._cond.notify_all()
            self._waiting.append(ticket)
            try:
                while not (self.free > 0 and self._first() is ticket):
                    if ticket.superseded:
                        raise Overloaded(kind, "superseded", f"superseded by a newer {kind} while waiting for a slot")
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise Overloaded(kind, "waited", f"no inference slot within {self.wait_s} s; try again")
                    self._cond.wait(left)
                self.free -= 1
            finally:
                self._waiting.remove(ticket)
                self._cond.notify_all()
        try:
            yield
        finally:
            with self._cond:
                self.free += 1
                self._cond.notify_all()

    def _first(self) -> _Ticket | None:
        return next((t for t in self._waiting if not t.superseded), None)
