"""The daemon adapts mid-stream: no gap in the predictions, no unsafe frame, the summary and
the telemetry say where the adaptation is."""

import json
import logging

import numpy as np
import pytest

from edge.bundle import load_bundle
from edge.config import load_config
from edge.daemon import Daemon
from edge.model import Model
from edge.sources.synthetic import SyntheticSource

from .test_daemon import RecordingSink


@pytest.fixture(scope="module")
def loaded(tiny_bundle):
    bundle = load_bundle(tiny_bundle / "bundle")
    return bundle, Model(bundle)


def test_the_daemon_switches_without_a_gap_or_an_unsafe_frame(loaded, tmp_path, caplog):
    bundle, model = loaded
    tele = tmp_path / "t.jsonl"
    cfg = load_config(None, {"rate_hz": 10, "telemetry": str(tele)})
    cfg.adapt.seconds = 3.0
    # the gate off here: this test is about the switch (a gated window is a gap by design)
    cfg.potato.threshold_sigma = 0.0
    cfg.guard.max_speed_dps = 90.0  # tight, so that it binds across the switch
    cfg.monitor.summary_every_s = 0.5
    sink = RecordingSink()
    d = Daemon(cfg, bundle, model, source=SyntheticSource(seed=9), sink=sink)
    with caplog.at_level(logging.INFO):
        assert d.run(duration_s=6.0) == 0
    ad = d.pipeline.adaptation
    assert ad.adapted and ad.switch_sample == 1499  # the first window ending at >= 3 s
    ev = [e for e in sink.events if e[0] == "angles"]
    t = np.array([e[2] for e in ev])
    a = np.stack([e[3] for e in ev])
    assert t[0] == 599 and t[-1] > ad.switch_sample + 500
    assert np.all(np.diff(t) == 50)  # every hop a prediction, across the switch too
    assert np.all(a >= bundle.joints.lower - 1e-9) and np.all(a <= bundle.joints.upper + 1e-9)
    speed = np.abs(np.diff(a, axis=0)) / (np.diff(t)[:, None] / 500.0)
    assert speed.max() <= 90.0 + 1e-6
    # the summary line says adapting, then adapted
    lines = [r.getMessage() for r in caplog.records if "pred/s" in r.getMessage()]
    states = [line.rsplit("| adapt ", 1)[1] for line in lines if "| adapt " in line]
    assert any(s.startswith("adapting (") and s.endswith(" s left)") for s in states), states
    assert states[-1] == "adapted"
    first_adapted = states.index("adapted")
    assert all(s.startswith("adapting") for s in states[:first_adapted])
    assert "adapted to the session after 3.0 s of signal" in caplog.text
    # telemetry: the rows from the switch on say so, the ones before say adapting
    rows = [json.loads(x) for x in tele.read_text().splitlines()]
    assert {r["t"] for r in rows if r.get("adapt") == "adapted"} == \
        {r["t"] for r in rows if r["t"] >= ad.switch_sample}
    assert rows[0]["adapt"].startswith("adapting (")


def test_artifact_windows_are_counted_in_the_summary(loaded):
    bundle, model = loaded

    cfg = load_config(None, {"rate_hz": 10})
    cfg.adapt.seconds = 2.0
    cfg.monitor.summary_every_s = 0.5
    src = SyntheticSource(seed=9)
    read = src.read
    seen = [0]

    def knocked():
        chunk = read()
        n = chunk.shape[1]
        lo, hi = max(1750 - seen[0], 0), min(1800 - seen[0], n)  # 3.5-3.6 s
        if hi > lo:
            chunk = chunk.copy()
            chunk[:, lo:hi] += 3000.0 * np.sign(np.sin(np.arange(lo, hi) * 0.7))
        seen[0] += n
        return chunk

    src.read = knocked
    d = Daemon(cfg, bundle, model, source=src, sink=RecordingSink())
    assert d.run(duration_s=5.0) == 0
    assert d.monitor.artifact_windows >= 3
    assert f"artifact windows {d.monitor.artifact_windows}" in d.monitor.summary()


@pytest.mark.parametrize("flag, rc, text", [
    ("3601", 1, "config key 'adapt.seconds' must be >= 0 and <= 3600"),
    ("-1", 2, "argument --adapt: must be 0 or more"),
])
def test_run_adapt_flag_is_checked(tiny_bundle, capsys, flag, rc, text):
    from edge.cli import main

    argv = ["run", "--bundle", str(tiny_bundle / "bundle"), "--adapt", flag, "--duration",
            "0.1"]
    try:
        got = main(argv)
    except SystemExit as exc:  # argparse's own refusal
        got = exc.code
    assert got == rc
    err = capsys.readouterr().err
    assert text in err and "Traceback" not in err
