"""Lab Streaming Layer out and in, on loopback (docs/lsl.md).

The outlet sink round trip (values and stamps exact), the daemon's angle stream read by an
independent inlet with its timestamps aligned to the EMG stream the test itself sends, a
source stream that stops and comes back, and the refusals: the missing package, bad
``lsl`` strings, ``also`` in ``check`` = ``run``.
"""

import logging
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest

from edge.bundle import load_bundle
from edge.cli import main as edge_main
from edge.config import load_config
from edge.daemon import Daemon
from edge.endpoints.build import open_observer, open_sink, parse_source, source_shape
from edge.errors import UserError
from edge.model import Model
from edge.sinks import ResilientSink, SampleClock
from edge.sinks.lsl import DEFAULT_NAME, LslOutlet, source_id
from edge.sources import SourceError
from edge.sources.lsl import MISSING, LslSource, unit_factor
from edge.synthetic import SyntheticSubject

lsl = pytest.importorskip("mne_lsl.lsl")
FS = 500.0


def unique(prefix):
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def inlet_for(name, flags=None):
    found = lsl.resolve_streams(timeout=5.0, name=name)
    assert found, f"stream {name} not found on loopback"
    inlet = lsl.StreamInlet(found[0], processing_flags=flags)
    inlet.open_stream(timeout=5.0)
    return inlet, inlet.get_sinfo(timeout=5.0)  # the full description, as a receiver sees it


def pull_all(inlet, settle=0.3):
    """Everything the inlet holds after ``settle`` s without new samples."""
    data, stamps = [], []
    quiet_since = time.monotonic()
    while time.monotonic() - quiet_since < settle:
        d, t = inlet.pull_chunk(timeout=0.05)
        if len(t):
            data.append(np.array(d))  # a copy: mne-lsl reuses its buffer
            stamps.append(np.array(t))
            quiet_since = time.monotonic()
    if not data:
        return np.zeros((0, 0)), np.zeros(0)
    return np.concatenate(data), np.concatenate(stamps)


class Recorder:
    """A hand stand-in: what the daemon sends, in order."""

    name = "recorder"

    def __init__(self):
        self.events = []

    def open(self):
        pass

    def write(self, t, angles):
        self.events.append(("angles", time.monotonic(), int(t), np.array(angles)))

    def safe_pose(self):
        self.events.append(("safe", time.monotonic(), None, None))

    def close(self):
        self.events.append(("close", time.monotonic(), None, None))

    def angles(self):
        return [e for e in self.events if e[0] == "angles"]


