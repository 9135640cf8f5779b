"""The live view in a real browser: headless Chromium loads the page from a running
``trr-edge run --view`` and the test reads back, over the DevTools protocol, that the drawn
angles and the counters update, then takes a screenshot.

Needs the Debian package ``chromium`` (``/usr/bin/chromium``); skipped, saying so, without it.
The DevTools websocket is spoken by the few lines of :class:`viewkit.DevTools` (the standard
library has no websocket client).
"""

import base64
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from viewkit import CHROMIUM, chromium, free_port, get_json, png_size, wait_for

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
  history: +document.body.dataset.history,
})"""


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
    assert first["history"] > 0  # the traces began with the server's past angles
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
