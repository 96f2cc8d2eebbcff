r"""A TCP relay that delays every byte by a fixed time plus uniform jitter, in both directions.

This kernel has no `netem` qdisc (`tc qdisc add ... netem`: "Specified qdisc kind is
unknown"), so the multi-host test puts this relay on one service's link to the router to
stand for a network delay. Order is kept: a chunk is never sent before the one read before
it (jitter only spreads the delay, as on one TCP stream). Threads and `time.sleep` keep the
delay within ~0.1 ms; asyncio's selector would round each wait up to a millisecond.

    python -m tests.e2e.netdelay --listen 10.0.0.1:7448 --to 10.0.0.1:7447 \
        --delay-ms 3 --jitter-ms 0.5
"""

from __future__ import annotations

import argparse
import contextlib
import random
import socket
import threading
import time
from collections import deque
from collections.abc import Sequence

CHUNK_BYTES = 65536


class DelayedPipe:
    """One direction of a connection: what `source` sends reaches `sink` `delay_s` later."""

    def __init__(self, source: socket.socket, sink: socket.socket, delay_s: float,
                 jitter_s: float, rng: random.Random) -> None:
        self.source, self.sink = source, sink
        self.delay_s, self.jitter_s, self.rng = delay_s, jitter_s, rng
        self._due: deque[tuple[float, bytes]] = deque()
        self._ready = threading.Condition()
        self._closed = False

    def start(self) -> None:
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._write, daemon=True).start()

    def _read(self) -> None:
        last_due = 0.0
        try:
            while data := self.source.recv(CHUNK_BYTES):
                delay = self.delay_s + self.rng.uniform(-self.jitter_s, self.jitter_s)
                last_due = max(last_due, time.monotonic() + delay)
                with self._ready:
                    self._due.append((last_due, data))
                    self._ready.notify()
        except OSError:
            pass
        with self._ready:
            self._closed = True
            self._ready.notify()

    def _write(self) -> None:
        try:
            while True:
                with self._ready:
                    while not self._due and not self._closed:
                        self._ready.wait()
                    if not self._due:
                        break
                    due, data = self._due.popleft()
                if (wait := due - time.monotonic()) > 0:
                    time.sleep(wait)
                self.sink.sendall(data)
        except OSError:
            pass
        for sock in (self.sink, self.source):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)


def serve(listen: tuple[str, int], to: tuple[str, int], delay_s: float, jitter_s: float,
          seed: int = 0) -> None:
    """Accept connections on `listen` and relay each to `to`, delayed both ways."""
    rng = random.Random(seed)
    server = socket.create_server(listen, reuse_port=False)
    while True:
        client, _ = server.accept()
        try:
            upstream = socket.create_connection(to, timeout=5)
        except OSError:
            client.close()
            continue
        upstream.settimeout(None)
        for sock in (client, upstream):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        DelayedPipe(client, upstream, delay_s, jitter_s, rng).start()
        DelayedPipe(upstream, client, delay_s, jitter_s, rng).start()


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--listen", type=_address, required=True, help="HOST:PORT to accept on")
    parser.add_argument("--to", type=_address, required=True, help="HOST:PORT to relay to")
    parser.add_argument("--delay-ms", type=float, required=True, help="delay each way, ms")
    parser.add_argument("--jitter-ms", type=float, default=0.0,
                        help="uniform jitter around the delay, +- ms")
    args = parser.parse_args(argv)
    serve(args.listen, args.to, args.delay_ms / 1000, args.jitter_ms / 1000)


if __name__ == "__main__":
    main()
