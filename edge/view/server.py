"""The view's HTTP server: read-only, bounded, in threads of its own.

Contract
--------
- Started by :class:`ViewServer` (standard-library ``ThreadingHTTPServer``, daemon threads, one
  thread per connection, one request per connection). It never calls into the processing
  loop: it calls ``snapshot()`` (a callable returning a JSON-able dict, built from fields the
  loop already sets) in its own threads, at most :attr:`ViewServer.rate_hz` times a second
  whatever the number of viewers, and caches the encoded result.
- Endpoints: ``/`` (the page), ``/static/<file>`` (only the files shipped in
  ``edge/view/static/``, read at start; no listing, no path is ever joined to a directory),
  ``/state.json`` (one snapshot), ``/events`` (Server-Sent Events: one snapshot per message at
  the view's rate), ``/history.json`` (the traced angles of the last ``history_s``, so a page
  that opens has its traces at once) and, only for a view given an ``image`` callable,
  ``/frame.jpg`` (the newest camera image). Anything else: 404.
- History: with a ``trace`` callable (the newest angles, or None), a thread of the server
  samples it ``rate_hz`` times a second into a ring of ``history_s`` (:data:`HISTORY_S`)
  seconds, whether or not anyone watches (a copy of one row: the loop does nothing for it).
- Images: ``image()`` returns ``(tag, JPEG bytes, meta)`` or None; it is called in the server's
  threads when a snapshot is built, at most ``image_hz`` (:data:`IMAGE_HZ`) times a second,
  and the last :data:`IMAGE_KEEP` images are kept. The snapshot then carries ``frame``:
  ``{"tag", **meta}`` of the newest kept image, and ``/frame.jpg?f=TAG`` serves that very
  image while it is kept (404 once it is no longer kept, and before the first image; without
  ``f=`` the newest), so what a page draws over it (e.g. ``meta["points"]``) belongs to the
  image it shows: a page that asks too late gets no image, never another one.
- Read-only: GET and HEAD only (405 otherwise, with ``Allow``); no endpoint changes anything.
- Bounds: request line :data:`MAX_LINE` bytes (414), headers :data:`MAX_HEADER_BYTES` bytes /
  :data:`MAX_HEADERS` lines (431), the whole request head within ``request_timeout_s``
  (:data:`REQUEST_TIMEOUT_S`) however slowly it trickles (then 408, closed), a token bucket
  per client address (429 beyond ``requests_per_s`` with a burst of ``burst``), at most
  ``max_streams`` concurrent ``/events`` clients (503), at most ``max_per_address``
  (:data:`MAX_PER_ADDRESS`) open connections per client address and ``max_connections``
  (:data:`MAX_CONNECTIONS`) in all: a connection beyond either is answered 503 at once by the
  accepting thread (a non-blocking send, then closed) and gets no thread. So one address
  with many slow connections cannot keep another address out, and no connection is held
  longer than its deadline before its request is complete.
- A slow client costs the loop nothing: every socket write happens in that client's thread with
  a send timeout (``send_timeout_s``) and a small kernel send buffer (:data:`SSE_SNDBUF`); a
  client that does not keep up is sent the newest snapshot when its socket accepts again (older
  ones are dropped, never queued), and one whose write stays blocked that long is dropped.
- A client that stops reading cannot hold a stream slot: while all ``max_streams`` slots are
  taken, a stream open for ``stream_s`` (:data:`STREAM_S`) or more is ended after its next
  message, until a slot is free. A reader (the page's ``EventSource``) reconnects at once
  (``retry:`` :data:`RETRY_MS`) and starts young; a client that does not read never comes
  back. The send timeout alone cannot do this: a client's kernel acknowledges, and on recent
  Linux keeps buffering (its receive buffer grows), what its program never reads, so a write
  blocks only after hundreds of kilobytes, if ever.
- Binding: a port in use, an address not on this machine or a port needing privileges is a
  :class:`~edge.errors.UserError` naming the address and the fix. A non-loopback host logs a
  warning that anyone on the network can read the angles.
"""

import collections
import io
import json
import logging
import math
import socket
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from edge.errors import UserError
from edge.view.address import is_loopback, parse_view

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
STATIC_FILES = {"index.html": "text/html; charset=utf-8",
                "app.js": "text/javascript; charset=utf-8",
                "style.css": "text/css; charset=utf-8"}
