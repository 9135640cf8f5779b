"""Fuzz of the config loader and the validation `check` and `run` share.

Seeded random mutations of valid configs (the systemd example and small ones): keys deleted,
repeated or invented, values of other types, numbers that are NaN, infinite, negative, huge
or 0, random bytes, truncation, deep nesting, aliases, bytes that are not UTF-8.  Each case
goes through ``load_config`` (a real file) and ``validate`` with a real bundle.  Only
``UserError`` may come out, and every config that is accepted is re-checked here, without
the module's own tables, against the ranges documented in docs/config.md, and its guard is
built and run once.
"""

import copy
import dataclasses
import math
import random
from pathlib import Path

import numpy as np
import pytest
import yaml

from edge.bundle import load_bundle
from edge.config import MAX_BYTES, load_config
from edge.daemon import make_guard
from edge.errors import UserError
from edge.validate import validate

EXAMPLE = Path(__file__).resolve().parents[2] / "systemd" / "config.example.yaml"

CASES_PER_SEED = 2600
SEEDS = (1, 2, 3, 4)  # 10 400 cases in all

SCHEMA_KEYS = (
    "bundle source hand rate_hz telemetry duration_s int8 log_level "
    "mindrove.ip_address mindrove.ip_port mindrove.timeout_s mindrove.buffer_samples "
    "mindrove.package_modulo mindrove.poll_ms synthetic.seed synthetic.subject "
    "synthetic.chunk_ms replay.realtime replay.chunk stream.stall_ms stream.saturation_uv "
    "stream.settle_samples stream.reconnect_min_s stream.reconnect_max_s guard.smoothing "
    "guard.min_cutoff guard.beta guard.d_cutoff guard.max_speed_dps guard.safe_after_ms "
    "guard.safe_pose serial.baud serial.heartbeat_ms serial.reopen_s leap.baud "
    "leap.torque_off_on_exit leap.mapping monitor.summary_every_s monitor.sample_every_s "
    "monitor.sysfs_root"
).split()
SECTIONS = sorted({k.split(".")[0] for k in SCHEMA_KEYS if "." in k})

NUMBERS = [0, -1, 1, 2, 0.5, -0.0, 1e-300, 249.999, 250, 10, 20, 50, 12.5, 100, 2 ** 31,
           2 ** 63, 10 ** 30, -10 ** 30, 10 ** 400, 1e308, -1e308, math.nan, math.inf,
           -math.inf, 65535, 65536, 4000000, 57600]
OTHERS = [None, True, False, "", "x", "none", "stdout", "serial:", "serial:/dev/ttyACM0",
          "serial:/dev/x,abc", "serial:/dev/x,0", "serial:/dev/x,²", "leap:/dev/null",
          "leap:/dev/x,123", "servo:/dev/x", "mindrove", "mindrove:x", "synthetic",
          "synthetic:1", "playback:/nope.csv", "replay:/nope.fif", "playback:", "replay:",
          "one_euro", "kalman", "debug", "INFO", [], [1, 2], [180.0] * 15, [True] * 15,
          [math.nan] * 15, {}, {"a": 1}, {"joints": {"pinky_pip": {"scale": 1}}},
          {"joints": {"index_pip": {"scale": "x"}}}, {"safe_pose_rad": 5},
          {"joints": {"index_pip": {"min_rad": 3, "max_rad": 1}}}, {"joints": [1]},
          {"safe_pose_rad": {"index_pip": math.nan}}, "a\0b", "/tmp", "/nonexistent/t.jsonl"]
TEXT_NUMBERS = [".nan", ".inf", "-.inf", "1e999", "-0", "0x10", "0o7", "1_000", "+5", "1e-999",
                "99999999999999999999999999999", "true", "~", "'10'", "[10]", "{a: 1}"]


DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


@pytest.fixture(scope="module")
def bundle(tiny_bundle):
    return load_bundle(tiny_bundle / "bundle")


