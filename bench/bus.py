"""Time the bus on loopback: a 224x224x3 CameraFrame, raw and PNG, through a Zenoh router.

    python bench/bus.py [--n 400] [--size 224] [--router subprocess|inprocess]

The router runs as ``promptservo router`` in its own process (as deployed) or inside this one;
publisher and subscriber are two client sessions in this process, so both ends share a clock.

* encode / decode: the codec alone, per message.
* latency: one frame at a time, from building the payload to holding the decoded message
  (encode + publish + route + receive + decode), median and tails.
* throughput: a publisher thread encodes and publishes back to back (congestion control BLOCK,
  so nothing is dropped and every frame is counted) while this thread receives and decodes.

Images: ``scene`` is rendered-looking (flat table, shapes, light texture), like the sim's
camera; ``noise`` is uniform noise, PNG's worst case. It prints what it measured; it asserts
nothing.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from importlib.metadata import version

import cv2
import numpy as np
import zenoh

from services.bus import keys
from services.bus.messages import CameraFrame, decode, encode
from services.bus.runtime import FifoSubscriber, MessagePublisher, Qos, open_router
from services.bus.session import BusSettings, open_session


def scene(size: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    img = np.full((size, size, 3), (196, 184, 160), np.uint8)
    img += rng.integers(0, 4, img.shape, dtype=np.uint8)  # light sensor-like texture
    s = size / 224
    cv2.rectangle(img, (int(30 * s), int(40 * s)), (int(90 * s), int(120 * s)), (230, 200, 20), -1)
    cv2.circle(img, (int(150 * s), int(150 * s)), int(35 * s), (40, 90, 210), -1)
    cv2.line(img, (0, int(200 * s)), (size, int(180 * s)), (60, 60, 60), max(1, int(6 * s)))
    return img


def noise(size: int) -> np.ndarray:
    return np.random.default_rng(1).integers(0, 256, (size, size, 3), dtype=np.uint8)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def time_codec(msg: CameraFrame, n: int) -> tuple[float, float, int]:
    payload = encode(msg)
    t_enc, t_dec = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        payload = encode(msg)
        t1 = time.perf_counter()
        decode(payload, CameraFrame)
        t2 = time.perf_counter()
        t_enc.append(t1 - t0)
        t_dec.append(t2 - t1)
    return statistics.median(t_enc) * 1e3, statistics.median(t_dec) * 1e3, len(payload)


def latency(
    pub: MessagePublisher,
    sub: FifoSubscriber[CameraFrame],
    make: Callable[[int], CameraFrame],
    n: int,
    timeout: float | None = None,
) -> list[float]:
    out = []
    for i in range(n):
        msg = make(i)
        t0 = time.perf_counter()
        pub.put(msg)  # encode + publish
        got = sub.recv(timeout)  # receive + decode
        t1 = time.perf_counter()
        if got is None or got.frame_id != i:
            raise RuntimeError(f"frame {i} lost or out of order (got {got})")
        out.append((t1 - t0) * 1e3)
    return out


def throughput(
    pub: MessagePublisher,
    sub: FifoSubscriber[CameraFrame],
    make: Callable[[int], CameraFrame],
    n: int,
) -> tuple[float, float]:
    msgs = [make(i) for i in range(n)]
    sizes: list[int] = []

    def produce() -> None:
        for m in msgs:
            sizes.append(pub.put(m))

    t0 = time.perf_counter()
    producer = threading.Thread(target=produce)
    producer.start()
    for i in range(n):
        got = sub.recv(timeout=5.0)
        if got is None or got.frame_id != i:
            raise RuntimeError(f"frame {i} lost or out of order (got {got})")
    elapsed = time.perf_counter() - t0
    producer.join()
    return n / elapsed, sum(sizes) / elapsed / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=400, help="frames per measurement")
    parser.add_argument("--size", type=int, default=224, help="image side in pixels")
    parser.add_argument("--router", choices=("subprocess", "inprocess"), default="subprocess")
    args = parser.parse_args()

    ep = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        if args.router == "subprocess":
            proc = subprocess.Popen(
                [sys.executable, "-m", "services", "router", "--listen", ep, "--no-multicast"],
                stdout=subprocess.PIPE,
                text=True,
            )
            stack.callback(proc.wait, 5)
            stack.callback(proc.terminate)
            assert proc.stdout is not None
            proc.stdout.readline()  # "... listening on ..."
        else:
            stack.callback(open_router([ep]).close)
        client = BusSettings(mode="client", connect=(ep,), multicast=False)
        a, b = open_session(client), open_session(client)
        stack.callback(b.close)
        stack.callback(a.close)
        key = keys.camera_key("bench")
        sub: FifoSubscriber[CameraFrame] = stack.enter_context(
            FifoSubscriber(b, key, CameraFrame, capacity=4096)
        )
        pub = stack.enter_context(MessagePublisher(a, key, Qos(True, zenoh.Priority.DATA, False)))
        while True:  # until the subscription has reached the router
            pub.put(CameraFrame(robot="bench", frame_id=0, image=scene(8)))
            if sub.recv(timeout=0.1) is not None:
                break
        time.sleep(0.1)
        while sub.try_recv() is not None:
            pass

        print(
            f"CameraFrame {args.size}x{args.size}x3 uint8 over a Zenoh router ({args.router}) "
            f"on loopback, two client sessions, n={args.n}, "
            f"eclipse-zenoh {version('eclipse-zenoh')}"
        )
        head = (
            f"{'case':<12}{'bytes':>9}{'enc ms':>8}{'dec ms':>8}{'lat p50':>9}{'p90':>7}"
            f"{'p99':>7}{'timed':>7}{'msg/s':>8}{'MB/s':>7}"
        )
        print(head)
        for name, image, encoding in [
            ("raw", scene(args.size), "raw"),
            ("png scene", scene(args.size), "png"),
            ("png noise", noise(args.size), "png"),
        ]:

            def make(i: int, image: np.ndarray = image, encoding: str = encoding) -> CameraFrame:
                return CameraFrame(robot="bench", frame_id=i, image=image, encoding=encoding)  # type: ignore[arg-type]

            enc, dec, nbytes = time_codec(make(0), min(args.n, 200))
            lat = latency(pub, sub, make, args.n)
            timed = latency(pub, sub, make, min(args.n, 200), timeout=2.0)
            rate, mbps = throughput(pub, sub, make, args.n)
            print(
                f"{name:<12}{nbytes:>9}{enc:>8.3f}{dec:>8.3f}{pct(lat, 50):>9.3f}"
                f"{pct(lat, 90):>7.3f}{pct(lat, 99):>7.3f}{pct(timed, 50):>7.3f}"
                f"{rate:>8.0f}{mbps:>7.0f}"
            )
        print(
            "lat = encode + publish + route + receive + decode in ms, blocking recv(); timed = "
            "p50 of the same with recv(timeout=2), which polls; MB/s counts payload bytes"
        )


if __name__ == "__main__":
    main()
