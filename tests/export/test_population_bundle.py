"""A population bundle says so: which people and how many, in the run, the bundle, ``check``,
the daemon's log (how long until it has adapted to the wearer) and the live view's state."""

import json
import subprocess
import sys
import threading

import pytest
from numpy import load as np_load

from edge.bundle import load_bundle
from edge.config import load_config
from edge.daemon import Daemon
from edge.model import Model
from edge.sources.synthetic import SyntheticSource
from edge.view.state import DaemonState
from export.bundle_writer import write_bundle
from export.synth import make_recording
from export.train import TrainConfig, population_of, save_run, train_model


@pytest.fixture(scope="module")
def population_bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("population")
    recs = [make_recording(seed=4, subject=s, minutes=0.4, population=True) for s in (1, 2)]
    cfg = TrainConfig(epochs=1)
    trained = train_model("trr-simplified", [(r.emg, r.angles) for r in recs], cfg)
    save_run(trained, d / "run", [r.name for r in recs], cfg)
    return write_bundle(d / "run", d / "bundle")


def test_people_of_recordings():
    assert population_of(["Subject_01", "Subject_02", "Subject_02_donned"]) == {
        "people": ["Subject_01", "Subject_02"], "count": 2}
    assert population_of(["Subject_01", "Subject_01_donned"]) is None  # one person
    assert population_of(["recording"]) is None


def test_the_run_the_bundle_and_check_say_population(population_bundle, tmp_path):
    run = json.loads((population_bundle.parent / "run" / "run.json").read_text())
    assert run["training"]["population"] == {"people": ["Subject_01", "Subject_02"],
                                             "count": 2}
    bundle = load_bundle(population_bundle)
    assert bundle.population == ["Subject_01", "Subject_02"]
    out = subprocess.run([sys.executable, "-m", "edge.cli", "check", "--bundle",
                          str(population_bundle)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "trained on a population of 2 people (Subject_01, Subject_02)" in out.stdout


def test_a_bad_population_record_is_refused(population_bundle, tmp_path):
    from edge.bundle.spec import validate_pipeline  # the one check this test calls directly

    pipeline = json.loads((population_bundle / "pipeline.json").read_text())
    pipeline["training"]["population"] = {"people": ["a", "b"], "count": 3}
    with pytest.raises(Exception, match="training.population"):
        validate_pipeline(pipeline, population_bundle / "pipeline.json", None)


def test_with_adaptation_off_the_daemon_warns(population_bundle, tiny_bundle, caplog):
    """``adapt.seconds: 0`` with a population bundle: a warning that it runs as trained on
    other people (the notice with adaptation on is in the device test below)."""
    import logging

    from edge.cli import population_notice  # the notice ``trr-edge run`` logs at the start

    cfg = load_config(None, {"adapt": {"seconds": 0.0}})
    with caplog.at_level(logging.INFO):
        population_notice(load_bundle(population_bundle), cfg)
        population_notice(load_bundle(tiny_bundle / "bundle"), cfg)  # personal: nothing
    warned = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and "population bundle (2 people) with adaptation off: it runs " \
        "as trained on other people; set adapt.seconds" in warned[0].getMessage()


def test_the_view_state_names_a_population_bundle(population_bundle, tiny_bundle):
    seen = {}
    for name, path in (("population", population_bundle), ("personal", tiny_bundle / "bundle")):
        bundle = load_bundle(path)
        cfg = load_config(None, {"rate_hz": 10})
        cfg.monitor.summary_every_s = 0
        d = Daemon(cfg, bundle, Model(bundle), source=SyntheticSource(seed=9))
        t = threading.Thread(target=d.run, args=(1.5,))
        t.start()
        t.join()
        seen[name] = DaemonState(d)()
    assert seen["population"]["population"] == 2
    assert seen["personal"]["population"] is None
    assert seen["population"]["adapt"].startswith("adapting (")


def test_a_population_bundle_adapts_on_the_device_as_predict_adapt_does(population_bundle,
                                                                        tmp_path):
    """A person the bundle never saw (subject 3 of the population), streamed live by
    ``trr-edge run`` (the synthetic source in population mode, adapting on its first 5 s),
    against ``trr-export predict --adapt 5`` on the same person's recording: the model's
    angles agree within 0.01 deg before and after the switch."""
    from export.cli import main as export_main  # the workstation side of the comparison
    from export.recordings import write_recording

    rec = make_recording(seed=4, subject=3, minutes=0.4, population=True)
    fif = write_recording(rec, tmp_path / "person3.fif")
    assert export_main(["predict", "--bundle", str(population_bundle), "--input", str(fif),
                        "--out", str(tmp_path / "p.npz"), "--adapt", "5", "--potato",
                        "3"]) == 0
    with np_load(tmp_path / "p.npz") as z:
        offline = dict(zip(z["t"].tolist(), z["angles"], strict=True))
    cfg = tmp_path / "config.yaml"
    cfg.write_text("synthetic:\n  seed: 4\n  subject: 3\n  population: true\n"
                   "adapt:\n  seconds: 5\n  rotation: true\npotato:\n  threshold_sigma: 3\n")
    tele = tmp_path / "t.jsonl"
    out = subprocess.run([sys.executable, "-m", "edge.cli", "run", "--bundle",
                          str(population_bundle), "--config", str(cfg), "--hand", "none",
                          "--rate", "10", "--telemetry", str(tele), "--duration", "12",
                          "--summary-every", "1"],
                         capture_output=True, text=True, timeout=90)
    assert out.returncode == 0, out.stderr[-2000:]
    # it says how long until it has adapted, and the summary line counts down
    assert "population bundle (2 people): it adapts to the wearer over the first 5 s" \
        in out.stderr
    assert "adapt adapting (" in out.stderr and "s left)" in out.stderr
    rows = [json.loads(x) for x in tele.read_text().splitlines()]
    live = {r["t"]: r["raw"] for r in rows if r["t"] in offline}
    adapted = [t for t in live if any(r["t"] == t and r.get("adapt") == "adapted"
                                      for r in rows)]
    assert len(live) >= 80 and len(adapted) >= 40, (len(live), len(adapted))
    worst = max(float(abs(offline[t] - live[t]).max()) for t in live)
    print(f"population bundle on an unseen person: {len(live)} predictions ({len(adapted)} "
          f"adapted), device vs predict --adapt max |diff| {worst:.4f} deg")
    assert worst <= 0.01