def wait_until(predicate, timeout=30.0):
    """Poll until ``predicate()`` holds (True) or ``timeout`` seconds pass (False)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


class EmgSender:
    """An EMG outlet fed from the synthetic generator, with explicit per-sample stamps:
    sample k of the run is stamped ``t0 + k / FS`` (k counts across outlets)."""

    def __init__(self, name, t0, units="microvolts", n_channels=8, fs=FS):
        self.name, self.t0, self.fs = name, t0, fs
        self.units, self.n_channels = units, n_channels
        self.gen = SyntheticSubject(3, 1, FS)
        self.k = 0
        self.outlet = None

    def open(self):
        info = lsl.StreamInfo(self.name, "EMG", self.n_channels, self.fs, "float32",
                              "test-emg-sender")
        info.set_channel_units(self.units)
        self.outlet = lsl.StreamOutlet(info, chunk_size=25)

    def close(self):
        self.outlet = None

    def push(self, n, chunk=25, speed=2.0, scale=1.0, until=None):
        """``n`` samples in chunks, ``speed`` times faster than real time; with ``until``,
        stop early once ``until()`` is true (a wait on what the test sees, not on time)."""
        assert self.outlet.wait_for_consumers(timeout=10.0), "the daemon never connected"
        for _ in range(n // chunk):
            if until is not None and until():
                return
            emg, _, _ = self.gen.generate(chunk)
            stamps = self.t0 + (self.k + np.arange(chunk)) / FS
            self.outlet.push_chunk(np.ascontiguousarray(emg[: self.n_channels].T * scale,
                                                        dtype=np.float32), stamps)
            self.k += chunk
            time.sleep(chunk / FS / speed)

    def skip(self, n):
        self.k += n  # samples "lost" between two outlets: the stamps jump

    def stamp(self, k):
        return self.t0 + k / FS


@pytest.fixture(scope="module")
def loaded(tiny_bundle):
    bundle = load_bundle(tiny_bundle / "bundle")
    return bundle, Model(bundle)


def lsl_config(source, also=None, **extra):
    cfg = load_config(None, {"rate_hz": 10, "source": source, "also": also})
    cfg.lsl.resolve_s = 0.3
    cfg.stream.reconnect_min_s = 0.05
    cfg.stream.reconnect_max_s = 0.2
    cfg.monitor.summary_every_s = 0
    for k, v in extra.items():
        setattr(cfg, k, v)
    return cfg


def start(daemon):
    th = threading.Thread(target=daemon.run, name="daemon-under-test", daemon=True)
    th.start()
    return th


# ------------------------------------------------------------------ outlet round trip
def test_outlet_to_inlet_round_trip_is_exact_in_values_and_stamps(loaded):
    bundle, _ = loaded
    name = unique("rt-angles")
    clock = SampleClock(FS)
    sink = LslOutlet(name, bundle.joints.names, rate_hz=20.0, clock=clock)
    sink.open()
    try:
        inlet, info = inlet_for(name)
        rng = np.random.default_rng(0)
        stamps = 1000.0 + np.arange(100) / FS  # the source's own stamps of samples 50..149
        clock.chunk(50, 100, time.perf_counter(), stamps)
        ts = [60, 99, 149]
        sent = rng.uniform(-90, 180, size=(len(ts), bundle.n_joints))
        for t, a in zip(ts, sent, strict=True):
            sink.write(t, a)
        sink.safe_pose()  # writes nothing
        got, got_ts = pull_all(inlet)
    finally:
        sink.close()
    assert got.shape == (len(ts), bundle.n_joints)
    np.testing.assert_array_equal(got, sent.astype(np.float32))
    np.testing.assert_array_equal(got_ts, stamps[np.asarray(ts) - 50])
    # the stream's description
    assert info.stype == "Angles" and info.sfreq == 20.0 and info.dtype == np.float32
    assert info.get_channel_names() == list(bundle.joints.names)
    assert info.get_channel_units() == ["degrees"] * bundle.n_joints
    assert info.source_id == source_id(name) == sink.source_id  # stable for the device


def test_source_id_is_stable_per_device_and_name():
    assert source_id("a", device="pi-1") == source_id("a", device="pi-1")
    assert source_id("a", device="pi-1") != source_id("a", device="pi-2")
    assert source_id("a", device="pi-1") != source_id("b", device="pi-1")


def test_sample_clock_without_source_stamps_backdates_from_the_arrival():
    clock = SampleClock(FS)
    assert clock.stamp(3) is None
    clock.offset = 100.0
    clock.chunk(1000, 25, 5.0, None)  # samples 1000..1024, the last arrived at 5.0 s
    assert clock.stamp(1024) == pytest.approx(105.0)
    assert clock.stamp(1000) == pytest.approx(105.0 - 24 / FS)
    clock.calibrate(time.perf_counter)
    assert abs(clock.offset) < 1e-3


# ------------------------------------------------------------------ inlet source
def test_lsl_source_reads_stamps_converts_units_and_checks_the_bundle(loaded):
    bundle, _ = loaded
    name = unique("src-mv")
    sender = EmgSender(name, t0=lsl.local_clock(), units="millivolts")
    sender.open()
    src = LslSource(name, resolve_s=2.0)
    src.expect(bundle.spec.fs, bundle.spec.n_channels, bundle.check_source)
    src.start()
    try:
        gen = SyntheticSubject(3, 1, FS)
        expected, _, _ = gen.generate(100)
        sender.push(100, speed=10)
        chunks, stamps = [], []
        deadline = time.monotonic() + 3
        while sum(c.shape[1] for c in chunks) < 100 and time.monotonic() < deadline:
            c = src.read()
            if c.shape[1]:
                chunks.append(c)
                stamps.append(src.stamps)
    finally:
        src.stop()
        sender.close()
    emg = np.concatenate(chunks, axis=1)
    # millivolts on the wire -> µV (x1000) in the pipeline
    np.testing.assert_allclose(emg, expected.astype(np.float32) * 1000.0, rtol=1e-6)
    ts = np.concatenate(stamps)
    # clock synchronisation on loopback: the stamps are the sender's, to well under 1 ms
    assert np.abs(ts - sender.stamp(np.arange(100))).max() < 1e-3
    assert not src.take_gap()


def test_lsl_source_refuses_a_stream_that_does_not_fit_the_bundle(loaded):
    bundle, _ = loaded
    name = unique("src-4ch")
    sender = EmgSender(name, t0=0.0, n_channels=4)
    sender.open()
    src = LslSource(name, resolve_s=2.0)
    src.expect(bundle.spec.fs, bundle.spec.n_channels, bundle.check_source)
    with pytest.raises(SourceError, match=r"expects 8 EMG channels, the source gives 4"):
        src.start()
    sender.close()


def test_no_stream_of_that_name_is_a_source_error_for_the_retry():
    src = LslSource(unique("nobody"), resolve_s=0.2)
    with pytest.raises(SourceError, match=r"no LSL stream named 'nobody-\w+' on the network"):
        src.start()


def test_unit_factors():
    assert unit_factor(None) == 1.0
    assert unit_factor(["microvolts"] * 8) == 1.0
    assert unit_factor(["mV"] * 8) == 1e3
    assert unit_factor(["volts"] * 8) == 1e6
    with pytest.raises(ValueError, match="not one unit of voltage"):
        unit_factor(["degrees"] * 8)
    with pytest.raises(ValueError, match="not one unit of voltage"):
        unit_factor(["mV", "uV"])


# ------------------------------------------------------------------ the daemon
def test_daemon_angle_stream_is_stamped_with_the_emg_stamps(loaded, caplog):
    """An LSL EMG source in, the angles out on LSL beside a hand; an independent inlet reads
    the angles: each sample's stamp minus the EMG stamp of its sample index t."""
    bundle, model = loaded
    emg_name, ang_name = unique("emg"), unique("angles")
    sender = EmgSender(emg_name, t0=lsl.local_clock())
    sender.open()
    hand = Recorder()
    d = Daemon(lsl_config(f"lsl:{emg_name}", [f"lsl:{ang_name}"]), bundle, model, sink=hand)
    th = start(d)
    try:
        inlet, info = inlet_for(ang_name)
        sender.push(2000, speed=2.0)  # 4 s of signal in 2 s
        got, got_ts = pull_all(inlet, settle=0.5)
    finally:
        d.request_stop()
        th.join(5)
        sender.close()
    sent = hand.angles()
    # chunks the inlet took in a burst (those pushed before its subscription) make stale
    # predictions that are not sent
    assert len(sent) >= 10 and len(sent) + d.monitor.stale_predictions >= 20
    assert len(got) == len(sent)
    # the same guarded angles as the hand, exactly (float32)
    np.testing.assert_array_equal(got, np.stack([e[3] for e in sent]).astype(np.float32))
    t = np.asarray([e[2] for e in sent])
    # the daemon's sample 0 is the first sample its inlet received: the sender may have
    # pushed a few chunks before the inlet's subscription took them
    k0 = round((d.source.first_stamp - sender.t0) * FS)
    assert 0 <= k0 < 1000
    err = got_ts - sender.stamp(t + k0)
    print(f"LSL source -> angles: {len(t)} samples, timestamp alignment error "
          f"max {1e3 * np.abs(err).max():.4f} ms, median {1e3 * np.median(np.abs(err)):.4f} ms")
    assert np.abs(err).max() < 1e-3  # loopback clock sync: microseconds
    assert info.sfreq == 10.0 and info.n_channels == bundle.n_joints


