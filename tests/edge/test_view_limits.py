"""The live view's limits against slow and silent clients, on loopback (edge/view/server.py).

A request head that trickles in is cut at its deadline; one address holding many slow
connections cannot keep another address out; connections beyond the caps are refused at once;
stream clients that never read give their slots up while the slots are all taken, and a new
viewer is then served. Other client addresses are other loopback addresses (127.0.0.2, ...),
which Linux routes to the loopback interface. Every wait is bounded and stops by itself.
"""

import json
import socket
import threading
import time

import pytest
from viewkit import Snap

pytestmark = pytest.mark.skipif(not hasattr(socket, "SO_REUSEPORT"), reason="needs Linux")


def connect(port, source="127.0.0.1", timeout=3.0):
    return socket.create_connection(("127.0.0.1", port), timeout=timeout,
                                    source_address=(source, 0))


def get(port, path, source="127.0.0.2", timeout=3.0):
    """``(status line, body)`` of one GET, or ``(error name, b"")``."""
    try:
        with connect(port, source, timeout) as s:
            s.sendall(f"GET {path} HTTP/1.0\r\n\r\n".encode())
            out = b""
            while True:
                b = s.recv(65536)
                if not b:
                    break
                out += b
    except OSError as exc:
        return type(exc).__name__, b""
    head, _, body = out.partition(b"\r\n\r\n")
    return (head.split(b"\r\n", 1)[0].decode() or "closed unanswered"), body


class Tricklers:
    """``n`` connections from ``source`` sending a request one byte every ``every_s``."""

    def __init__(self, port, n, source="127.0.0.1", every_s=2.0, limit_s=20.0):
        self.socks = [connect(port, source) for _ in range(n)]
        for s in self.socks:
            s.sendall(b"G")
        self.every_s, self.limit_s = every_s, limit_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        end = time.monotonic() + self.limit_s
        while not self._stop.wait(self.every_s) and time.monotonic() < end:
            for s in self.socks:
                try:
                    s.send(b"E")
                except OSError:
                    pass

    def close(self):
        self._stop.set()
        self._thread.join()
        for s in self.socks:
            s.close()


def test_a_trickled_request_is_cut_at_its_whole_request_deadline(server):
    """Each byte arrives well within any per-read timeout; the head as a whole is late."""
    v = server(request_timeout_s=1.0)
    with connect(v.port) as s:
        s.settimeout(0.3)
        out, deadline = b"", time.monotonic() + 15
        for b in b"GET /state.json HTTP/1.0\r\nX-Slow: " + b"a" * 200:
            try:
                s.send(bytes([b]))
                out += s.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                break
            if out or time.monotonic() > deadline:
                break
    assert out.startswith(b"HTTP/1.0 408"), out[:40]
    assert v.requests_timed_out == 1


def test_trickling_clients_cannot_keep_another_address_out(server):
    v = server()  # the shipped limits and the 5 s request deadline
    trickle = Tricklers(v.port, 32)
    try:
        # while they trickle (each of them sends a byte every 2 s), another address is served
        code, body = get(v.port, "/")
        assert code == "HTTP/1.0 200 OK" and b"/static/app.js" in body
        code, body = get(v.port, "/state.json")
        assert code == "HTTP/1.0 200 OK" and json.loads(body)["n"] >= 1
        assert v.connections_refused >= 32 - v.max_per_address  # the trickler's extra ones
    finally:
        trickle.close()


def test_connections_beyond_the_caps_are_refused_at_once(server):
    # a long request deadline: only the quick refusal can answer within the client's timeout
    v = server(request_timeout_s=60.0, max_connections=4, max_per_address=2)
    trickle = [Tricklers(v.port, 2, source) for source in ("127.0.0.2", "127.0.0.3")]
    try:
        deadline = time.monotonic() + 10
        while v.open_connections < 4 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert v.open_connections == 4
        # answered 503 at once (or reset, when the request arrives as the refusal closes)
        for source in ("127.0.0.2", "127.0.0.4"):  # over its address's cap; over the total
            code = get(v.port, "/state.json", source)[0]
            assert code.startswith("HTTP/1.0 503") or code == "ConnectionResetError", code
    finally:
        for t in trickle:
            t.close()
    deadline = time.monotonic() + 10  # the slots come back when the slow clients leave
    while v.open_connections and time.monotonic() < deadline:
        time.sleep(0.02)
    assert get(v.port, "/state.json", "127.0.0.4")[0] == "HTTP/1.0 200 OK"


class Reader:
    """A reading stream client that reconnects like ``EventSource`` (and after a 503)."""

    def __init__(self, port, source="127.0.0.9", limit_s=40.0):
        self.port, self.source = port, source
        self.messages, self.connects, self.refused = 0, 0, 0
        self._stop = threading.Event()
        self._end = time.monotonic() + limit_s
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set() and time.monotonic() < self._end:
            try:
                with connect(self.port, self.source, timeout=0.5) as s:
                    s.sendall(b"GET /events HTTP/1.0\r\n\r\n")
                    buf, head_seen = b"", False
                    while not self._stop.is_set() and time.monotonic() < self._end:
                        try:
                            b = s.recv(65536)
                        except TimeoutError:
                            continue
                        if not b:
                            break
                        buf += b
                        if not head_seen:
                            if b"\r\n\r\n" not in buf:
                                continue
                            head, buf = buf.split(b"\r\n\r\n", 1)
                            if b" 200 " not in head.split(b"\r\n", 1)[0]:
                                self.refused += 1
                                break
                            head_seen = True
                            self.connects += 1
                        *blocks, buf = buf.split(b"\n\n")
                        self.messages += sum(bl.startswith(b"data: ") for bl in blocks)
            except OSError:
                pass
            self._stop.wait(0.25)  # the retry the server asks for

    def close(self):
        self._stop.set()
        self._thread.join()


def test_non_reading_stream_clients_give_their_slots_up(server):
    """Four clients that never read take every stream slot; viewers that arrive are served
    within a few stream ages, and while viewers keep wanting the slots, every silent client
    is ended (a reader reconnects, a silent client never does)."""
    # messages of about the daemon's snapshot size; a stream yields after 1 s when all are taken
    v = server(max_streams=4, stream_s=1.0, snapshot=Snap(pad=900))
    silent = []
    for k in range(4):
        s = connect(v.port, f"127.0.0.{2 + k}")
        s.sendall(b"GET /events HTTP/1.0\r\n\r\n")  # and never read
        silent.append(s)
    readers = []
    try:
        deadline = time.monotonic() + 10
        while v.stream_clients < 4 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert v.stream_clients == 4
        assert get(v.port, "/events", "127.0.0.9", timeout=2.0)[0].split()[1] == "503"  # full
        readers = [Reader(v.port, f"127.0.0.{10 + k}") for k in range(4)]
        deadline = time.monotonic() + 30
        while min(r.messages for r in readers) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(r.messages >= 5 for r in readers), [r.messages for r in readers]
        for s in silent:  # the server ended each silent client: its data ends
            s.settimeout(max(1.0, deadline - time.monotonic()))
            while s.recv(1 << 20):
                pass
        assert v.streams_yielded + v.clients_dropped >= 4
    finally:
        for r in readers:
            r.close()
        for s in silent:
            s.close()
