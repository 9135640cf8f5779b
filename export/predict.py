"""Offline prediction with a bundle: batch features and ONNX Runtime."""

import numpy as np

from edge.bundle import load_bundle
from edge.errors import UserError
from edge.features import batch_features, make_sequences
from edge.model import Model
from export.recordings import read_recording


def predict_recording(bundle_path, recording_path, step=None, quantized=False):
    """Angles of every sequence of a recording.

    Raises
    ------
    UserError
        A step that does not divide the hop, a recording shorter than one sequence, or any
        problem of the bundle or the recording.

    Returns
    -------
    t : ndarray of int, shape (n,)
        Sample index of the last sample of each prediction's newest window.
    angles : ndarray, shape (n, n_joints), degrees
    """
    bundle = load_bundle(bundle_path)
    spec = bundle.spec
    if step is not None and (step <= 0 or spec.hop % step):
        allowed = ", ".join(str(d) for d in range(spec.hop, 0, -1) if spec.hop % d == 0)
        raise UserError(f"--step {step}: a step must divide the bundle's hop ({spec.hop} "
                        f"samples); use one of {allowed}")
    rec = read_recording(recording_path)
    bundle.check_source(rec.fs, rec.emg.shape[0])
    if rec.n_times < spec.context:
        raise UserError(f"{recording_path} is {rec.n_times / rec.fs:.2f} s long ({rec.n_times} "
                        f"samples); a prediction needs at least {spec.context / spec.fs:.2f} s "
                        f"({spec.context} samples, one sequence of windows): use a longer "
                        "recording")
    ends, feats = batch_features(bundle.spec, bundle.state, rec.emg, step=step)
    t, seqs = make_sequences(bundle.spec, ends, feats, step=step)
    angles = Model(bundle, quantized=quantized).predict_batched(seqs.astype(np.float32))
    return t, angles