@pytest.fixture(scope="module")
def bases(tiny_bundle, tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz-inputs")
    csv = d / "session.csv"
    csv.write_text("0\n")
    fif = tiny_bundle / "data" / "Subject_01.fif"
    example = yaml.safe_load(EXAMPLE.read_text())
    example.pop("bundle")
    example["source"] = "synthetic"  # the example's armband is not here; its keys are
    return [
        example,
        {},
        {"rate_hz": 20},
        {"guard": {"smoothing": "one_euro", "d_cutoff": 2.0, "max_speed_dps": None}},
        {"hand": "serial:/dev/ttyACM0,57600", "serial": {"heartbeat_ms": 50}},
        {"hand": "leap:/dev/ttyUSB0",
         "leap": {"mapping": {"joints": {"index_pip": {"scale": -1.0}}}}},
        {"source": f"playback:{csv}", "mindrove": {"poll_ms": 2}},
        {"source": f"replay:{fif}", "replay": {"chunk": 10, "realtime": False}},
        {"stream": {"saturation_uv": None, "reconnect_min_s": 1, "reconnect_max_s": 1},
         "guard": {"safe_pose": [180.0] * 15}, "telemetry": str(d / "t.jsonl")},
        {"duration_s": 3, "monitor": {"summary_every_s": 0}, "synthetic": {"seed": 7}},
    ]


def random_value(rng):
    r = rng.random()
    if r < 0.45:
        return rng.choice(NUMBERS)
    if r < 0.55:
        return rng.uniform(-1e3, 1e3)
    if r < 0.6:
        return rng.randint(-10, 300)
    return rng.choice(OTHERS)


def mutate_data(data, rng):
    """Structured mutations on a copy of a config mapping."""
    data = copy.deepcopy(data)
    for _ in range(rng.randint(1, 3)):
        op = rng.random()
        key = rng.choice(SCHEMA_KEYS)
        section, _, name = key.rpartition(".")
        target = data
        if section:
            if not isinstance(data.get(section), dict):
                data[section] = {}
            target = data[section]
        if op < 0.65:
            target[name] = random_value(rng)
        elif op < 0.75:
            target.pop(name, None)
        elif op < 0.82:
            target[rng.choice(["rate", "hnad", "guard2", "x", 1, None])] = random_value(rng)
        elif op < 0.9:
            data[rng.choice(SECTIONS)] = random_value(rng)
        else:  # a value that is valid: the accepted share stays large
            target[name] = rng.choice([10, 20, 50, 0.5, 1, 100, "none", "one_euro", None])
    return data


def mutate_text(raw, rng):
    """Byte-level mutations of a YAML text."""
    op = rng.random()
    if op < 0.15 and raw:
        return raw[: rng.randrange(len(raw))]  # truncated
    if op < 0.3:
        b = bytearray(raw or b" ")
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        return bytes(b)
    if op < 0.4:
        pos = rng.randrange(len(raw) + 1)
        junk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 6)))
        return raw[:pos] + rng.choice([junk, b"\xff\xfe", b"\xc3\x28", b"\x00", b"\t"]) + raw[pos:]
    if op < 0.5:
        lines = raw.split(b"\n")
        i = rng.randrange(len(lines))
        lines.insert(i, lines[rng.randrange(len(lines))])  # a duplicated line (key)
        return b"\n".join(lines)
    if op < 0.6:
        k = rng.randint(1, 60)
        return raw + b"\nleap:\n  mapping: " + b"[" * k + b"]" * k + b"\n"
    if op < 0.68:
        return raw + b"\nz: &a [1, 1, 1]\ny: [*a, *a, *a]\n"
    if op < 0.8:
        text = raw.decode("utf-8", "replace")
        tokens = text.split(" ")
        i = rng.randrange(len(tokens))
        tokens[i] = rng.choice(TEXT_NUMBERS) + ("\n" if tokens[i].endswith("\n") else "")
        return " ".join(tokens).encode()
    if op < 0.85:
        return b"- " + raw.replace(b"\n", b"\n  ")  # top level becomes a list
    if op < 0.88:
        return raw + b"\n---\nrate_hz: 20\n"
    if op < 0.9:
        return b"rate_hz: " + b"9" * (MAX_BYTES + 10)
    return raw


