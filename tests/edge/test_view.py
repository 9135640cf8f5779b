"""The live view (edge/view): its address check, the bounded read-only server, the daemon's
snapshot, and that a viewer (reading, or stalled) costs the processing loop nothing."""

import json
import logging
import socket
import threading
import time
import urllib.error
import urllib.request

import pytest
from viewkit import Snap

from edge.bundle import load_bundle
from edge.cli import main as edge_main
from edge.config import load_config
from edge.daemon import Daemon
from edge.errors import UserError
from edge.model import Model
from edge.sinks import NullSink
from edge.sources.synthetic import SyntheticSource
from edge.view.address import parse_view
from edge.view.server import ViewServer


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def raw(port, data, read=65536, timeout=3.0):
    """Send raw bytes, return the response head line and the whole response."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(data)
        out = b""
        try:
            while len(out) < read:
                b = s.recv(65536)
                if not b:
                    break
                out += b
        except TimeoutError:
            pass
    return out.split(b"\r\n", 1)[0].decode(), out


def status(port, path, method="GET", headers=None):
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", method=method,
                                 headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=3) as r:
            return r.status, r.read(), r.headers
    except urllib.error.HTTPError as e:
        return e.code, e.read(), e.headers


def sse(port, seconds, path="/events"):
    """The JSON messages of a stream read for ``seconds``."""
    msgs, buf = [], b""
    with socket.create_connection(("127.0.0.1", port), timeout=1.0) as s:
        s.sendall(f"GET {path} HTTP/1.0\r\n\r\n".encode())
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                b = s.recv(65536)
            except TimeoutError:
                continue
            if not b:
                break
            buf += b
            while b"\n\n" in buf:
                block, buf = buf.split(b"\n\n", 1)
                for line in block.split(b"\n"):
                    if line.startswith(b"data: "):
                        msgs.append(json.loads(line[6:]))
    return msgs


# ----------------------------------------------------------------------------- the address


@pytest.mark.parametrize("value, want", [
    (8080, ("127.0.0.1", 8080, False)), ("8080", ("127.0.0.1", 8080, False)),
    ("0.0.0.0:80", ("0.0.0.0", 80, True)), ("localhost:9", ("localhost", 9, True)),
    ("[::1]:8080", ("::1", 8080, True)), (None, None)])
def test_view_addresses_accepted(value, want):
    assert parse_view(value) == want


@pytest.mark.parametrize("value, words", [
    (0, "port 0 is outside 1-65535"), (65536, "port 65536 is outside 1-65535"),
    ("abc", "the port 'abc' is not a number"), ("example.com:80", "not a literal IP"),
    ("::1:80", "IPv6 address in brackets"), ("", "view is empty"), (True, "port number"),
    ("1.2.3.4:", "is not a number")])
def test_view_addresses_refused_with_the_forms(value, words):
    with pytest.raises(UserError, match="view") as e:
        parse_view(value, "config x")
    assert words in str(e.value) and str(e.value).startswith("config x: ")


@pytest.mark.parametrize("body, words", [
    ("view: 0\n", "port 0 is outside 1-65535"),
    ("view: 'web:80'\n", "host 'web' is not a literal IP"),
    ("view: [8080]\n", "config key 'view' must be an integer or a string or null"),
    ("view: 8080.5\n", "config key 'view' must be an integer or a string or null")])
def test_check_and_run_refuse_the_same_view(tmp_path, capsys, tiny_bundle, body, words):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(body)
    bundle = str(tiny_bundle / "bundle")
    for argv in (["check", "--config", str(cfg), "--bundle", bundle],
                 ["run", "--config", str(cfg), "--bundle", bundle, "--duration", "0.2"]):
        assert edge_main(argv) == 1
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_config_view_forms_load(tmp_path):
    for body, want in (("view: 8080\n", 8080), ("view: '0.0.0.0:8080'\n", "0.0.0.0:8080"),
                       ("view: null\n", None)):
        (tmp_path / "c.yaml").write_text(body)
        assert load_config(tmp_path / "c.yaml").view == want


# ----------------------------------------------------------------------------- the server


def test_page_files_and_state(server):
    v = server()
    code, body, h = status(v.port, "/")
    assert code == 200 and b"/static/app.js" in body and h["Content-Type"].startswith("text/html")
    assert "default-src 'self'" in h["Content-Security-Policy"]
    for name in ("app.js", "style.css", "index.html"):
        code, body, _ = status(v.port, f"/static/{name}")
        assert code == 200 and body == v.files[name]
    # every file the page loads is one the package ships: nothing from elsewhere
    for text in v.files.values():
        assert b"http://" not in text.replace(b"http://www.w3.org/2000/svg", b"")
        assert b"https://" not in text
    code, body, h = status(v.port, "/state.json")
    state = json.loads(body)
    assert code == 200 and h["Content-Type"] == "application/json"
    assert state["nan"] is None  # JSON has no NaN: null


def test_unknown_paths_and_listing_are_404(server):
    v = server()
    for path in ("/nope", "/static/", "/static", "/static/missing.js", "/state.json/x",
                 "/events/x", "/index.html"):
        assert status(v.port, path)[0] == 404, path


@pytest.mark.parametrize("path", [
    "/static/../../etc/passwd", "/static/..%2f..%2fetc%2fpasswd",
    "/static/%2e%2e/%2e%2e/etc/passwd", "/static/....//....//etc/passwd",
    "/../../../../etc/passwd", "/static/%252e%252e/etc/passwd", "/static//etc/passwd",
    "/static/app.js/../../../etc/passwd", "//etc/passwd"])
def test_traversal_is_refused(server, path):
    v = server()
    head, out = raw(v.port, f"GET {path} HTTP/1.0\r\n\r\n".encode())
    assert head.split()[1] == "404" and b"root:" not in out


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE"])
def test_only_get_and_head(server, method):
    v = server()
    head, out = raw(v.port, f"{method} /state.json HTTP/1.0\r\nContent-Length: 2\r\n\r\n{{}}"
                    .encode())
    assert head.split()[1] == "405" and b"Allow: GET, HEAD" in out
    code, body, _ = status(v.port, "/state.json", method="HEAD")
    assert code == 200 and body == b""


def test_oversized_request_line_and_headers(server):
    v = server()
    head, _ = raw(v.port, b"GET /" + b"a" * 5000 + b" HTTP/1.0\r\n\r\n")
    assert head.split()[1] == "414"
    head, _ = raw(v.port, b"GET / HTTP/1.0\r\n" + b"X-A: " + b"b" * 9000 + b"\r\n\r\n")
    assert head.split()[1] == "431"
    head, _ = raw(v.port, b"GET / HTTP/1.0\r\n" + b"X-A: 1\r\n" * 60 + b"\r\n")
    assert head.split()[1] == "431"


def test_request_rate_is_bounded_per_client(server):
    v = server(requests_per_s=2, burst=5)
    codes = [status(v.port, "/state.json")[0] for _ in range(12)]
    assert codes[:5] == [200] * 5 and 429 in codes[5:]


def test_stream_clients_are_bounded(server):
    v = server(max_streams=2)
    socks = []
    try:
        for _ in range(2):
            s = socket.create_connection(("127.0.0.1", v.port), timeout=2)
            s.sendall(b"GET /events HTTP/1.0\r\n\r\n")
            assert s.recv(100).startswith(b"HTTP/1.0 200")
            socks.append(s)
        head, _ = raw(v.port, b"GET /events HTTP/1.0\r\n\r\n")
        assert head.split()[1] == "503"
    finally:
        for s in socks:
            s.close()
    # the slots come back when the clients leave
    deadline = time.monotonic() + 3
    while v.stream_clients and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(sse(v.port, 0.4)) >= 1


def test_messages_arrive_at_the_view_rate(server):
    snap = Snap()
    v = server(rate_hz=10, snapshot=snap)
    msgs = sse(v.port, 1.5)
    assert 10 <= len(msgs) <= 18  # 10 Hz for 1.5 s (a first message at once)
    assert [m["n"] for m in msgs] == sorted({m["n"] for m in msgs})  # fresh ones, in order
    # two readers at once do not make the snapshot be built more often than the rate
    calls = snap.calls
    t = threading.Thread(target=sse, args=(v.port, 1.0))
    t.start()
    sse(v.port, 1.0)
    t.join()
    assert snap.calls - calls <= 14


def test_a_client_that_stops_reading_is_dropped_not_queued(server):
    v = server(rate_hz=50, send_timeout_s=0.3, snapshot=Snap(pad=60000))
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", v.port))
    s.sendall(b"GET /events HTTP/1.0\r\n\r\n")  # and never read
    deadline = time.monotonic() + 8
    while v.clients_dropped == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    s.close()
    assert v.clients_dropped == 1 and v.stream_clients == 0


def test_non_loopback_host_warns(caplog):
    with caplog.at_level(logging.WARNING, logger="edge.view.server"):
        v = ViewServer(("0.0.0.0", 0), Snap()).start()
        v.close()
        assert "anyone on the network" in caplog.text
        caplog.clear()
        v = ViewServer(("127.0.0.1", 0), Snap()).start()
        v.close()
        assert "anyone on the network" not in caplog.text


def test_port_in_use_is_a_user_error(capsys, tiny_bundle):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(UserError, match=f"view port {port} on 127.0.0.1 is in use.*--view"):
            ViewServer(port, Snap()).start()
        rc = edge_main(["run", "--bundle", str(tiny_bundle / "bundle"), "--source",
                        "synthetic", "--duration", "1", "--view", str(port)])
        err = capsys.readouterr().err
        assert rc == 1 and f"view port {port}" in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- the daemon


@pytest.fixture(scope="module")
def loaded(tiny_bundle):
    bundle = load_bundle(tiny_bundle / "bundle")
    return bundle, Model(bundle)


def run_daemon(loaded, seconds, rate=10, view=None, during=None):
    cfg = load_config(None, {"rate_hz": rate, "view": view})
    cfg.monitor.summary_every_s = 0
    bundle, model = loaded
    d = Daemon(cfg, bundle, model, source=SyntheticSource(seed=9))
    t = threading.Thread(target=d.run, args=(seconds,))
    t.start()
    try:
        if during is not None:
            during(d)
    finally:
        t.join()
    return d


def test_state_json_follows_the_daemon(loaded):
    port = free_port()
    seen = []

    def during(d):
        deadline = time.monotonic() + 6
        while time.monotonic() < deadline and len(seen) < 2:
            s = json.loads(status(port, "/state.json")[1])
            if s["predictions"] > 0 and (not seen or s["predictions"] > seen[-1]["predictions"]):
                seen.append(s)
            time.sleep(0.3)

    d = run_daemon(loaded, 4.5, view=f"127.0.0.1:{port}", during=during)
    assert len(seen) == 2
    a, b = seen
    assert b["predictions"] > a["predictions"] and a["hands"]["model"] != b["hands"]["model"]
    assert len(b["hands"]["model"]) == 15 and b["joints"][0] == "Thumb_CMC"
    assert b["stream"] == "streaming" and b["safe_pose"] is False and b["stale"] is False
    assert b["latency"]["total"]["p50"] > 0 and b["rate_hz"] == 10
    assert d.view is not None and d.state == "stopped"
    with pytest.raises(OSError):  # served no longer once the daemon stopped
        socket.create_connection(("127.0.0.1", port), timeout=1).close()


def test_stream_state_and_safe_pose_before_data(loaded):
    from edge.view.state import DaemonState

    cfg = load_config(None, {"rate_hz": 10})
    bundle, model = loaded
    d = Daemon(cfg, bundle, model, source=SyntheticSource(seed=9))
    s = DaemonState(d)()
    assert s["stream"] == "no data" and s["safe_pose"] is True and s["stale"] is True
    assert s["hands"]["model"] is None
    d.samples_received, d.state = 100, "running"
    assert DaemonState(d)()["stream"] == "warming up"
    d.pipeline.last_prediction_time = time.perf_counter() - 5
    assert DaemonState(d)()["stream"] == "stalled"
    d.state = "reconnecting"
    assert DaemonState(d)()["stream"] == "reconnecting"


class AnsweringHand(NullSink):
    """A hand stand-in that answers (protocol v2 style): a sink that drops what it is sent,
    with hand_state()."""

    name = "answering-hand"

    def __init__(self, state):
        self.state = state
        self.calls = 0

    def hand_state(self):
        self.calls += 1
        if isinstance(self.state, Exception):
            raise self.state
        return dict(self.state)


def test_the_hands_own_report_is_in_the_snapshot(loaded):
    from edge.sinks import ResilientSink
    from edge.view.server import _clean
    from edge.view.state import DaemonState

    cfg = load_config(None, {"rate_hz": 10})
    bundle, model = loaded
    d = Daemon(cfg, bundle, model, source=SyntheticSource(seed=9))
    present = [170.0 - 3 * k for k in range(15)]
    present[12:] = [None, None, None]  # a hand that moves no pinky reports none
    report = {"protocol": 2, "answering": True, "state": "tracking", "present_deg": present,
              "unanswered": 1, "answer_timeouts": 3, "last_answer_age_s": 0.02,
              "connected": True, "stale_refused": 0}
    hand = AnsweringHand(report)
    d.sink = ResilientSink(hand)  # the daemon's own wrapper, which forwards hand_state()
    state = DaemonState(d)
    s = state()
    assert hand.calls == 1
    assert s["hand"] == {k: report[k] for k in ("protocol", "answering", "state", "present_deg",
                                                 "unanswered", "answer_timeouts",
                                                 "last_answer_age_s", "connected")}
    assert s["hands"]["present"] == present and s["hands"]["model"] is None
    assert json.loads(json.dumps(_clean(s), allow_nan=False))["hands"]["present"][12] is None
    # not answering: said so; a NaN angle becomes null
    hand.state = dict(report, answering=False, state="failsafe",
                      present_deg=[float("nan")] + present[1:])
    s = state()
    assert s["hand"]["answering"] is False and s["hand"]["state"] == "failsafe"
    assert s["hands"]["present"][0] is None
    # a present pose of another length than the bundle's joints is not drawn
    hand.state = dict(report, protocol="dynamixel", present_deg=[90.0] * 16)
    s = state()
    assert s["hand"]["protocol"] == "dynamixel" and s["hand"]["present_deg"] is None
    assert "present" not in s["hands"]
    # a hand that tells nothing, fails to tell, or has no such method: hand null, no present
    for sink in (ResilientSink(AnsweringHand({})), ResilientSink(AnsweringHand(OSError("x"))),
                 AnsweringHand(RuntimeError("y")), object()):
        d.sink = sink
        s = state()
        assert s["hand"] is None and set(s["hands"]) == {"model"}, sink


def test_a_stalled_viewer_costs_the_loop_no_predictions(loaded):
    """Predictions over a fixed run: with a client that never reads (and one reading at the
    same time), the same count as without a viewer, within a small margin."""
    seconds, rate = 3.0, 50
    alone = run_daemon(loaded, seconds, rate).monitor.predictions
    port = free_port()
    stalled = []

    def during(d):
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.connect(("127.0.0.1", port))
        s.sendall(b"GET /events HTTP/1.0\r\n\r\n")  # never read
        stalled.append(s)
        sse(port, seconds - 1.0)

    d = run_daemon(loaded, seconds, rate, view=f"127.0.0.1:{port}", during=during)
    stalled[0].close()
    viewed = d.monitor.predictions
    assert d.view.messages_sent > 10  # the viewers were served meanwhile
    assert alone > 0.5 * seconds * rate
    assert abs(viewed - alone) <= max(3, 0.03 * alone), (alone, viewed)


# ----------------------------------------------------------------------------- record


def test_record_view_shows_the_camera_hand(tmp_path):
    import numpy as np

    from export.labels.labelling import PacedAngles
    from export.labels.record import record

    t = np.arange(0, 4.0, 1 / 30)
    angles = 120 + 40 * np.sin(t[:, None] * 3 + np.arange(15))  # moving labels
    port = free_port()
    seen = []

    def poll():
        deadline = time.monotonic() + 8
        while time.monotonic() < deadline and len(seen) < 2:
            try:
                s = json.loads(status(port, "/state.json")[1])
            except OSError:
                time.sleep(0.1)
                continue
            if s.get("hands", {}).get("camera") and (not seen or s["frames"] >
                                                     seen[-1]["frames"]):
                seen.append(s)
            time.sleep(0.4)

    th = threading.Thread(target=poll)
    th.start()
    result = record(tmp_path / "s", minutes=3.5 / 60, source="synthetic",
                    labels=PacedAngles(t, angles), progress=lambda *_: None,
                    install_signals=False, view=port)
    th.join()
    assert result.status == "complete" and len(seen) == 2
    a, b = seen
    assert a["mode"] == "record" and set(a["hands"]) == {"camera"}  # no model: one hand
    assert "predictions" not in a and "frame" not in a  # no model; labels without images
    assert len(b["hands"]["camera"]) == 15 and a["hands"]["camera"] != b["hands"]["camera"]
    assert b["emg_samples"] > a["emg_samples"] > 0 and b["stream"] == "streaming"


def test_record_refuses_a_bad_view_before_opening_anything(tmp_path, capsys):
    from export.cli import main as export_main

    rc = export_main(["record", "--out", str(tmp_path / "s"), "--source", "synthetic",
                      "--minutes", "0.05", "--view", "host:80"])
    err = capsys.readouterr().err
    assert rc == 1 and "--view: view 'host:80': host 'host' is not a literal IP" in err
    assert "Traceback" not in err and not (tmp_path / "s" / "recording.fif").exists()
