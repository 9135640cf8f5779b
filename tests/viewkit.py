"""The live view's test parts shared by its test modules: a snapshot source that counts its
calls, headless Chromium driven over the DevTools protocol (:func:`chromium`, needs
``/usr/bin/chromium``), and (in ``tests/edge/conftest.py``) the ``server`` fixture that
starts view servers on a free loopback port and closes them after the test."""

import base64
import contextlib
import json
import os
import shutil
import socket
import struct
import subprocess
import time
import urllib.request

CHROMIUM = "/usr/bin/chromium"


class Snap:
    """A snapshot source counting its calls; ``pad`` characters make it that much larger, and
    a NaN checks that the server sends JSON (null) for it."""

    def __init__(self, pad=0):
        self.calls = 0
        self.pad = "x" * pad

    def __call__(self):
        self.calls += 1
        return {"n": self.calls, "pad": self.pad, "nan": float("nan")}


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get_json(url, timeout=2.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


def wait_for(fn, seconds, what):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            value = fn()
            if value:
                return value
        except OSError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


class DevTools:
    """A minimal client of Chromium's DevTools protocol (RFC 6455 text frames, masked)."""

    def __init__(self, ws_url, timeout=20.0):
        rest = ws_url.split("://", 1)[1]
        hostport, path = rest.split("/", 1)
        host, port = hostport.rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET /{path} HTTP/1.1\r\nHost: {hostport}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                           "Sec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        assert b" 101 " in head.split(b"\r\n", 1)[0], head
        self._id = 0

    def _recv_exact(self, n):
        buf = b""
        while len(buf) < n:
            b = self.sock.recv(n - len(buf))
            if not b:
                raise ConnectionError("DevTools closed the connection")
            buf += b
        return buf

    def _frame(self):
        b0, b1 = self._recv_exact(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._recv_exact(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._recv_exact(8))[0]
        return b0 & 0x0F, b0 & 0x80, self._recv_exact(n)

    def _message(self):
        parts = []
        while True:
            op, fin, data = self._frame()
            if op in (1, 2, 0):
                parts.append(data)
                if fin:
                    return json.loads(b"".join(parts))

    def call(self, method, **params):
        self._id += 1
        payload = json.dumps({"id": self._id, "method": method, "params": params}).encode()
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else
                                bytes([0x80 | 126]) + struct.pack(">H", n) if n < 65536 else
                                bytes([0x80 | 127]) + struct.pack(">Q", n))
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
        while True:
            msg = self._message()
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise AssertionError(f"{method}: {msg['error']}")
                return msg["result"]

    def evaluate(self, expression):
        """The expression's value, or None while it throws (the page still loading)."""
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return None if "exceptionDetails" in res else res["result"].get("value")

    def close(self):
        self.sock.close()


def png_size(data):
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@contextlib.contextmanager
def chromium(url, tmp, width=1280, height=1000):
    """Headless Chromium on ``url``: a :class:`DevTools` client of its page."""
    dport = free_port()
    browser = subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                                "--no-first-run", f"--user-data-dir={tmp / 'profile'}",
                                f"--remote-debugging-port={dport}",
                                f"--window-size={width},{height}", url],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        pages = wait_for(lambda: [p for p in get_json(f"http://127.0.0.1:{dport}/json/list")
                                  if p.get("type") == "page" and p["url"].startswith(url)],
                         30, "Chromium's page")
        dt = DevTools(pages[0]["webSocketDebuggerUrl"])
        try:
            yield dt
        finally:
            dt.close()
    finally:
        browser.terminate()
        try:
            browser.wait(timeout=10)
        except subprocess.TimeoutExpired:
            browser.kill()
            browser.wait()
        shutil.rmtree(tmp / "profile", ignore_errors=True)