def test_daemon_angle_stream_from_a_non_lsl_source_is_stamped_from_the_arrival(loaded):
    bundle, model = loaded
    ang_name = unique("angles-syn")
    hand = Recorder()
    d = Daemon(lsl_config("synthetic", [f"lsl:{ang_name}"]), bundle, model, sink=hand)
    t_start = lsl.local_clock()
    th = start(d)
    data, stamps = [], []
    try:
        inlet, _ = inlet_for(ang_name)
        until = time.monotonic() + 2.5
        while time.monotonic() < until:
            x, ts = inlet.pull_chunk(timeout=0.05)
            if len(ts):
                data.append(np.array(x))
                stamps.append(np.array(ts))
    finally:
        d.request_stop()
        th.join(5)
    got, got_ts = np.concatenate(data), np.concatenate(stamps)
    sent = np.stack([e[3] for e in hand.angles()]).astype(np.float32)
    t_all = np.asarray([e[2] for e in hand.angles()])
    first = next(j for j in range(len(sent)) if np.array_equal(sent[j], got[0]))
    np.testing.assert_array_equal(got, sent[first : first + len(got)])
    t = t_all[first : first + len(got)]
    assert len(t) >= 5
    # stamps follow the sample index (not the push time): consecutive predictions are
    # step / fs apart, up to the jitter of the chunks' arrival (20 ms chunks)
    np.testing.assert_allclose(np.diff(got_ts), np.diff(t) / FS, atol=0.05)
    # and sit near the sample's arrival: the synthetic source is paced from its start
    assert np.abs(got_ts - (t_start + t / FS)).max() < 0.5


