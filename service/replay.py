"""The nonces of the peer requests answered recently: a repeated nonce within the window is a
replayed request (docs/SERVE.md, "Threat model"). Older requests are refused by their time, so
the window bounds what must be remembered."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict

MAX_NONCES = 65_536  # at 100 requests/s, 10 minutes' worth


class ReplayGuard:
    def __init__(self, window_s: float, max_nonces: int = MAX_NONCES) -> None:
        self.window_s, self.max_nonces = window_s, max_nonces
        self._seen: OrderedDict[str, float] = OrderedDict()  # nonce → when first seen, oldest first
        self._lock = threading.Lock()

    def first_time(self, nonce: str, now: float | None = None) -> bool:
        """True the first time `nonce` is seen within the window (and remembers it)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            while self._seen and (now - next(iter(self._seen.values())) > self.window_s
                                  or len(self._seen) >= self.max_nonces):
                self._seen.popitem(last=False)
            if nonce in self._seen:
                return False
            self._seen[nonce] = now
            return True
