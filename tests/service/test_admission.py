"""Admission control: the door, the slots with their bounded wait and latest-frame-wins, the replay
guard; then a real daemon under a burst: every request answered (200 or 503 with Retry-After)
within 2 s, memory flat, and normal service right after."""

from __future__ import annotations

import concurrent.futures as cf
import json
import threading
import time
from pathlib import Path

import pytest

from mcop_edge.service.admission import Door, Overloaded, Slots
from mcop_edge.service.demo import get, post_form, uav_frame
from mcop_edge.service.replay import ReplayGuard

from .test_daemon import free_port, start_daemon, stop


def test_the_door_lets_in_its_limit_and_refuses_one_more():
    door = Door({"frame": 2, "collab": 1})
    with door.enter("frame"), door.enter("frame"):
        with pytest.raises(Overloaded) as e:
            with door.enter("frame"):
                pass
        assert e.value.reason == "full"
        with door.enter("collab"):  # another kind has its own count
            pass
    with door.enter("frame"):  # room again once they left
        pass


def _hold_in_thread(slots: Slots, kind: str, latest_wins: bool, results: list, hold_s: float = 0.0):
    def run():
        try:
            with slots.hold(kind, latest_wins):
                results.append((kind, "ran", time.monotonic()))
                time.sleep(hold_s)
        except Overloaded as e:
            results.append((kind, e.reason, time.monotonic()))

    t = threading.Thread(target=run)
    t.start()
    return t


def test_slots_serve_in_order_and_a_waiter_gives_up_after_its_wait():
    slots = Slots(1, wait_s=0.3)
    results: list = []
    holder = _hold_in_thread(slots, "predict", False, results, hold_s=0.5)
    time.sleep(0.05)
    t0 = time.monotonic()
    late = _hold_in_thread(slots, "predict", False, results)
    late.join()
    holder.join()
    assert results[0][:2] == ("predict", "ran") and results[1][:2] == ("predict", "waited")
    assert 0.25 < results[1][2] - t0 < 0.45


def test_a_newer_frame_supersedes_a_waiting_one():
    slots = Slots(1, wait_s=2.0)
    results: list = []
    holder = _hold_in_thread(slots, "predict", False, results, hold_s=0.4)
    time.sleep(0.05)
    older = _hold_in_thread(slots, "frame", True, results)
    time.sleep(0.05)
    newer = _hold_in_thread(slots, "frame", True, results)
    for t in (older, newer, holder):
        t.join()
    outcome = [r[1] for r in results]
    assert outcome == ["ran", "superseded", "ran"]  # the older frame left at once; the newer one ran
    assert results[1][2] - results[0][2] < 0.2


def test_the_replay_guard_remembers_nonces_for_its_window():
    guard = ReplayGuard(window_s=10.0, max_nonces=3)
    assert guard.first_time("a", now=0.0) and not guard.first_time("a", now=5.0)
    assert guard.first_time("a", now=20.0)  # forgotten after the window
    for n in "bcd":
        assert guard.first_time(n, now=21.0)
    assert guard.first_time("a", now=21.0)  # the oldest made room at the bound


def test_a_burst_is_answered_within_2_s_with_memory_flat(val_bench, tmp_path):
    """16 concurrent /predict on a daemon with 1 slot and a queue of 2: each gets 200 or 503 with
    Retry-After within 2 s, resident memory stays within 1.2× of the warmed-up idle figure, and
    the next request is served normally."""
    u = uav_frame(Path(val_bench["out"]), "scene_0008", 0, 0)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    p = start_daemon(tmp_path, 1, port, u.cameras, slots=1, queue=2, queue_wait_s=1.0)
    fields = {"pose": u.pose_json, "collaborate": "false"}
    try:
        for _ in range(3):  # warm up: the arena and the decoders
            assert post_form(url + "/predict", fields, [("images", u.images[0])])[0] == 200
        idle = _rss(url)

        def one(_):
            t0 = time.perf_counter()
            status, headers, _ = post_form(url + "/predict", fields, [("images", u.images[0])], timeout=10)
            return status, {k.lower(): v for k, v in headers.items()}, time.perf_counter() - t0

        peak, answers = idle, []
        with cf.ThreadPoolExecutor(16) as pool:
            for _ in range(3):  # three bursts
                futures = [pool.submit(one, i) for i in range(16)]
                while not all(f.done() for f in futures):
                    peak = max(peak, _rss(url))
                    time.sleep(0.05)
                answers += [f.result() for f in futures]
        statuses = [a[0] for a in answers]
        assert set(statuses) <= {200, 503} and statuses.count(200) >= 3 and statuses.count(503) >= 3, statuses
        assert all(a[1].get("retry-after") == "1" for a in answers if a[0] == 503)
        assert max(a[2] for a in answers) < 2.0, sorted(a[2] for a in answers)[-3:]
        assert peak < 1.2 * idle, (peak, idle)
        t0 = time.perf_counter()
        assert post_form(url + "/predict", fields, [("images", u.images[0])])[0] == 200
        assert time.perf_counter() - t0 < 2.0
        text = get(url + "/metrics")[1].decode()
        shed = sum(float(line.split()[-1]) for line in text.splitlines()
                   if line.startswith("mcop_requests_shed_total{"))
        assert shed == statuses.count(503)
        assert json.loads(get(url + "/healthz")[1])["status"] == "ok"
    finally:
        stop(p)


def _rss(url: str) -> float:
    text = get(url + "/metrics")[1].decode()
    return float(next(line.split()[1] for line in text.splitlines()
                      if line.startswith("process_resident_memory_bytes")))
