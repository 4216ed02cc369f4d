"""Asking every peer at once, with one deadline: each request runs in its own thread (urllib, no
extra dependency); whatever has not answered when the deadline passes is reported as timed out
and its late answer is dropped."""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import hmac
import time
import urllib.error
import urllib.request
from dataclasses import dataclass

REQUEST_TYPE = "application/x-mcop-request"
BLOB_TYPE = "application/x-mcop-bev"
HMAC_HEADER = "X-MCOP-HMAC"
MAX_BLOB_BYTES = 16 * 1024 * 1024


@dataclass(frozen=True)
class PeerAnswer:
    peer: str
    status: str  # ok | no_frame | timeout | error
    blob: bytes = b""
    ms: float = 0.0
    detail: str = ""


def sign(key: str | None, body: bytes) -> dict[str, str]:
    return {HMAC_HEADER: hmac.new(key.encode(), body, hashlib.sha256).hexdigest()} if key else {}


def verify(key: str | None, body: bytes, signature: str | None) -> bool:
    if not key:
        return True
    return signature is not None and hmac.compare_digest(sign(key, body)[HMAC_HEADER], signature)


def _ask(pool_start: float, peer: str, body: bytes, key: str | None, timeout: float) -> PeerAnswer:
    req = urllib.request.Request(peer.rstrip("/") + "/v1/collab/request", data=body, method="POST",
                                 headers={"Content-Type": REQUEST_TYPE, **sign(key, body)})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            data = r.read(MAX_BLOB_BYTES + 1)
            ms = (time.perf_counter() - pool_start) * 1e3
            if r.status == 204:
                return PeerAnswer(peer, "no_frame", ms=ms, detail="no frame within the time tolerance")
            if len(data) > MAX_BLOB_BYTES:
                return PeerAnswer(peer, "error", ms=ms, detail="blob too large")
            if not verify(key, data, r.headers.get(HMAC_HEADER)):
                return PeerAnswer(peer, "error", ms=ms, detail="answer has no valid swarm-key HMAC")
            return PeerAnswer(peer, "ok", data, ms)
    except urllib.error.HTTPError as e:
        detail = e.read(2000).decode(errors="replace")
        return PeerAnswer(peer, "error", ms=(time.perf_counter() - pool_start) * 1e3, detail=f"{e.code}: {detail}")
    except (urllib.error.URLError, OSError) as e:  # TimeoutError is an OSError; urllib wraps a connect timeout
        reason = getattr(e, "reason", e)
        status = "timeout" if isinstance(reason, TimeoutError) else "error"
        return PeerAnswer(peer, status, ms=(time.perf_counter() - pool_start) * 1e3, detail=str(reason))


class PeerClient:
    def __init__(self, peers: tuple[str, ...], key: str | None) -> None:
        self.peers, self.key = peers, key
        self.pool = cf.ThreadPoolExecutor(max_workers=max(1, 2 * len(peers)), thread_name_prefix="peer")

    def ask_all(self, body: bytes, deadline_s: float) -> list[PeerAnswer]:
        start = time.perf_counter()
        futures = {self.pool.submit(_ask, start, p, body, self.key, deadline_s): p for p in self.peers}
        done, _ = cf.wait(futures, timeout=deadline_s)
        answers = []
        for f, peer in futures.items():
            if f in done:
                answers.append(f.result())
            else:
                answers.append(PeerAnswer(peer, "timeout", ms=deadline_s * 1e3, detail="no answer before the deadline"))
        return answers

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
