"""The live view in a real browser: headless Chromium loads the page from a running
``trr-edge run --view`` and the test reads back, over the DevTools protocol, that the drawn
angles and the counters update, then takes a screenshot.

Needs the Debian package ``chromium`` (``/usr/bin/chromium``); skipped, saying so, without it.
The DevTools websocket is spoken by the few lines of :class:`DevTools` (the standard library
has no websocket client).
"""

import base64
import contextlib
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"

pytestmark = pytest.mark.skipif(not os.path.exists(CHROMIUM),
                                reason="needs headless Chromium at /usr/bin/chromium "
                                "(Debian: apt-get install chromium)")

READ_PAGE = """JSON.stringify({
  messages: +document.body.dataset.messages,
  first: +document.body.dataset.firstPredictions,
  predictions: +document.getElementById('predictions').dataset.value,
  angles: document.getElementById('hand-model').dataset.angles,
  joints: document.querySelectorAll('#hand-model circle.joint').length,
  stream: document.getElementById('stream-state').dataset.state,
  safe: document.getElementById('banner').dataset.safe,
  traces: document.querySelectorAll('#traces polyline').length,
  p50: document.getElementById('lat-total-p50').textContent,
})"""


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


def view_in_browser(bundle, tmp, screenshot, seconds=3.0, width=1280, height=1000):
    """Run the daemon with --view and Chromium on its page; two reads and a screenshot."""
    port = free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    daemon = subprocess.Popen([sys.executable, "-m", "edge.cli", "run", "--bundle", str(bundle),
                               "--source", "synthetic", "--view", f"127.0.0.1:{port}",
                               "--duration", "60"], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, env=env)
    try:
        url = f"http://127.0.0.1:{port}/"
        wait_for(lambda: get_json(url + "state.json")["predictions"] > 0, 30,
                 "the daemon's first prediction")
        with chromium(url, tmp, width, height) as dt:
            def page_with_data():
                text = dt.evaluate(READ_PAGE)
                state = json.loads(text) if text else None
                return state if state and state["messages"] >= 2 else None

            first = wait_for(page_with_data, 20, "the page's first data")
            time.sleep(seconds)
            second = json.loads(dt.evaluate(READ_PAGE))
            dt.call("Emulation.setDeviceMetricsOverride", width=width, height=height,
                    deviceScaleFactor=1, mobile=False)
            shot = base64.b64decode(dt.call("Page.captureScreenshot", format="png")["data"])
        Path(screenshot).write_bytes(shot)
        return first, second, shot
    finally:
        daemon.terminate()
        try:
            daemon.wait(timeout=10)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.wait()


def test_page_draws_and_updates_in_chromium(tiny_bundle, tmp_path):
    shot_path = tmp_path / "view.png"
    first, second, shot = view_in_browser(tiny_bundle / "bundle", tmp_path, shot_path)
    # drawn: 15 joints (5 fingers x 3) from 15 angles, traces, a latency figure
    assert first["joints"] == 15 and len(first["angles"].split(",")) == 15
    assert first["traces"] >= 1 and first["p50"] not in ("", "-")
    assert first["stream"] == "streaming" and first["safe"] == "false"
    # updated: the counter and the drawn angles of two reads at different times differ
    assert second["messages"] > first["messages"]
    assert second["predictions"] > first["predictions"] > 0
    assert second["predictions"] > second["first"]
    assert second["angles"] != first["angles"]
    w, h = png_size(shot)
    assert (w, h) == (1280, 1000) and len(shot) > 20_000  # a drawn page, not a blank one


READ_HAND = """JSON.stringify({
  messages: +document.body.dataset.messages,
  present: document.getElementById('hand-model').dataset.presentAngles,
  fingers: document.querySelectorAll('#hand-model polyline.present').length,
  bones: document.querySelectorAll('#hand-model polyline.bone').length,
  legend: !document.getElementById('present-legend').hidden,
  status: document.getElementById('hand-status').textContent,
  shown: !document.getElementById('hand-status').hidden,
  answering: document.getElementById('hand-status').dataset.answering,
})"""


def test_page_draws_the_hands_own_report(tmp_path):
    """The hand's report (answering, state, the present pose over the commanded one), from a
    view of a snapshot the test sets, and its change from answering to not answering."""
    from edge.view.server import ViewServer

    joints = [f"J{k}" for k in range(15)]
    present = [150.0 - 2 * k for k in range(12)] + [None, None, None]  # no pinky reported
    hand = {"protocol": 2, "answering": True, "state": "tracking", "present_deg": present,
            "unanswered": 1, "answer_timeouts": 0, "last_answer_age_s": 0.02, "connected": True}
    snap = {"mode": "run", "joints": joints, "predictions": 1, "stream": "streaming",
            "safe_pose": False, "stale": False, "hand": hand,
            "hands": {"model": [160.0] * 15, "present": present}}
    v = ViewServer(("127.0.0.1", 0), lambda: json.loads(json.dumps(snap))).start()
    try:
        with chromium(v.url, tmp_path) as dt:
            def read(check):
                text = dt.evaluate(READ_HAND)
                got = json.loads(text) if text else None
                return got if got and got["messages"] >= 1 and check(got) else None

            first = wait_for(lambda: read(lambda g: g["answering"] == "true"), 20,
                             "the hand's report drawn")
            hand.update(answering=False, state="failsafe", answer_timeouts=4)
            second = wait_for(lambda: read(lambda g: g["answering"] == "false"), 20,
                              "the hand's report updated")
    finally:
        v.close()
    # four fingers of present pose over the five commanded ones, their angles as sent
    assert first["bones"] == 5 and first["fingers"] == 4 and first["legend"] and first["shown"]
    assert first["present"].split(",")[:2] == ["150.0", "148.0"]
    assert first["present"].split(",")[12:] == ["", "", ""]
    assert first["status"].startswith("hand (protocol 2): answering, state tracking")
    assert "1 unanswered, 0 timeouts" in first["status"]
    assert "NOT ANSWERING" in second["status"] and "state failsafe" in second["status"]
    assert "4 timeouts" in second["status"]