MAX_LINE = 2048  # request line, bytes
MAX_HEADER_BYTES = 8192  # all header lines together
MAX_HEADERS = 40
REQUEST_TIMEOUT_S = 5.0  # to send the whole request head, however slowly it trickles
MAX_CONNECTIONS = 32  # open connections in all
MAX_PER_ADDRESS = 8  # open connections per client address (a page load takes four)
SSE_SNDBUF = 16 * 1024  # small kernel buffer: less queued for a client that fell behind
STREAM_S = 5.0  # a stream's age from which it yields its slot when all slots are taken
RETRY_MS = 250  # the reconnect delay told to EventSource clients
HISTORY_S = 30.0  # seconds of traced angles kept for a page that opens
IMAGE_HZ = 4.0  # camera images encoded per second at most
IMAGE_KEEP = 3  # encoded images kept, so the one a snapshot named can still be fetched
_REFUSED = (b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: text/plain\r\n"
            b"Content-Length: 30\r\nRetry-After: 5\r\nConnection: close\r\n\r\n"
            b"503 too many open connections\n")
_HEADERS = {"Cache-Control": "no-store",
            "X-Content-Type-Options": "nosniff",
            "X-Frame-Options": "DENY",
            "Referrer-Policy": "no-referrer",
            "Content-Security-Policy": "default-src 'self'; img-src 'self' data:"}


def _clean(value):
    """JSON-safe: NaN and infinities become null, floats are rounded for the wire."""
    if isinstance(value, float):
        return round(value, 3) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


class _RateLimit:
    """A token bucket per client address (bounded table)."""

    def __init__(self, per_s, burst, clock=time.monotonic, max_clients=1024):
        self.per_s, self.burst, self.clock = float(per_s), float(burst), clock
        self.max_clients = max_clients
        self._buckets = {}
        self._lock = threading.Lock()

    def allow(self, key):
        now = self.clock()
        with self._lock:
            tokens, last = self._buckets.get(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - last) * self.per_s)
            ok = tokens >= 1.0
            if ok:
                tokens -= 1.0
            if key not in self._buckets and len(self._buckets) >= self.max_clients:
                self._buckets.clear()  # a flood of addresses: start afresh, stay bounded
            self._buckets[key] = (tokens, now)
            return ok


