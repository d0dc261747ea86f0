"""Overhead of the live view (dashboards.live.LiveView) on a training loop.

    python benchmarks/bench_live.py [--steps 1500] [--work-ms 1.0] [--agents 4] [--obstacles 25]

Measures
  1. the cost of one push_frame / push_metrics call with no browser connected;
  2. the same with a connected client (a websocket client that receives everything the server sends,
     like a browser on another machine, without a renderer competing for this machine's CPU);
  3. a simulated training loop (numpy work of ~--work-ms per step, push_frame every step and
     push_metrics every 10 steps) with and without the live view, as a relative slowdown.
The issue's budget is a slowdown under 5 %. Runs alternate (baseline, live, ...) and the median is kept,
since the machine may be shared.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import viser  # noqa: E402

from dashboards.live import LiveView  # noqa: E402


class DrainingClient:
    """A websocket client speaking viser's subprotocol that reads and discards every message."""

    def __init__(self, port: int) -> None:
        from websockets.sync.client import connect

        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"])  # type: ignore[list-item]
        import msgspec

        # viser counts a client as connected once it has reported its camera.
        camera = {
            "type": "ViewerCameraMessage",
            "wxyz": (1.0, 0.0, 0.0, 0.0),
            "position": (0.0, 0.0, 20.0),
            "fov": 1.0,
            "near": 0.01,
            "far": 1000.0,
            "image_height": 720,
            "image_width": 1280,
            "look_at": (0.0, 0.0, 0.0),
            "up_direction": (0.0, 0.0, 1.0),
        }
        self.ws.send(msgspec.msgpack.encode(camera))
        self.received = 0
        self.bytes = 0
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        try:
            for msg in self.ws:
                self.received += 1
                self.bytes += len(msg)
        except Exception:
            pass

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:
            pass


def per_call_ns(fn: Callable[[], None], n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e9


def make_work(work_ms: float) -> Callable[[], None]:
    """A CPU-bound step of roughly ``work_ms`` (single-threaded numpy)."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((64, 64)).astype(np.float32)
    w = rng.standard_normal((64, 64)).astype(np.float32) * 0.1

    def once() -> None:
        y = x
        for _ in range(20):
            y = np.tanh(y @ w)

    t0 = time.perf_counter()
    for _ in range(50):
        once()
    reps = max(1, round(work_ms / ((time.perf_counter() - t0) / 50 * 1e3)))

    def work() -> None:
        for _ in range(reps):
            once()

    return work


def training_loop(steps: int, work: Callable[[], None], live: LiveView | None, frames: list[tuple]) -> float:
    t0 = time.perf_counter()
    for t in range(steps):
        work()
        if live is not None:
            a, o, s, g = frames[t % len(frames)]
            live.push_frame(a, o, s, g)
            if t % 10 == 0:
                live.push_metrics(t // 10, float(np.sin(t * 1e-3)), min(1.0, t / steps))
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--work-ms", type=float, default=1.0, help="simulated training work per step")
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--obstacles", type=int, default=25)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()

    rng = np.random.default_rng(1)
    frames = [
        (
            rng.uniform(-9, 9, (args.agents, 2)).astype(np.float32),
            rng.uniform(-9, 9, (args.obstacles, 2)).astype(np.float32),
            rng.random(args.obstacles) < 0.3,
            rng.uniform(-9, 9, (args.agents, 2)).astype(np.float32),
        )
        for _ in range(64)
    ]
    a, o, s, g = frames[0]
    live = LiveView(0)
    try:
        ns = per_call_ns(lambda: live.push_frame(a, o, s, g), 200_000)
        print(f"push_frame, no client:        {ns:8.0f} ns/call")
        ns = per_call_ns(lambda: live.push_metrics(1, 0.5, 0.5), 200_000)
        print(f"push_metrics, no client:      {ns:8.0f} ns/call")
        work = make_work(args.work_ms)
        base_nc, live_nc = [], []
        for _ in range(max(2, args.repeats // 2)):
            base_nc.append(training_loop(args.steps, work, None, frames))
            live_nc.append(training_loop(args.steps, work, live, frames))

        client = DrainingClient(live.port)
        deadline = time.monotonic() + 10
        while not live.server.get_clients() and time.monotonic() < deadline:
            time.sleep(0.05)
        if not live.server.get_clients():
            print("could not connect a client; skipping the connected measurements")
            return 1
        time.sleep(0.5)
        ns = per_call_ns(lambda: live.push_frame(a, o, s, g), 50_000)
        print(f"push_frame, client connected: {ns:8.0f} ns/call (at most {1 / live._frame_interval:.0f} frames/s kept)")
        base, with_live, ratios = [], [], []
        drawn0, draw_s0 = live.frames_drawn, live.draw_seconds
        for _ in range(args.repeats):
            b = training_loop(args.steps, work, None, frames)
            w = training_loop(args.steps, work, live, frames)
            base.append(b)
            with_live.append(w)
            ratios.append(w / b)
        drawn, draw_s = live.frames_drawn - drawn0, live.draw_seconds - draw_s0
        client.close()
    finally:
        live.close()

    def pct(x: list[float], y: list[float]) -> float:
        return (statistics.median(y) / statistics.median(x) - 1) * 100

    live_wall = sum(with_live)

    step_ms = statistics.median(base) / args.steps * 1e3
    print(f"training loop: {args.steps} steps of {step_ms:.2f} ms, {args.agents} agents, {args.obstacles} obstacles")
    print(
        f"  no client:        baseline {statistics.median(base_nc):.3f} s, with live view "
        f"{statistics.median(live_nc):.3f} s -> {pct(base_nc, live_nc):+.1f} %"
    )
    print(
        f"  client connected: baseline {statistics.median(base):.3f} s, with live view "
        f"{statistics.median(with_live):.3f} s -> {pct(base, with_live):+.1f} % "
        f"(median of paired runs {(statistics.median(ratios) - 1) * 100:+.1f} %)"
    )
    print(
        f"  drawing thread: {drawn} frames in {live_wall:.1f} s ({drawn / live_wall:.1f}/s), "
        f"{draw_s / max(drawn, 1) * 1e3:.2f} ms CPU each = "
        f"{draw_s / live_wall * 100:.1f} % of the loop's time; "
        f"{client.received} websocket messages, {client.bytes / 1e6:.1f} MB"
    )
    print("budget: < 5 % slowdown")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
