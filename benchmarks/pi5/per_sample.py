"""Per-sample timing and the profile: our path and the authors' loop, hop by hop.

Owns phases 1 and 2 of ``python -m benchmarks.pi5``: :func:`per_sample` (``--samples``
predictions of one row through our path, timed by its own :class:`edge.monitor.Monitor`,
and, interleaved hop by hop, through the re-implemented authors' loop; a CSV of every
prediction) and :func:`profile_features` (cProfile of our feature step and of the authors',
and the authors' stateless step on our vectorised core).  Also the synthetic recording all
phases read (:func:`recording_for`) and the monitor that keeps every value
(:func:`make_monitor`).
"""

import cProfile
import logging
import time

from benchmarks.authors_loop import BUFFER, vectorised_step
from benchmarks.measure import hop_chunks, profile_top, summarize, write_csv
from edge.features import StreamingFeatures
from edge.monitor import Monitor, Stats, SystemProbe
from edge.synthetic import synthetic_recording

log = logging.getLogger(__name__)

WARMUP = 10  # predictions of each path discarded before timing


def make_monitor(capacity):
    """A :class:`Monitor` whose stage statistics keep ``capacity`` values (no summary line)."""
    mon = Monitor(SystemProbe(), summary_every_s=0)
    mon.features_ms, mon.inference_ms, mon.total_ms = (Stats(capacity) for _ in range(3))
    return mon


def recording_for(samples, hop, seed):
    """Synthetic EMG long enough for ``samples`` predictions after the warm-up."""
    n = 750 + (samples + 3 * WARMUP) * hop
    emg, _, _ = synthetic_recording(seed=seed, subject=1, minutes=max(n / 500.0 / 60.0, 0.2))
    return emg


def per_sample(row, emg, samples, with_authors, out):
    """Time ``samples`` predictions of our path and the authors' loop, hop by hop, interleaved.

    Returns
    -------
    ours, authors : dict
        Summaries (``feature_ms``, ``inference_ms``, ``total_ms``); ``authors`` is None
        without the authors' loop.
    """
    hop = row.spec.hop
    chunks = hop_chunks(emg, hop)
    ours = row.our_path()
    auth = row.authors_loop() if with_authors else None
    made_o = made_a = 0
    while made_o < WARMUP or (auth is not None and made_a < WARMUP):
        chunk = next(chunks)
        made_o += ours.push(chunk)
        if auth is not None:
            made_a += auth.push(chunk)
    ours.monitor = make_monitor(samples)
    if auth is not None:
        auth.monitor = make_monitor(samples)
    breakdown = []
    t_start = time.monotonic()
    while ours.monitor.predictions < samples or (auth is not None and
                                                 auth.monitor.predictions < samples):
        chunk = next(chunks)
        if ours.monitor.predictions < samples:
            ours.push(chunk)
        if auth is not None and auth.monitor.predictions < samples:
            if auth.push(chunk):
                breakdown.append({k: 1000.0 * v for k, v in auth.breakdown.items()})
        n = ours.monitor.predictions
        if n and n % 100 == 0 and (auth is None or auth.monitor.predictions == n):
            log.info("[%s] per sample: %d/%d predictions (%.0f s)", row.name, n, samples,
                     time.monotonic() - t_start)
    rows = []
    o = ours.monitor
    a = auth.monitor if auth is not None else None
    for i in range(samples):
        r = {"i": i, "ours_features_ms": o.features_ms.values()[i],
             "ours_inference_ms": o.inference_ms.values()[i],
             "ours_total_ms": o.total_ms.values()[i]}
        if a is not None:
            r.update({"authors_features_ms": a.features_ms.values()[i],
                      "authors_inference_ms": a.inference_ms.values()[i],
                      "authors_total_ms": a.total_ms.values()[i]})
            r.update({f"authors_{k}_ms": v for k, v in breakdown[i].items()})
        rows.append(r)
    write_csv(out / f"samples_{row.name}.csv", rows)

    def stats(mon):
        return {"feature_ms": summarize(mon.features_ms.values()),
                "inference_ms": summarize(mon.inference_ms.values()),
                "total_ms": summarize(mon.total_ms.values()), "overruns": mon.overruns}

    ours_s = stats(o)
    auth_s = None
    if a is not None:
        auth_s = stats(a)
        auth_s["breakdown_ms"] = {k: summarize([b[k] for b in breakdown]) for k in breakdown[0]}
    return ours_s, auth_s


def profile_features(row, emg, steps, with_authors, out):
    """cProfile of our streaming features (and the authors' loop's) over ``steps`` hops.

    For the CMTS rows it also times the authors' stateless step computed with our batch
    core (:func:`benchmarks.authors_loop.vectorised_step`).
    """
    result = {}
    hop = row.spec.hop
    if row.features == "cmts":
        sf = StreamingFeatures(row.spec, row.state, step=hop)
        push = sf.push
    else:
        path = row.our_path()
        path.model = _NoModel()
        push = path.push
    chunks = hop_chunks(emg, hop)
    for _ in range(row.spec.seq_len + WARMUP):
        push(next(chunks))
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        push(next(chunks))
    prof.disable()
    result["ours"], text = profile_top(prof, steps)
    (out / f"profile_{row.name}_ours.txt").write_text(text)
    if with_authors:
        auth = row.authors_loop()
        auth.model = None
        a_steps = max(5, min(steps // 5, 50))
        recent = emg[:, :auth.buffer]
        auth.features(recent)
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(a_steps):
            auth.features(recent)
        prof.disable()
        result["authors"], text = profile_top(prof, a_steps)
        (out / f"profile_{row.name}_authors.txt").write_text(text)
    if row.features == "cmts":
        # the authors' stateless algorithm with our vectorised batch core instead of
        # pyriemann: what streaming saves, apart from pyriemann's per-window overhead
        recent = emg[:, -BUFFER:]
        times = []
        for _ in range(max(5, min(steps, 200))):
            t0 = time.perf_counter()
            vectorised_step(row.spec, row.state, recent)
            times.append(1000.0 * (time.perf_counter() - t0))
        result["stateless_vectorised_ms"] = summarize(times[1:])
    return result


class _NoModel:
    """Stands in for the model when only the features are profiled."""

    def predict_one(self, seq):
        return seq[-1, :15]
