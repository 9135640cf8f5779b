"""Cost of the adaptation and the artifact gate on the device path (reported, not asserted).

``python -m benchmarks.adapt [--seconds 60] [--repeat 3]`` times, per window of the streaming
features (edge.features.StreamingFeatures, one hop pushed at a time as the armband delivers
it): the features alone; with the adaptation accumulating; after the switch; after it with
drift following (``adapt.rate``); with the potato; and the switch itself (the Riemannian mean
of the collected windows per band). Synthetic EMG, the paper's three bands.
"""

import argparse
import time

import numpy as np

from edge.adapt import Adaptation
from edge.features import FeatureSpec, StreamingFeatures, fit_state
from edge.synthetic import synthetic_recording


def time_windows(spec, state, emg, **kw):
    """Per-window times (ms) of every push, and the adaptation."""
    ad = Adaptation(spec, state, spec.hop, **kw)
    sf = StreamingFeatures(spec, state, invalid="skip", adaptation=ad)
    times, adapted = [], []
    for i in range(0, emg.shape[1], spec.hop):
        t0 = time.perf_counter()
        k = sf.push(emg[:, i : i + spec.hop])
        dt = 1000.0 * (time.perf_counter() - t0)
        if k and sf.switch_index is None:
            times.append(dt / k)
            adapted.append(ad.adapted)
    return np.array(times), np.array(adapted), ad


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.adapt", description=__doc__)
    p.add_argument("--seconds", type=float, default=60.0, help="adaptation window (s)")
    p.add_argument("--repeat", type=int, default=3, help="runs per case")
    args = p.parse_args(argv)
    spec = FeatureSpec.design("paper")
    train = synthetic_recording(seed=1, subject=1, minutes=1.0)[0]
    state = fit_state(spec, [train])
    emg = synthetic_recording(seed=2, subject=1, minutes=args.seconds / 60.0 + 1.0)[0]
    cases = {
        "features only": {},
        "adaptation": {"seconds": args.seconds},
        "adaptation + drift (rate 0.01)": {"seconds": args.seconds, "rate": 0.01},
        "adaptation + potato (3 sigma)": {"seconds": args.seconds, "potato_sigma": 3.0},
        "all (drift, potato, rotation)": {"seconds": args.seconds, "rate": 0.01,
                                          "potato_sigma": 3.0, "rotation": True},
    }
    print(f"per window (ms, median of {args.repeat} runs' medians); switch after "
          f"{args.seconds:g} s")
    for name, kw in cases.items():
        before, after, switch = [], [], []
        for _ in range(args.repeat):
            t, adapted, ad = time_windows(spec, state, emg, **kw)
            before.append(np.median(t[~adapted]) if (~adapted).any() else np.nan)
            after.append(np.median(t[adapted]) if adapted.any() else np.nan)
            switch.append(ad.switch_ms if ad.switch_ms is not None else np.nan)
        line = f"{name:32s} before {np.median(before):.3f}"
        if kw:
            line += f"  after {np.median(after):.3f}"
        if kw.get("seconds"):
            line += f"  switch {np.median(switch):.1f} ms"
        print(line)


if __name__ == "__main__":
    main()
