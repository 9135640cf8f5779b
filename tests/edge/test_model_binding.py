"""One sequence at a time through the model's I/O binding equals a plain session run."""

import numpy as np

from edge.bundle import INPUT_NAME, OUTPUT_NAME, load_bundle
from edge.model import Model


def test_predict_one_runs_through_the_binding_and_equals_session_run(tiny_bundle):
    bundle = load_bundle(tiny_bundle / "bundle")
    model = Model(bundle)
    assert model._binding is not None  # the one-sequence path uses preallocated buffers
    rng = np.random.default_rng(0)
    seqs = rng.standard_normal((3, bundle.spec.seq_len, bundle.spec.n_features))
    got = [model.predict_one(s) for s in seqs]  # float64 in, as the pipeline may pass
    for s, g in zip(seqs, got, strict=True):
        want = model.session.run([OUTPUT_NAME], {INPUT_NAME: s[None].astype(np.float32)})[0][0]
        np.testing.assert_array_equal(g, want)  # and each result is its own array
    assert got[0].shape == (bundle.n_joints,) and not np.shares_memory(got[0], got[1])
    np.testing.assert_array_equal(model.predict_batched(seqs.astype(np.float32)),
                                  np.stack(got))
