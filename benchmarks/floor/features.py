"""The features phase: our streaming feature step timed alone, interleaved and after a sleep.

Owns how the feature step is timed (:func:`features_phase`, one ``push`` of one hop per
window, every path reading the recording as its own continuous stream), the path the daemon
runs (:func:`our_features`: the pipeline's features with the daemon's stream options, no
adaptation) and the cProfile of it (:func:`profile_phase`).  The paths themselves (ours, the
older tree's, the authors' loop) are made by the caller and handed in as ``push`` callables.
"""

import cProfile
import time

from benchmarks.measure import hop_chunks, load_average, profile_top, summarize
from edge.config import Config
from edge.pipeline import Pipeline

SLEEP_S = 0.1  # before each hop of the "after a sleep" features (the daemon at 10 Hz)
WARMUP = 10  # hops (or runs) of each path before timing


def our_features(bundle, model, hop):
    """The daemon's streaming features (its stream options, no adaptation)."""
    cfg = Config()
    return Pipeline(bundle, model, step=hop, saturation=cfg.stream.saturation_uv,
                    settle=cfg.stream.settle_samples).features


def _timed(push, chunk, clock=time.perf_counter):
    """Milliseconds of ``push(chunk)``."""
    t0 = clock()
    push(chunk)
    return 1000.0 * (clock() - t0)


def features_phase(paths, emg, hop, hops, rounds, sleep_hops):
    """Time every path alone (blocks), interleaved with the authors' loop, and after a sleep.

    Parameters
    ----------
    paths : dict
        name -> ``push(chunk)``; ``"authors"`` (if present) is the authors' loop.
    emg : ndarray, shape (n_channels, n_samples)
    hop : int
        Samples per push.
    hops, rounds, sleep_hops : int
        Hops per block, blocks of each path, hops after a sleep.

    Returns
    -------
    dict
        ``alone``, ``interleaved``, ``after_sleep`` (path -> summary) and ``load_average``.
    """
    # every path reads the recording as one continuous stream of its own
    chunks = {k: hop_chunks(emg, hop) for k in paths}
    for _ in range(WARMUP + 15):  # past the first window sequence
        for name, push in paths.items():
            push(next(chunks[name]))
    out = {"alone": {}, "interleaved": {}, "after_sleep": {}}
    load = {"alone": load_average()}
    alone = {k: [] for k in paths}
    for _ in range(rounds):
        for name, push in paths.items():
            for _ in range(hops):
                alone[name].append(_timed(push, next(chunks[name])))
    out["alone"] = {k: summarize(v) for k, v in alone.items()}
    load["interleaved"] = load_average()
    auth = paths.get("authors")
    ours = {k: v for k, v in paths.items() if k != "authors"}
    inter = {k: [] for k in paths}
    for _ in range(hops * rounds // max(1, len(ours)) if auth else hops * rounds):
        for name, push in ours.items():
            if auth is not None:
                inter["authors"].append(_timed(auth, next(chunks["authors"])))
            inter[name].append(_timed(push, next(chunks[name])))
    out["interleaved"] = {k: summarize(v) for k, v in inter.items() if v}
    load["after_sleep"] = load_average()
    slept = {k: [] for k in ours}
    for _ in range(sleep_hops):
        for name, push in ours.items():
            time.sleep(SLEEP_S)
            slept[name].append(_timed(push, next(chunks[name])))
    out["after_sleep"] = {k: summarize(v) for k, v in slept.items()}
    load["end"] = load_average()
    out["load_average"] = load
    return out


def profile_phase(push, emg, hop, steps):
    """cProfile of ``push`` over ``steps`` hops: own time per function and step."""
    chunks = hop_chunks(emg, hop)
    for _ in range(WARMUP + 15):
        push(next(chunks))
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        push(next(chunks))
    prof.disable()
    summary, text = profile_top(prof, steps)
    return summary, text


def speedups(feat):
    """The p50 ratios worth a line: the authors' loop / ours, before / ours, per condition."""
    speed = []
    a = feat["alone"]
    if "authors" in a:
        for cond in ("alone", "interleaved"):
            s = feat[cond]
            if "authors" in s and s.get("ours"):
                speed.append(f"{cond}: the authors' loop / ours, p50: "
                             f"×{s['authors']['p50'] / s['ours']['p50']:.0f}")
    if "before" in a:
        for cond in ("alone", "interleaved", "after_sleep"):
            s = feat[cond]
            if s.get("before") and s.get("ours"):
                speed.append(f"{cond.replace('_', ' ')}: before / ours, p50: "
                             f"×{s['before']['p50'] / s['ours']['p50']:.2f}")
    return speed
