"""Asking every peer at once, with one deadline (docs/SERVE.md, "Threat model"). Each request runs
in its own thread over http.client (no extra dependency):

- one total deadline for all peers together: when it passes, the sockets of the peers that have not
  answered are shut down, so a peer trickling bytes frees its worker too;
- redirects are not followed, an answer must be 200 `application/x-mcop-bev` (or 204), and any
  malformed HTTP (a bad status line, too many headers, a broken chunked body) is that peer's error;
- every request carries a fresh nonce. With a swarm key, the request's HMAC covers the nonce and the
  body, and the answer's HMAC covers the nonce, the request's hash and the blob: an answer cannot
  be replayed for another request, nor a request replayed to a peer that remembers the nonce.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import hmac
import http.client
import os
import socket
import threading
import time
import urllib.parse
from dataclasses import dataclass

REQUEST_TYPE = "application/x-mcop-request"
BLOB_TYPE = "application/x-mcop-bev"
HMAC_HEADER = "X-MCOP-HMAC"
NONCE_HEADER = "X-MCOP-Nonce"
NONCE_BYTES = 16
MAX_BLOB_BYTES = 16 * 1024 * 1024


@dataclass(frozen=True)
class Peer:
    """A configured peer: its base URL and, when given as `ID=URL`, the UAV id its blobs must carry."""

    url: str
    uav_id: int | None = None

    @staticmethod
    def parse(text: str) -> Peer:
        head, sep, rest = text.partition("=")
        if sep and head.isdigit():
            return Peer(rest, int(head))
        return Peer(text)


@dataclass(frozen=True)
class PeerAnswer:
    peer: str
    status: str  # ok | no_frame | timeout | error
    blob: bytes = b""
    ms: float = 0.0
    detail: str = ""


# ---- signatures -------------------------------------------------------------------------------
def _mac(key: str, *parts: bytes) -> str:
    return hmac.new(key.encode(), b"".join(parts), hashlib.sha256).hexdigest()


def sign_request(key: str | None, nonce: str, body: bytes) -> dict[str, str]:
    return {HMAC_HEADER: _mac(key, b"MREQ", nonce.encode(), body)} if key else {}


def sign_answer(key: str | None, nonce: str, request: bytes, blob: bytes) -> dict[str, str]:
    if not key:
        return {}
    return {HMAC_HEADER: _mac(key, b"MBEV", nonce.encode(), hashlib.sha256(request).digest(), blob)}


def verify_request(key: str | None, nonce: str, body: bytes, signature: str | None) -> bool:
    return _matches(sign_request(key, nonce, body), signature)


def verify_answer(key: str | None, nonce: str, request: bytes, blob: bytes, signature: str | None) -> bool:
    return _matches(sign_answer(key, nonce, request, blob), signature)


def _matches(expected: dict[str, str], signature: str | None) -> bool:
    """True without a key (nothing expected), else when `signature` is the expected HMAC."""
    return not expected or (signature is not None and hmac.compare_digest(expected[HMAC_HEADER], signature))


def new_nonce() -> str:
    return os.urandom(NONCE_BYTES).hex()


# ---- one peer ---------------------------------------------------------------------------------
class _Call:
    """One request to one peer; `abort()` (from another thread) ends it at once."""

    def __init__(self, peer: Peer, body: bytes, key: str | None, deadline: float) -> None:
        self.peer, self.body, self.key, self.deadline = peer, body, key, deadline
        self.nonce = new_nonce()
        self.conn: http.client.HTTPConnection | None = None
        self.sock: socket.socket | None = None  # the connection's, kept: http.client drops it on Connection: close
        self.aborted = False
        self._lock = threading.Lock()

    def abort(self) -> None:
        with self._lock:
            self.aborted = True
            sock = self.sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)  # wakes a blocked recv in the worker
            except OSError:
                pass

    def _remaining(self) -> float:
        left = self.deadline - time.monotonic()
        if left <= 0 or self.aborted:
            raise TimeoutError("no answer before the deadline")
        return left

    def run(self, start: float) -> PeerAnswer:
        def answer(status: str, blob: bytes = b"", detail: str = "") -> PeerAnswer:
            return PeerAnswer(self.peer.url, status, blob, (time.perf_counter() - start) * 1e3, detail)

        try:
            return self._exchange(answer)
        except TimeoutError as e:
            return answer("timeout", detail=str(e) or "timed out")
        except (http.client.HTTPException, OSError, ValueError) as e:  # malformed HTTP, refused, reset
            if self.aborted:
                return answer("timeout", detail="no answer before the deadline")
            return answer("error", detail=f"{type(e).__name__}: {str(e)[:200]}")
        finally:
            if self.conn is not None:
                self.conn.close()

    def _exchange(self, answer) -> PeerAnswer:
        url = urllib.parse.urlsplit(self.peer.url)
        kind = http.client.HTTPSConnection if url.scheme == "https" else http.client.HTTPConnection
        with self._lock:
            if self.aborted:
                raise TimeoutError("no answer before the deadline")
            self.conn = kind(url.hostname, url.port, timeout=self._remaining())
        headers = {"Content-Type": REQUEST_TYPE, NONCE_HEADER: self.nonce,
                   **sign_request(self.key, self.nonce, self.body)}
        self.conn.connect()
        with self._lock:
            self.sock = self.conn.sock
        if self.aborted:
            raise TimeoutError("no answer before the deadline")
        self.conn.request("POST", url.path.rstrip("/") + "/v1/collab/request", body=self.body, headers=headers)
        self.sock.settimeout(self._remaining())
        r = self.conn.getresponse()
        if r.status == 204:
            return answer("no_frame", detail="no frame within the time tolerance")
        data = self._read(r)
        if 300 <= r.status < 400:
            return answer("error", detail=f"{r.status}: redirects are not followed")
        if r.status != 200:
            return answer("error", detail=f"{r.status}: {data[:2000].decode(errors='replace')}")
        if r.getheader("Content-Type", "").split(";")[0].strip() != BLOB_TYPE:
            return answer("error", detail=f"answer is {r.getheader('Content-Type')!r}, not {BLOB_TYPE}")
        if not verify_answer(self.key, self.nonce, self.body, data, r.getheader(HMAC_HEADER)):
            return answer("error", detail="answer has no valid swarm-key HMAC for this request")
        return answer("ok", data)

    def _read(self, r: http.client.HTTPResponse) -> bytes:
        """The body, at most MAX_BLOB_BYTES, within the deadline however slowly it comes."""
        chunks, size = [], 0
        while True:
            self.sock.settimeout(self._remaining())
            chunk = r.read1(65536)
            if not chunk:
                return b"".join(chunks)
            size += len(chunk)
            if size > MAX_BLOB_BYTES:
                raise ValueError(f"answer exceeds {MAX_BLOB_BYTES:,} bytes")
            chunks.append(chunk)


class PeerClient:
    def __init__(self, peers: tuple[str, ...], key: str | None) -> None:
        self.peers = tuple(Peer.parse(p) for p in peers)
        self.key = key
        self.pool = cf.ThreadPoolExecutor(max_workers=max(1, 2 * len(peers)), thread_name_prefix="peer")

    def ask_all(self, body: bytes, deadline_s: float) -> list[PeerAnswer]:
        """Every peer's answer to `body`, in the configured order, all within `deadline_s`."""
        start, deadline = time.perf_counter(), time.monotonic() + deadline_s
        calls = [_Call(p, body, self.key, deadline) for p in self.peers]
        futures = [self.pool.submit(c.run, start) for c in calls]
        done, _ = cf.wait(futures, timeout=deadline_s)
        answers = []
        for call, f in zip(calls, futures):
            if f in done and f.exception() is None:
                answers.append(f.result())
                continue
            call.abort()
            detail = "no answer before the deadline" if f not in done else repr(f.exception())[:200]
            answers.append(PeerAnswer(call.peer.url, "timeout" if f not in done else "error", ms=deadline_s * 1e3,
                                      detail=detail))
        return answers

    def expected_sender(self, url: str) -> int | None:
        return next((p.uav_id for p in self.peers if p.url == url), None)

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