class _Handler(BaseHTTPRequestHandler):
    server_version = "trr-edge-view"
    sys_version = ""
    protocol_version = "HTTP/1.0"
    timeout = REQUEST_TIMEOUT_S

    def log_message(self, format, *args):  # noqa: A002 - the base class's signature
        log.debug("view %s: %s", self.address_string(), format % args)

    def end_headers(self):
        for k, v in _HEADERS.items():
            self.send_header(k, v)
        super().end_headers()

    def handle(self):
        self.close_connection = True
        self.handle_one_request()

    def _fail(self, code, message=None, extra=None):
        self.send_response(code, message)
        body = f"{code} {HTTPStatus(code).phrase}\n".encode()
        self.send_header("Content-Type", "text/plain; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Connection", "close")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _read_head(self, deadline):
        """``(status, request line, header bytes)`` read before ``deadline`` (monotonic).

        ``status`` is None for a complete head, 414/431 for one too long; ``(None, None,
        None)``: the client went away. Raises TimeoutError once the deadline has passed,
        whatever trickled in meanwhile (the socket timeout bounds each read, the deadline
        the whole head)."""
        sock, buf = self.connection, b""
        while True:
            nl = buf.find(b"\n")
            if nl + 1 > MAX_LINE or (nl < 0 and len(buf) > MAX_LINE):
                return 414, None, None
            if nl >= 0:
                rest = buf[nl + 1:]
                ends = [i + k for i, k in ((rest.find(b"\n\r\n"), 3), (rest.find(b"\n\n"), 2))
                        if i >= 0]
                if rest.startswith(b"\r\n"):
                    ends.append(2)
                elif rest.startswith(b"\n"):
                    ends.append(1)
                head = rest[:min(ends)] if ends else rest
                if len(head) > MAX_HEADER_BYTES or head.count(b"\n") > MAX_HEADERS:
                    return 431, None, None
                if ends:
                    return None, buf[:nl + 1], head
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("the request was not complete within its deadline")
            sock.settimeout(left)
            chunk = sock.recv(4096)
            if not chunk:
                return None, None, None
            buf += chunk

    def handle_one_request(self):
        self.command, self.requestline, self.request_version = "", "", "HTTP/1.0"
        view = self.server.view
        try:
            try:
                code, line, head = self._read_head(time.monotonic() + view.request_timeout_s)
            except TimeoutError:
                view.requests_timed_out += 1
                self.connection.settimeout(view.send_timeout_s)
                return self._fail(408)
            self.connection.settimeout(view.send_timeout_s)  # for the answer
            if code is not None:
                return self._fail(code)
            if line is None:
                return
            self.raw_requestline = line
            original, self.rfile = self.rfile, io.BytesIO(head)
            try:
                if not self.parse_request():
                    return
            finally:
                self.rfile = original
            if self.command not in ("GET", "HEAD"):
                return self._fail(405, extra={"Allow": "GET, HEAD"})
            if not view.limiter.allow(self.client_address[0]):
                return self._fail(429, extra={"Retry-After": "1"})
            self._route(view)
        except (OSError, ValueError) as exc:  # the client went away or timed out
            log.debug("view client %s: %s", self.client_address[0], exc)

    def _route(self, view):
        path = self.path.split("?", 1)[0].split("#", 1)[0]
        if path == "/":
            return self._file(view, "index.html")
        if path.startswith("/static/"):
            return self._file(view, path[len("/static/"):])
        if path == "/state.json":
            return self._send(200, "application/json", view.latest())
        if path == "/events":
            return self._events(view)
        if path == "/history.json":
            return self._send(200, "application/json", view.history_json())
        if path == "/frame.jpg" and view.image is not None:
            jpeg = view.frame(self.path.split("?", 1)[1] if "?" in self.path else "")
            if jpeg is None:
                return self._fail(404)
            return self._send(200, "image/jpeg", jpeg)
        self._fail(404)

    def _send(self, code, ctype, body):
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _file(self, view, name):
        # only names of the shipped files: nothing from the request is joined to a path
        if name not in view.files:
            return self._fail(404)
        self._send(200, STATIC_FILES[name], view.files[name])

    def _events(self, view):
        if not view.streams.acquire(blocking=False):
            return self._fail(503, extra={"Retry-After": "5"})
        view.stream_joined()
        yielded = False
        try:
            sock = self.connection
            try:  # before anything is sent
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SSE_SNDBUF)
            except OSError:
                pass
            sock.settimeout(view.send_timeout_s)
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.end_headers()
            if self.command == "HEAD":
                return
            self.wfile.write(f"retry: {int(view.retry_ms)}\n\n".encode())
            period = 1.0 / view.rate_hz
            started = due = time.monotonic()
            last = None
            while not view.stopping.is_set():
                # the newest snapshot; those produced while a write blocked are never queued,
                # and a tick that comes early after a late one does not repeat the last one
                data = view.latest()
                if data is not last:
                    self.wfile.write(b"data: " + data + b"\n\n")
                    view.messages_sent += 1
                    last = data
                now = time.monotonic()
                if now - started >= view.stream_s and view.yield_stream():
                    yielded = True
                    log.debug("view stream client %s: slot yielded after %.1f s",
                              self.client_address[0], now - started)
                    return  # a reader reconnects at once; one that does not read is gone
                due += period
                if due < now:  # this client fell behind: skip the missed ticks
                    view.snapshots_dropped += int((now - due) / period) + 1
                    due = now + period
                if view.stopping.wait(due - now):
                    break
        except (OSError, ValueError) as exc:
            view.clients_dropped += 1
            log.debug("view stream client %s dropped: %s", self.client_address[0], exc)
        finally:
            if not yielded:
                view.stream_left()
            view.streams.release()


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    block_on_close = False
    request_queue_size = 64

    def process_request(self, request, client_address):
        # the accepting thread: refusing must not wait for the client
        if not self.view.admit(client_address[0]):
            try:
                request.setblocking(False)
                request.send(_REFUSED)
                request.recv(65536)  # what has arrived: closing on unread data would reset
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self.view.leave(client_address[0])
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.view.leave(client_address[0])

    def handle_error(self, request, client_address):
        log.debug("view: error serving %s", client_address[0], exc_info=True)


class _Server6(_Server):
    address_family = socket.AF_INET6


