"""The newcomer's demo: a bundle from synthetic data (made once), then the daemon.

``trr-export demo`` writes ``demo/`` (synthetic recording, run, bundle) unless a
bundle is already there, then runs ``trr-edge run`` on the live synthetic source
for a few seconds, printing angles (JSON lines) and the latency summary.
"""

import subprocess
import sys
import time
from pathlib import Path

from edge.bundle import MANIFEST
from export.recordings import read_recording
from export.synth import write_synthetic


def make_demo_bundle(root, minutes=3.0, epochs=25, progress=print):
    # heavy: torch only when the demo bundle is made (an existing one runs without it)
    from export.bundle_writer import write_bundle
    from export.train import TrainConfig, save_run, train_model

    root = Path(root)
    bundle = root / "bundle"
    if (bundle / MANIFEST).is_file():
        progress(f"using the demo bundle in {bundle}")
        return bundle
    progress(f"making a demo bundle in {bundle} (once): {minutes:g} min of synthetic EMG, "
             f"at most {epochs} epochs")
    t0 = time.monotonic()
    (path,) = write_synthetic(root / "data", subjects=1, minutes=minutes, seed=0,
                              progress=progress)
    rec = read_recording(path)
    cfg = TrainConfig(epochs=epochs, seed=0)
    trained = train_model("trr", [(rec.emg, rec.angles)], cfg, progress=progress)
    save_run(trained, root / "run", [rec.name], cfg)
    written = write_bundle(root / "run", bundle, progress=progress)
    progress(f"demo bundle made in {time.monotonic() - t0:.0f} s (the next demo re-uses it)")
    return written


def run_demo(root="demo", seconds=8.0, minutes=3.0, epochs=25):
    bundle = make_demo_bundle(root, minutes, epochs)
    cmd = [sys.executable, "-m", "edge.cli", "run", "--bundle", str(bundle), "--source",
           "synthetic", "--hand", "stdout", "--duration", str(seconds), "--summary-every", "2"]
    print("running: trr-edge " + " ".join(cmd[3:]), flush=True)
    return subprocess.call(cmd)
