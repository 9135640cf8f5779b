"""`trr-edge check` refuses exactly what `trr-edge run` cannot run, with the same message.

Every bad input here was once accepted by `check` and then refused or crashed in `run`.
Each case goes through `check`, through `run` (the CLI, with a short --duration) and, for
the settings a program can set on a Config, through `Daemon(...)` construction.
"""

import sys

import pytest

from edge.bundle import load_bundle
from edge.cli import main as edge_main
from edge.config import load_config
from edge.daemon import Daemon
from edge.errors import UserError
from edge.model import Model

# (id, YAML body, expected message fragment); {missing} is a path that does not exist
CASES = [
    ("unknown-source", "source: mindrov\n", "unknown source 'mindrov'; use synthetic"),
    ("missing-playback", "source: playback:{missing}.csv\n",
     "playback file {missing}.csv does not exist; write one with 'trr-edge record-playback"),
    ("missing-replay", "source: replay:{missing}.fif\n",
     "recording {missing}.fif does not exist; give an existing .fif recording"),
    ("safe-pose-length", "guard:\n  safe_pose: [180, 180]\n",
     "guard.safe_pose has 2 angles, the bundle has 15 joints; give 15 angles"),
    ("safe-pose-nan", "guard:\n  safe_pose: [.nan, 180, 180, 180, 180, 180, 180, 180, 180, "
     "180, 180, 180, 180, 180, 180]\n",
     "config key 'guard.safe_pose[0]' must be a finite number, got nan"),
    ("max-speed-zero", "guard:\n  max_speed_dps: 0\n",
     "config key 'guard.max_speed_dps' must be > 0, got 0.0"),
    ("max-speed-negative", "guard:\n  max_speed_dps: -10\n",
     "config key 'guard.max_speed_dps' must be > 0, got -10.0"),
    ("max-speed-nan", "guard:\n  max_speed_dps: .nan\n",
     "config key 'guard.max_speed_dps' must be a finite number, got nan"),
    ("safe-after-zero", "guard:\n  safe_after_ms: 0\n",
     "config key 'guard.safe_after_ms' must be > 0 and <= 86400000, got 0.0"),
    ("heartbeat-zero", "serial:\n  heartbeat_ms: 0\n",
     "config key 'serial.heartbeat_ms' must be > 0 and < 250, got 0.0"),
    ("heartbeat-failsafe", "serial:\n  heartbeat_ms: 250\n",
     "config key 'serial.heartbeat_ms' must be > 0 and < 250, got 250.0"),
    ("baud-negative", "serial:\n  baud: -5\n", "config key 'serial.baud' must be >= 1"),
    ("hand-baud-text", "hand: serial:/dev/null,abc\n",
     "hand 'serial:/dev/null,abc' cannot be used: invalid hand sink 'serial:/dev/null,abc': "
     "baud rate 'abc' is not a positive integer"),
    ("seed-negative", "synthetic:\n  seed: -1\n",
     "config key 'synthetic.seed' must be >= 0"),
    ("leap-unknown-joint", "hand: leap:/dev/null\nleap:\n  mapping:\n    joints:\n"
     "      pinky_pip: {{scale: 1.0}}\n", "unknown LEAP joint 'pinky_pip'; use an id 0..15"),
    ("leap-without-sdk", "hand: leap:/dev/null\n", "pip install 'trr-edge[hand]'"),
    ("rate-nan", "rate_hz: .nan\n", "config key 'rate_hz' must be a finite number, got nan"),
    ("rate-inf", "rate_hz: .inf\n", "config key 'rate_hz' must be a finite number, got inf"),
    ("rate-unservable", "rate_hz: 12.5\n", "rate 12.5 Hz is not available"),
    ("top-level-list", "- rate_hz\n- 10\n", "'the top level' must be a mapping of keys, got list"),
    ("replay-chunk-zero", "replay:\n  chunk: 0\n", "config key 'replay.chunk' must be >= 1"),
    ("synthetic-chunk-zero", "synthetic:\n  chunk_ms: 0\n",
     "config key 'synthetic.chunk_ms' must be > 0 and <= 1000, got 0.0"),
    ("stall-zero", "stream:\n  stall_ms: 0\n", "config key 'stream.stall_ms' must be > 0"),
    ("stall-nan", "stream:\n  stall_ms: .nan\n",
     "config key 'stream.stall_ms' must be a finite number"),
    ("saturation-zero", "stream:\n  saturation_uv: 0\n",
     "config key 'stream.saturation_uv' must be > 0, got 0.0"),
    ("one-euro-d-cutoff", "guard:\n  smoothing: one_euro\n  d_cutoff: 0\n",
     "config key 'guard.d_cutoff' must be > 0, got 0.0"),
    ("one-euro-min-cutoff", "guard:\n  smoothing: one_euro\n  min_cutoff: -1\n",
     "config key 'guard.min_cutoff' must be > 0, got -1.0"),
    ("one-euro-beta", "guard:\n  smoothing: one_euro\n  beta: -0.1\n",
     "config key 'guard.beta' must be >= 0, got -0.1"),
    ("reconnect-min-zero", "stream:\n  reconnect_min_s: 0\n",
     "config key 'stream.reconnect_min_s' must be > 0"),
    ("reconnect-max-zero", "stream:\n  reconnect_max_s: 0\n",
     "config key 'stream.reconnect_max_s' must be > 0"),
    ("reconnect-min-above-max", "stream:\n  reconnect_min_s: 6\n  reconnect_max_s: 2\n",
     "stream.reconnect_min_s (6) is above stream.reconnect_max_s (2)"),
    ("mindrove-timeout", "mindrove:\n  timeout_s: 0\n",
     "config key 'mindrove.timeout_s' must be > 0"),
    ("mindrove-buffer", "mindrove:\n  buffer_samples: 0\n",
     "config key 'mindrove.buffer_samples' must be >= 1"),
    ("mindrove-poll", "mindrove:\n  poll_ms: -5\n", "config key 'mindrove.poll_ms' must be > 0"),
    ("mindrove-modulo", "mindrove:\n  package_modulo: 0\n",
     "config key 'mindrove.package_modulo' must be >= 1"),
    ("monitor-sample", "monitor:\n  sample_every_s: 0\n",
     "config key 'monitor.sample_every_s' must be > 0"),
    ("monitor-summary", "monitor:\n  summary_every_s: -1\n",
     "config key 'monitor.summary_every_s' must be >= 0"),
    ("hand-unknown-kind", "hand: 'servo:/dev/ttyUSB0'\n",
     "unknown hand 'servo:/dev/ttyUSB0'; use one of none, stdout"),
    ("hand-serial-no-port", "hand: 'serial:'\n",
     "hand serial needs a port: --hand serial:/dev/ttyUSB0"),
    ("duration-zero", "duration_s: 0\n", "config key 'duration_s' must be > 0, got 0.0"),
    ("duration-negative", "duration_s: -3\n", "config key 'duration_s' must be > 0"),
    ("duplicate-key", "rate_hz: 10\nrate_hz: 20\n",
     "config key 'rate_hz' appears twice in one mapping"),
    ("alias-bomb", "a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a]\n"
     "c: [*b, *b, *b, *b, *b, *b, *b, *b]\n", "YAML aliases (*a) are not allowed"),
    ("deep-nesting", "leap:\n  mapping: " + "[" * 40 + "]" * 40 + "\n",
     "nests lists or mappings deeper than 20 levels"),
]


