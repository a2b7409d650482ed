"""A delaying TCP relay: ``python tests/netrelay.py LISTEN_HOST:PORT TARGET_HOST:PORT --delay-ms 20
--jitter-ms 5 --seed 1`` (this kernel has no netem qdisc: the delay goes through this instead).

Every byte read from one side is written to the other ``delay ± jitter`` ms later (uniform,
from a seeded generator per connection and direction), never reordered: a chunk leaves at
max(its own due time, the previous chunk's). TCP stays TCP (the relay ends each connection when
either side does). On SIGTERM or after ``--max-s`` it exits, printing one JSON line with what it
measured: the chunks forwarded and the mean and extreme delay it actually applied.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import random
import signal
import socket
import sys
import threading
import time
from collections import deque

stats_lock = threading.Lock()
delays_s: list[float] = []
first_bytes: list[int] = []  # each connection's first byte from the client: 0x16 opens a TLS handshake


def pump(src: socket.socket, dst: socket.socket, rng: random.Random, delay_s: float, jitter_s: float,
         from_client: bool) -> None:
    queue: deque[tuple[float, float, bytes]] = deque()
    cond = threading.Condition()
    done = [False]

    def writer() -> None:
        while True:
            with cond:
                while not queue and not done[0]:
                    cond.wait()
                if not queue:
                    break
                t_read, due, data = queue.popleft()
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            try:
                dst.sendall(data)
            except OSError:
                break
            with stats_lock:
                delays_s.append(time.monotonic() - t_read)
        for s in (dst, src):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    t = threading.Thread(target=writer, daemon=True)
    t.start()
    last_due = 0.0
    first_bytes_seen = [False]
    while True:
        try:
            data = src.recv(65536)
        except OSError:
            data = b""
        now = time.monotonic()
        with cond:
            if not data:
                done[0] = True
                cond.notify()
                break
            if from_client and not first_bytes_seen[0]:
                first_bytes_seen[0] = True
                with stats_lock:
                    first_bytes.append(data[0])
            last_due = max(last_due, now + delay_s + rng.uniform(-jitter_s, jitter_s))
            queue.append((now, last_due, data))
            cond.notify()
    t.join()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("listen")
    ap.add_argument("target")
    ap.add_argument("--delay-ms", type=float, default=20.0)
    ap.add_argument("--jitter-ms", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-s", type=float, default=900.0, help="exit after this long whatever happens")
    a = ap.parse_args()
    lhost, lport = a.listen.rsplit(":", 1)
    thost, tport = a.target.rsplit(":", 1)
    server = socket.create_server((lhost, int(lport)), reuse_port=False)
    server.settimeout(0.5)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print(f"relay {a.listen} -> {a.target}, {a.delay_ms:g} ± {a.jitter_ms:g} ms", flush=True)
    deadline = time.monotonic() + a.max_s
    n = 0
    while not stop.is_set() and time.monotonic() < deadline:
        try:
            client, _ = server.accept()
        except TimeoutError:
            continue
        except OSError:
            break
        try:
            upstream = socket.create_connection((thost, int(tport)), timeout=5.0)
        except OSError:
            client.close()
            continue
        upstream.settimeout(None)
        for s in (client, upstream):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for k, (src, dst) in enumerate(((client, upstream), (upstream, client))):
            rng = random.Random(a.seed * 1000003 + n * 2 + k)
            threading.Thread(target=pump, args=(src, dst, rng, a.delay_ms / 1e3, a.jitter_ms / 1e3, k == 0),
                             daemon=True).start()
        n += 1
    with stats_lock:
        d = list(delays_s)
    print(json.dumps({"connections": n, "chunks": len(d), "tls_handshakes": sum(b == 0x16 for b in first_bytes),
                      "mean_delay_ms": 1e3 * sum(d) / len(d) if d else None,
                      "min_delay_ms": 1e3 * min(d) if d else None,
                      "max_delay_ms": 1e3 * max(d) if d else None}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
