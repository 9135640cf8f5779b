"""The sources deliver the same stream however they pace their work.

The synthetic source synthesises ahead in blocks (a generator call costs about the same for
10 samples as for 250) and the armband's source, told how many samples the reader needs,
polls the SDK less often; neither changes a sample.
"""

import numpy as np
import pytest

import edge.sources.synthetic as synthetic_source
from edge.sources.mindrove import MindroveSource
from edge.sources.recording_file import write_playback_file
from edge.sources.synthetic import SyntheticSource
from edge.synthetic import SyntheticSubject, synthetic_recording


class Clock:
    """A monotonic clock that moves ``tick`` seconds per reading (no real waiting)."""

    def __init__(self, tick):
        self.t, self.tick = 100.0, tick

    def __call__(self):
        self.t += self.tick
        return self.t


def test_synthetic_source_synthesises_ahead_and_streams_the_same_samples(monkeypatch):
    calls = []
    generate = SyntheticSubject.generate

    def spy(self, n):
        calls.append(n)
        return generate(self, n)

    monkeypatch.setattr(SyntheticSubject, "generate", spy)
    src = SyntheticSource(seed=4, clock=Clock(0.011))
    src.start()
    chunks = [src.read() for _ in range(150)]
    src.stop()
    src.start()  # a reconnect goes on where the stream was
    chunks += [src.read() for _ in range(50)]
    got = np.concatenate(chunks, axis=1)
    assert got.shape[1] > 1000
    want = generate(SyntheticSubject(4, 1, 500.0), got.shape[1])[0]
    np.testing.assert_array_equal(got, want)
    block = round(synthetic_source.GENERATE_S * 500)
    assert len(calls) <= got.shape[1] // block + 2 and min(calls) >= block


def test_the_synthetic_source_streams_a_population_person_from_the_config(tmp_path):
    """``synthetic.population: true`` in the config: the live source streams the person
    ``trr-export synth --population`` writes."""
    from edge.config import load_config  # the config path only this test needs
    from edge.endpoints.build import open_source

    path = tmp_path / "config.yaml"
    path.write_text("synthetic:\n  seed: 3\n  subject: 2\n  population: true\n")
    cfg = load_config(path)
    src = open_source(cfg.source, cfg)
    src.clock = Clock(0.05)
    src.start()
    got = np.concatenate([src.read() for _ in range(40)], axis=1)
    src.stop()
    want = synthetic_recording(seed=3, subject=2, minutes=got.shape[1] / 30000,
                               population=True)[0]
    np.testing.assert_array_equal(got, want[:, :got.shape[1]])
    assert not np.array_equal(got, synthetic_recording(seed=3, subject=2,
                                                       minutes=got.shape[1] / 30000)[0])


@pytest.fixture(scope="module")
def playback(tmp_path_factory):
    path = tmp_path_factory.mktemp("play") / "session.csv"
    write_playback_file(synthetic_recording(seed=5, subject=1, minutes=0.2)[0], path)
    return path


def stream(path, wanted, n):
    src = MindroveSource(playback_file=str(path))
    polls = []
    board_read = None
    src.start()
    try:
        board_read = src._board.get_board_data

        def counted():
            polls.append(1)
            return board_read()

        src._board.get_board_data = counted
        chunks, got, packages = [], 0, []
        while got < n:
            src.wanted = wanted
            c = src.read()
            if c.shape[1]:
                chunks.append(c)
                packages.append(src.last_packages)
                got += c.shape[1]
    finally:
        src.stop()
    return np.concatenate(chunks, axis=1)[:, :n], np.concatenate(packages)[:n], len(polls)


def test_a_told_armband_source_polls_less_and_streams_the_same(playback):
    plain, pkg_plain, polls_plain = stream(playback, None, 300)
    told, pkg_told, polls_told = stream(playback, 50, 300)
    np.testing.assert_array_equal(told, plain)
    np.testing.assert_array_equal(pkg_told, pkg_plain)
    # 300 samples are 0.6 s: polled every 5 ms (~120) without the hint, ~2 per 50 with it
    assert polls_told * 3 < polls_plain


def test_the_pipeline_says_how_many_samples_its_next_window_needs(specs, emg_factory):
    from edge.features import StreamingFeatures, fit_state

    spec = specs["paper"]
    sf = StreamingFeatures(spec, fit_state(spec, [emg_factory(3000, seed=1)]), step=10)
    emg = emg_factory(400, seed=2)
    assert sf.samples_to_next_window() == 150
    sf.push(emg[:, :147])
    assert sf.samples_to_next_window() == 3
    sf.push(emg[:, 147:150])
    assert sf.samples_to_next_window() == 10
    sf.push(emg[:, 150:154])
    assert sf.samples_to_next_window() == 6


def test_the_daemon_tells_the_armband_source_what_its_next_window_needs(tiny_bundle, playback):
    from edge.bundle import load_bundle
    from edge.config import load_config
    from edge.daemon import Daemon
    from edge.model import Model
    from edge.sinks import NullSink

    bundle = load_bundle(tiny_bundle / "bundle")
    src = MindroveSource(playback_file=str(playback))
    told = []
    read = src.read

    def spy():
        told.append(src.wanted)
        return read()

    src.read = spy
    cfg = load_config(None, {"rate_hz": 50})
    d = Daemon(cfg, bundle, Model(bundle), source=src, sink=NullSink())
    assert d.run(duration_s=1.8) == 0
    assert d.monitor.predictions > 0
    assert told[0] == bundle.spec.window  # a full window before the first one ends
    assert all(isinstance(w, int) and 1 <= w <= bundle.spec.window for w in told)
    assert min(told) < 10  # within a step of the next window: only the few samples left