class ViewServer:
    """The read-only view of a running loop.

    Parameters
    ----------
    address : str, int or tuple
        ``"[HOST:]PORT"``, a port, or ``(host, port)`` (port 0: any free port, for tests).
    snapshot : callable
        Returns a JSON-able dict; called in the server's threads only.
    rate_hz : float
        Snapshots per second (the SSE message rate), independent of the prediction rate.
    max_streams : int
        Concurrent ``/events`` clients; more get 503.
    send_timeout_s : float
        A stream write blocked longer than this drops the client; also the send timeout of
        every answer.
    stream_s : float
        While every stream slot is taken, a stream this old yields its slot (see the module
        docstring).
    requests_per_s, burst : float
        Per-client-address request rate bound (token bucket).
    request_timeout_s : float
        The whole request head (line and headers) must arrive within this; 408 otherwise.
    max_connections, max_per_address : int
        Open connections in all and per client address; beyond either, 503 at once.
    where : str
        Origin for messages.
    trace : callable, optional
        The newest angles (a list) or None; sampled into the history (``/history.json``).
    history_s : float
        Seconds of traced angles kept.
    image : callable, optional
        ``(tag, JPEG bytes, meta dict)`` of the newest camera image, or None: serves
        ``/frame.jpg`` and adds ``frame`` to the snapshot (see the module docstring).
    image_hz : float
        Images taken from ``image`` per second at most.
    """

    def __init__(self, address, snapshot, rate_hz=10.0, max_streams=4, send_timeout_s=2.0,
                 requests_per_s=10.0, burst=30, request_timeout_s=REQUEST_TIMEOUT_S,
                 stream_s=STREAM_S,
                 max_connections=MAX_CONNECTIONS, max_per_address=MAX_PER_ADDRESS, where="",
                 trace=None, history_s=HISTORY_S, image=None, image_hz=IMAGE_HZ):
        if isinstance(address, tuple):
            self.host, self.port = address
            explicit = True
        else:
            self.host, self.port, explicit = parse_view(address, where)
        self.explicit = explicit
        self.snapshot = snapshot
        self.rate_hz = float(rate_hz)
        self.send_timeout_s = float(send_timeout_s)
        self.retry_ms = RETRY_MS
        self.stream_s = float(stream_s)
        self.max_streams = int(max_streams)
        self.streams = threading.BoundedSemaphore(max_streams)
        self.streams_yielded = 0
        self.request_timeout_s = float(request_timeout_s)
        self.max_connections = int(max_connections)
        self.max_per_address = int(max_per_address)
        self.open_connections = 0
        self._per_address = {}
        self._admit_lock = threading.Lock()
        self.connections_refused = 0
        self.requests_timed_out = 0
        self.limiter = _RateLimit(requests_per_s, burst)
        self.stopping = threading.Event()
        self.files = {name: (STATIC_DIR / name).read_bytes() for name in STATIC_FILES}
        self.stream_clients = 0
        self.messages_sent = 0
        self.snapshots_built = 0
        self.snapshots_dropped = 0
        self.clients_dropped = 0
        self._lock = threading.Lock()
        self._cached, self._cached_at = b"{}", -math.inf
        self.trace = trace
        self.history = collections.deque(maxlen=max(1, int(round(history_s * self.rate_hz))))
        self._history_cached, self._history_at = b"{}", -math.inf
        self._history_thread = None
        self.image, self.image_hz = image, float(image_hz)
        self.images = collections.deque(maxlen=IMAGE_KEEP)  # (tag, jpeg, meta)
        self._image_at = -math.inf
        self._httpd = None
        self._thread = None

    def admit(self, address):
        """Count a new connection from ``address``; False when it is over a limit."""
        with self._admit_lock:
            n = self._per_address.get(address, 0)
            if self.open_connections >= self.max_connections or n >= self.max_per_address:
                self.connections_refused += 1
                return False
            self._per_address[address] = n + 1
            self.open_connections += 1
            return True

    def leave(self, address):
        """A connection admitted by :meth:`admit` is closed."""
        with self._admit_lock:
            n = self._per_address.get(address, 0) - 1
            if n > 0:
                self._per_address[address] = n
            else:
                self._per_address.pop(address, None)
            self.open_connections -= 1

    def stream_joined(self):
        with self._admit_lock:
            self.stream_clients += 1

    def stream_left(self):
        with self._admit_lock:
            self.stream_clients -= 1

    def yield_stream(self):
        """True when every stream slot is taken: the caller's stream then gives its slot up."""
        with self._admit_lock:
            if self.stream_clients < self.max_streams:
                return False
            self.stream_clients -= 1
            self.streams_yielded += 1
            return True

    def latest(self):
        """The encoded snapshot, rebuilt at most ``rate_hz`` times a second."""
        with self._lock:  # the server's own threads only; the loop never takes it
            now = time.monotonic()
            if now - self._cached_at >= 0.9 / self.rate_hz:
                try:
                    data = self.snapshot()
                    if self.image is not None:
                        data = {**data, "frame": self._newest_image(now)}
                    data = _clean(data)
                    self._cached = json.dumps(data, separators=(",", ":"),
                                              allow_nan=False).encode()
                except Exception:  # noqa: BLE001 - a view bug must not end the daemon
                    log.error("view: building the snapshot failed", exc_info=True)
                self._cached_at = now
                self.snapshots_built += 1
            return self._cached

    def _newest_image(self, now):
        """``{"tag", **meta}`` of the newest kept image (a new one taken when due), or None."""
        if now - self._image_at >= 0.9 / self.image_hz:
            self._image_at = now
            try:
                got = self.image()
            except Exception:  # noqa: BLE001 - a view bug must not end the session
                log.error("view: taking the camera image failed", exc_info=True)
                got = None
            if got is not None and (not self.images or self.images[-1][0] != got[0]):
                self.images.append(got)
        if not self.images:
            return None
        tag, _, meta = self.images[-1]
        return {"tag": tag, **meta}

    def frame(self, query):
        """The JPEG named by ``f=TAG`` in ``query`` while it is kept (None once it is not: its
        points belong to no other image), the newest without ``f=``; None before the first."""
        images = list(self.images)  # appended under the snapshot's lock: read a copy
        if not images:
            return None
        want = next((v for k, _, v in (p.partition("=") for p in query.split("&"))
                     if k == "f"), None)
        if want is None:
            return images[-1][1]
        return next((jpeg for tag, jpeg, _ in images if str(tag) == want), None)

    def _sample_history(self):
        period, failed = 1.0 / self.rate_hz, False
        while not self.stopping.wait(period):
            try:
                angles = self.trace()
            except Exception:  # noqa: BLE001 - a view bug must not end the loop it watches
                if not failed:
                    log.error("view: reading the traced angles failed", exc_info=True)
                failed = True
                continue
            if angles is not None:
                self.history.append((time.monotonic(), [float(a) for a in angles]))

    def history_json(self):
        """The history as JSON: ``rate_hz``, ``age_s`` (seconds before now, oldest first)
        and ``angles`` (one list per sample); rebuilt at most ``rate_hz`` times a second."""
        with self._lock:
            now = time.monotonic()
            if now - self._history_at >= 0.9 / self.rate_hz:
                rows = list(self.history)
                data = _clean({"rate_hz": self.rate_hz, "span_s": self.history.maxlen /
                               self.rate_hz, "age_s": [now - t for t, _ in rows],
                               "angles": [a for _, a in rows]})
                self._history_cached = json.dumps(data, separators=(",", ":"),
                                                  allow_nan=False).encode()
                self._history_at = now
            return self._history_cached

    @property
    def url(self):
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self):
        """Bind and serve in a daemon thread; returns self.

        Raises
        ------
        UserError
            The port is in use, the address is not this machine's, or needs privileges.
        """
        cls = _Server6 if ":" in self.host else _Server
        httpd = cls((self.host, self.port), _Handler, bind_and_activate=False)
        httpd.view = self
        try:
            httpd.server_bind()
            httpd.server_activate()
        except OSError as exc:
            httpd.server_close()
            raise UserError(self._bind_message(exc)) from exc
        self.port = httpd.server_address[1]
        self._httpd = httpd
        self._thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="view-server", daemon=True)
        self._thread.start()
        if self.trace is not None:
            self._history_thread = threading.Thread(target=self._sample_history,
                                                    name="view-history", daemon=True)
            self._history_thread.start()
        if not is_loopback(self.host):
            log.warning("view on %s: anyone on the network who can reach this address can read "
                        "the joint angles and the device's state (read-only); bind to "
                        "127.0.0.1 (--view %d) to keep it on this machine", self.url, self.port)
        else:
            log.info("view on %s", self.url)
        return self

    def _bind_message(self, exc):
        import errno

        where = f"{self.host}:{self.port}"
        if exc.errno == errno.EADDRINUSE:
            return (f"view port {self.port} on {self.host} is in use by another program; pass "
                    f"another port (--view {self.port + 1 if self.port < 65535 else 8080}) or "
                    "stop the program using it")
        if exc.errno == errno.EACCES:
            return (f"view port {self.port} needs privileges on this system; use a port of "
                    "1024 or above (--view 8080)")
        if exc.errno == errno.EADDRNOTAVAIL:
            return (f"view address {self.host} is not an address of this machine; use "
                    "127.0.0.1, 0.0.0.0 (every interface) or one of its own addresses")
        return f"cannot serve the view on {where}: {exc.strerror or exc}; try another port"

    def close(self):
        """Stop serving; stream clients end within one period."""
        self.stopping.set()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._history_thread is not None:
            self._history_thread.join(timeout=2.0)
            self._history_thread = None