@pytest.fixture(scope="module")
def bundle_dir(tiny_bundle):
    return tiny_bundle / "bundle"


def write_case(tmp_path, body, bundle_dir):
    missing = tmp_path / "nope"
    path = tmp_path / "config.yaml"
    text = body.format(missing=missing)
    if not text.startswith("- "):  # the top-level-list case has no room for a bundle key
        text = f"bundle: {bundle_dir}\n" + text
    path.write_text(text)
    return path, missing


def error_lines(err):
    assert "Traceback" not in err
    return [line for line in err.splitlines() if line.startswith("trr-edge: error:")]


@pytest.mark.parametrize("body,fragment", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_check_and_run_refuse_with_one_message(tmp_path, capsys, monkeypatch, bundle_dir,
                                               body, fragment):
    if "trr-edge[hand]" in fragment:
        monkeypatch.setitem(sys.modules, "dynamixel_sdk", None)  # the extra not installed
    path, missing = write_case(tmp_path, body, bundle_dir)
    fragment = fragment.format(missing=missing)
    assert edge_main(["check", "--config", str(path)]) == 1
    check_err = error_lines(capsys.readouterr().err)
    assert len(check_err) == 1 and fragment in check_err[0], check_err
    assert check_err[0].startswith(f"trr-edge: error: config {path}"), check_err
    # --duration would override the file's duration_s (a 0 or negative one ends at once)
    duration = [] if "duration_s" in body else ["--duration", "0.2"]
    assert edge_main(["run", "--config", str(path), *duration]) == 1
    run_err = error_lines(capsys.readouterr().err)
    assert run_err == check_err


def test_top_level_list_is_refused_even_with_a_bundle_flag(tmp_path, capsys, bundle_dir):
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n")
    for cmd in (["check"], ["run", "--duration", "0.2"]):
        assert edge_main([*cmd, "--config", str(path), "--bundle", str(bundle_dir)]) == 1
        assert "'the top level' must be a mapping" in capsys.readouterr().err


def test_check_without_bundle_still_refuses_bundle_independent_errors(tmp_path, capsys):
    path = tmp_path / "c.yaml"
    path.write_text("serial:\n  heartbeat_ms: 300\n")
    assert edge_main(["check", "--config", str(path)]) == 1
    assert "'serial.heartbeat_ms' must be > 0 and < 250" in capsys.readouterr().err
    path.write_text("rate_hz: 20\n")
    assert edge_main(["check", "--config", str(path)]) == 0
    assert "add --bundle DIR" in capsys.readouterr().out


def test_a_huge_config_is_refused_before_it_is_read(tmp_path, capsys, bundle_dir):
    path = tmp_path / "huge.yaml"
    with open(path, "wb") as f:  # sparse: 60 MB that reading would have to page in
        f.truncate(60_000_000)
    assert edge_main(["check", "--config", str(path), "--bundle", str(bundle_dir)]) == 1
    err = capsys.readouterr().err
    # the size reported is the file's, from stat: nothing was read up to the limit
    assert "is larger than 1 MB (60000000 bytes, the limit is 1000000)" in err


@pytest.mark.parametrize("raw,fragment", [
    (b"source: synth\xe9tic\n", "is not UTF-8 text (byte 13: b'\\xe9'); save it as UTF-8"),
    (b"rate_hz: " + b"1" * 1_000_001, "is larger than 1 MB"),
])
def test_bad_bytes_are_refused_by_check_and_run(tmp_path, capsys, bundle_dir, raw, fragment):
    path = tmp_path / "c.yaml"
    path.write_bytes(raw)
    for cmd in (["check"], ["run", "--duration", "0.2"]):
        assert edge_main([*cmd, "--config", str(path), "--bundle", str(bundle_dir)]) == 1
        (line,) = error_lines(capsys.readouterr().err)
        assert fragment in line


# settings a program can set on a Config before building the Daemon itself
DAEMON_CASES = [
    ("source", "mindrov", "unknown source 'mindrov'"),
    ("hand", "servo:/dev/x", "unknown hand 'servo:/dev/x'"),
    ("hand", "serial:/dev/null,abc", "baud rate 'abc' is not a positive integer"),
    ("rate_hz", float("nan"), "config key 'rate_hz' must be a finite number"),
    ("rate_hz", 12.5, "rate 12.5 Hz is not available"),
    ("duration_s", 0.0, "config key 'duration_s' must be > 0"),
    ("guard.safe_pose", [180.0, 180.0], "guard.safe_pose has 2 angles, the bundle has 15"),
    ("guard.max_speed_dps", float("inf"), "'guard.max_speed_dps' must be a finite number"),
    ("guard.d_cutoff", 0.0, "config key 'guard.d_cutoff' must be > 0"),
    ("serial.heartbeat_ms", 0.0, "config key 'serial.heartbeat_ms' must be > 0 and < 250"),
    ("serial.baud", -5, "config key 'serial.baud' must be >= 1"),
    ("synthetic.seed", -1, "config key 'synthetic.seed' must be >= 0"),
    ("stream.stall_ms", 0.0, "config key 'stream.stall_ms' must be > 0"),
    ("stream.saturation_uv", 0.0, "config key 'stream.saturation_uv' must be > 0"),
    ("stream.reconnect_min_s", 9.0, "is above stream.reconnect_max_s"),
    ("replay.chunk", 0, "config key 'replay.chunk' must be >= 1"),
    ("monitor.sample_every_s", 0.0, "config key 'monitor.sample_every_s' must be > 0"),
    ("guard.min_cutoff", True, "config key 'guard.min_cutoff' must be a number"),
]


@pytest.fixture(scope="module")
def loaded(bundle_dir):
    bundle = load_bundle(bundle_dir)
    return bundle, Model(bundle)


@pytest.mark.parametrize("key,value,fragment", DAEMON_CASES,
                         ids=[f"{c[0]}={c[1]!r}" for c in DAEMON_CASES])
def test_daemon_construction_runs_the_same_validation(loaded, key, value, fragment):
    bundle, model = loaded
    cfg = load_config(None)
    *sections, name = key.split(".")
    target = cfg
    for s in sections:
        target = getattr(target, s)
    setattr(target, name, value)
    with pytest.raises(UserError) as ei:
        Daemon(cfg, bundle, model)
    assert fragment in str(ei.value)
    assert str(ei.value).startswith("config (defaults and flags): ")


def test_daemon_with_its_own_source_and_sink_skips_those_strings(loaded):
    """A program that hands the Daemon its own objects is not held to cfg.source/cfg.hand."""
    from edge.sinks import NullSink
    from edge.sources.synthetic import SyntheticSource

    bundle, model = loaded
    cfg = load_config(None)
    cfg.source, cfg.hand = "unused", "unused"
    d = Daemon(cfg, bundle, model, source=SyntheticSource(), sink=NullSink())
    assert d.step == 50


@pytest.mark.parametrize("hand", ["serial:/dev/ttyACM0,57600", "leap:/dev/ttyUSB0"])
def test_check_opens_no_port_and_starts_no_thread(tmp_path, capsys, monkeypatch, bundle_dir,
                                                  hand):
    import threading

    import serial

    def refuse(*_a, **_k):
        raise AssertionError("check must not open a port or start a thread")

    monkeypatch.setattr(serial, "Serial", refuse)
    monkeypatch.setattr(serial, "serial_for_url", refuse)
    monkeypatch.setattr(threading.Thread, "start", refuse)
    path = tmp_path / "c.yaml"
    path.write_text(f"bundle: {bundle_dir}\nsource: mindrove\nhand: '{hand}'\n")
    assert edge_main(["check", "--config", str(path)]) == 0, capsys.readouterr().err
    assert "ok (source mindrove, hand" in capsys.readouterr().out