def numbers_of(obj):
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from numbers_of(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from numbers_of(v)


def assert_runnable(cfg, bundle):
    """What docs/config.md promises of an accepted config, checked from scratch."""
    d = dataclasses.asdict(cfg)
    assert all(math.isfinite(x) for x in numbers_of(d)), d
    assert cfg.rate_hz in (10.0, 20.0, 50.0)  # this bundle: fs 500, hop 50
    assert cfg.duration_s is None or cfg.duration_s > 0
    m, s, g, st = cfg.mindrove, cfg.synthetic, cfg.guard, cfg.stream
    assert m.ip_port is None or 1 <= m.ip_port <= 65535
    assert m.timeout_s > 0 and m.poll_ms > 0 and m.buffer_samples >= 1
    assert m.package_modulo >= 1
    assert s.seed >= 0 and s.subject >= 0 and 0 < s.chunk_ms <= 1000
    assert cfg.replay.chunk >= 1 and isinstance(cfg.replay.realtime, bool)
    assert st.stall_ms > 0 and st.settle_samples >= 0
    assert st.saturation_uv is None or st.saturation_uv > 0
    assert 0 < st.reconnect_min_s <= st.reconnect_max_s
    assert g.smoothing in ("none", "one_euro")
    assert g.min_cutoff > 0 and g.d_cutoff > 0 and g.beta >= 0
    assert g.max_speed_dps is None or g.max_speed_dps > 0
    assert g.safe_after_ms > 0
    assert g.safe_pose is None or (len(g.safe_pose) == bundle.n_joints and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in g.safe_pose))
    assert cfg.serial.baud >= 1 and 0 < cfg.serial.heartbeat_ms < 250
    assert cfg.serial.reopen_s > 0 and cfg.leap.baud >= 1
    assert cfg.monitor.summary_every_s >= 0 and cfg.monitor.sample_every_s > 0
    assert cfg.log_level in ("debug", "info", "warning", "error")
    kind, _, arg = cfg.source.partition(":")
    assert cfg.source in ("synthetic", "mindrove") or (kind in ("playback", "replay") and arg)
    kind, _, arg = cfg.hand.partition(":")
    assert cfg.hand in ("none", "stdout") or (kind in ("serial", "leap") and arg.strip())
    if kind in ("serial", "leap") and "," in arg:
        baud = arg.rpartition(",")[2].strip()
        assert baud.isascii() and baud.isdigit() and int(baud) > 0
    # the guard the daemon builds from it runs (One-Euro divides by its cutoffs)
    guard = make_guard(bundle, cfg)
    angles = np.full(bundle.n_joints, 150.0)
    for t in (0.0, 0.1):
        out = guard.apply(angles + 10 * t, t)
        assert np.isfinite(out).all()


@pytest.mark.parametrize("seed", SEEDS)
def test_only_user_errors_and_accepted_configs_are_runnable(seed, bases, bundle, tmp_path):
    path = tmp_path / "config.yaml"
    accepted = refused = 0
    for i in range(CASES_PER_SEED):
        rng = random.Random(seed * 1_000_003 + i)
        data = mutate_data(rng.choice(bases), rng) if rng.random() < 0.85 else \
            rng.choice(bases)
        raw = yaml.dump(data, Dumper=DUMPER, allow_unicode=True).encode()
        if rng.random() < 0.35:
            raw = mutate_text(raw, rng)
        path.write_bytes(raw)
        try:
            cfg = load_config(path)
            validate(cfg, bundle)
        except UserError as exc:
            refused += 1
            assert str(exc), raw
            continue
        except Exception as exc:  # noqa: BLE001 - the point of the test: report any other
            pytest.fail(f"case {seed}/{i}: {type(exc).__name__}: {exc}\ninput: {raw[:500]!r}")
        accepted += 1
        try:
            assert_runnable(cfg, bundle)
        except AssertionError as exc:
            pytest.fail(f"case {seed}/{i} accepted but not runnable: {exc}\ninput: {raw[:500]!r}")
    # the mutations reach both sides of the validation, not only its first refusal
    assert accepted > CASES_PER_SEED // 10 and refused > CASES_PER_SEED // 3, (accepted, refused)