def test_source_stream_that_stops_and_comes_back(loaded, caplog):
    bundle, model = loaded
    emg_name = unique("emg-gap")
    sender = EmgSender(emg_name, t0=lsl.local_clock())
    sender.open()
    hand = Recorder()
    d = Daemon(lsl_config(f"lsl:{emg_name}"), bundle, model, sink=hand)
    caplog.set_level(logging.INFO)
    th = start(d)
    try:
        # real time until the hand has 5 targets (predictions start after 1.2 s of signal),
        # however slowly a busy machine gets there
        sender.push(60 * int(FS), speed=1.0, until=lambda: len(hand.angles()) >= 5)
        t_gone = time.monotonic()
        sender.close()  # the sending program goes away
        assert wait_until(lambda: d.monitor.stalls >= 1 and
                          any(e[0] == "safe" and e[1] > t_gone for e in hand.events),
                          timeout=30)
        time.sleep(max(0.0, t_gone + 1.0 - time.monotonic()))  # gone for at least 1 s
        assert th.is_alive(), "the daemon ended when the stream stopped"
        sender.skip(500)  # its clock ran on while it was gone
        sender.open()  # and it comes back under the same name
        n_back = len(hand.angles())
        sender.push(60 * int(FS), speed=1.0, until=lambda: len(hand.angles()) >= n_back + 5)
    finally:
        d.request_stop()
        th.join(5)
        sender.close()
    safe = [e for e in hand.events if e[0] == "safe"]
    before = [e for e in hand.angles() if e[1] < t_gone]
    after = [e for e in hand.angles() if e[1] > t_gone + 1.0]
    print(f"stop and come back: {len(before)} predictions before, {len(after)} after, "
          f"{d.monitor.stalls} stall(s), {d.source.inlets} inlets, "
          f"{d.monitor.dropped_samples} samples counted lost")
    assert len(before) >= 5 and len(after) >= 5
    gone = [e for e in safe if e[1] > t_gone]
    assert gone and gone[0][1] < t_gone + 5.0  # the hand went safe in the gap
    assert all(not (t_gone + 0.3 < e[1] < gone[0][1]) for e in hand.angles())
    assert d.monitor.stalls >= 1 and d.source.inlets >= 2
    assert d.monitor.dropped_samples >= 400  # the gap was marked, not joined
    assert after[0][2] > before[-1][2]
    assert "stream stalled" in caplog.text and "stream back" in caplog.text


def test_a_failing_observer_never_reaches_the_hand(loaded, caplog):
    bundle, model = loaded
    hand = Recorder()
    d = Daemon(lsl_config("synthetic", ["stdout"]), bundle, model, sink=hand)

    class Broken:
        name = "broken"

        def open(self):
            pass

        def write(self, t, angles):
            raise OSError("receiver gone")

        def close(self):
            pass

    d.observers.sinks[0].sink = Broken()
    assert d.run(duration_s=1.8) == 0
    assert len(hand.angles()) >= 3
    assert d.observers.errors >= 1
    assert "observer sink stdout: write failed (receiver gone)" in caplog.text


# ------------------------------------------------------------------ refusals
def test_without_mne_lsl_every_lsl_use_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "mne_lsl", None)
    for build in (lambda: parse_source("lsl:emg"), lambda: open_sink("lsl"),
                  lambda: open_sink("lsl:x"), lambda: open_observer("lsl")):
        with pytest.raises(UserError) as info:
            build()
        assert str(info.value) == MISSING
    open_observer("stdout")  # what needs no LSL still works


def test_without_mne_lsl_the_cli_says_it_in_one_line(tiny_bundle, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"bundle: {tiny_bundle / 'bundle'}\nalso: [lsl]\n")
    code = ("import sys; sys.modules['mne_lsl'] = None; from edge.cli import main; "
            f"sys.exit(main(['check', '--config', {str(cfg)!r}]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr
    assert lines[0].endswith(MISSING)


def test_lsl_strings_do_not_import_mne_lsl_or_touch_the_network():
    code = ("import sys; from edge.endpoints.build import parse_source, source_shape; "
            "from edge.endpoints.build import open_observer, open_sink; "
            "assert source_shape('lsl:emg') is None; open_sink('lsl'); open_observer('lsl:x'); "
            "print([m for m in ('mne_lsl', 'mne') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("text,fragment", [
    ("lsl:", "give the LSL stream's name"),
    ("lsl: emg", "without surrounding spaces"),
])
def test_bad_lsl_source_strings(text, fragment):
    with pytest.raises(UserError, match=fragment):
        parse_source(text)


def test_lsl_source_and_sink_strings():
    assert parse_source("lsl:armband") == ("lsl", "armband")
    assert source_shape("lsl:armband") is None  # known once resolved
    assert open_sink("lsl").stream_name == DEFAULT_NAME
    assert open_sink("lsl:vr-hand").stream_name == "vr-hand"
    with pytest.raises(UserError, match="give the stream a name"):
        open_sink("lsl:")
    assert isinstance(ResilientSink(open_sink("lsl")).sink, LslOutlet)


# (id, YAML body, fragment): refused by check and by run with the same one line
ALSO_CASES = [
    ("also-hand", "also: ['serial:/dev/ttyUSB0']\n",
     "also 'serial:/dev/ttyUSB0' is not an observer output; use lsl[:NAME] or stdout"),
    ("also-unknown", "also: [bogus]\n", "also 'bogus' is not an observer output"),
    ("also-not-a-list", "also: lsl\n", "config key 'also' must be a list or null, got 'lsl'"),
    ("also-number", "also: [3]\n", "also: each entry must be a string"),
    ("also-empty-name", "also: ['lsl:']\n", "give the stream a name"),
    ("source-empty-name", "source: 'lsl:'\n", "give the LSL stream's name"),
    ("hand-blank-name", "hand: 'lsl: x'\n", "give the stream a name"),
    ("resolve-zero", "lsl:\n  resolve_s: 0\n", "config key 'lsl.resolve_s' must be > 0"),
]


@pytest.mark.parametrize("body,fragment", [c[1:] for c in ALSO_CASES],
                         ids=[c[0] for c in ALSO_CASES])
def test_check_and_run_refuse_lsl_and_also_alike(tmp_path, capsys, tiny_bundle, body,
                                                 fragment):
    path = tmp_path / "config.yaml"
    path.write_text(f"bundle: {tiny_bundle / 'bundle'}\n" + body)

    def error_lines():
        err = capsys.readouterr().err
        assert "Traceback" not in err
        return [line for line in err.splitlines() if line.startswith("trr-edge: error:")]

    assert edge_main(["check", "--config", str(path)]) == 1
    check_err = error_lines()
    assert len(check_err) == 1 and fragment in check_err[0], check_err
    assert edge_main(["run", "--config", str(path), "--duration", "0.2"]) == 1
    assert error_lines() == check_err


def test_also_flag_is_repeatable_and_checked(tiny_bundle, capsys):
    bundle = str(tiny_bundle / "bundle")
    assert edge_main(["run", "--bundle", bundle, "--also", "stdout", "--also", "leap:/dev/x",
                      "--duration", "0.2"]) == 1
    assert "also 'leap:/dev/x' is not an observer output" in capsys.readouterr().err


def test_daemon_built_in_code_refuses_a_bad_also(loaded):
    bundle, model = loaded
    cfg = lsl_config("synthetic")
    cfg.also = ["none"]
    with pytest.raises(UserError, match="also 'none' is not an observer output"):
        Daemon(cfg, bundle, model, sink=Recorder())
