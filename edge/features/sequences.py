"""Sequences of window vectors, the model's input, in a batch form and a streaming form.

A sequence is ``seq_len`` window vectors ``hop`` samples apart, oldest first, labelled
with the newest window's last sample.  Owns :func:`make_sequences` (every sequence of a
recording's windows) and :class:`SequenceBuffer` (the last windows of a stream, read out
as the newest sequence); both take the window grid of a step (a divisor of the hop).
"""

import numpy as np


def make_sequences(spec, ends, features, step=None):
    """Stack window vectors into sequences of ``seq_len`` windows ``hop`` apart.

    Parameters
    ----------
    ends : ndarray, shape (n_windows,)
        Window ends on the ``step`` grid, as from :func:`batch_features`.
    features : ndarray, shape (n_windows, n_features)

    Returns
    -------
    seq_ends : ndarray, shape (n_sequences,)
        Last sample of each sequence's newest window.
    sequences : ndarray, shape (n_sequences, seq_len, n_features)
        Oldest window first.
    """
    step = spec.check_step(step)
    ratio = spec.hop // step
    span = (spec.seq_len - 1) * ratio
    n = len(ends) - span
    if n <= 0:
        return ends[:0], np.empty((0, spec.seq_len, features.shape[-1]))
    idx = np.arange(span, len(ends))[:, None] - ratio * np.arange(spec.seq_len - 1, -1, -1)
    return ends[span:], features[idx]


class SequenceBuffer:
    """The last windows of a stream, assembled into model input sequences.

    Parameters
    ----------
    spec : FeatureSpec
    step : int
        Samples between consecutive windows pushed in.
    """

    def __init__(self, spec, step=None):
        self.spec = spec
        self.step = spec.check_step(step)
        self.ratio = spec.hop // self.step
        self.size = (spec.seq_len - 1) * self.ratio + 1
        self._vecs = np.zeros((self.size, spec.n_features))
        self._valid = np.zeros(self.size, dtype=bool)
        self._ends = np.zeros(self.size, dtype=np.int64)
        # for each slot of the newest window, the slots of its sequence, oldest first
        back = self.ratio * np.arange(spec.seq_len - 1, -1, -1)
        self._takes = np.mod(np.arange(self.size)[:, None] - back, self.size)
        self.reset()

    def reset(self):
        self._head = 0
        self._n = 0
        self._valid[:] = False

    def append(self, end, vector, valid=True):
        """Add the newest window."""
        self._vecs[self._head] = vector
        self._valid[self._head] = valid
        self._ends[self._head] = end
        self._head = (self._head + 1) % self.size
        self._n += 1

    def replace(self, ends, vectors, valid):
        """Overwrite the cached vectors of the windows ending at ``ends`` (the adaptation's
        switch: the windows a coming sequence holds, recomputed in the new geometry).

        A window that was invalid stays invalid; one whose recomputation failed
        (``valid`` False) becomes invalid.  Windows not among ``ends`` are untouched.
        """
        held = min(self._n, self.size)
        slots = (self._head - 1 - np.arange(held)) % self.size
        for k, end in enumerate(np.asarray(ends).tolist()):
            for j in slots[self._ends[slots] == end]:
                self._vecs[j] = vectors[k]
                self._valid[j] = self._valid[j] and bool(valid[k])

    def ready(self):
        """True when the newest ``seq_len`` hop-spaced windows exist and are all valid."""
        if self._n < self.size:
            return False
        return bool(self._valid[self._takes[(self._head - 1) % self.size]].all())

    def sequence(self, out):
        """Write the newest sequence, oldest window first, into ``out`` (seq_len, n_features).

        Returns
        -------
        end : int
            Last sample of the newest window.
        """
        newest = (self._head - 1) % self.size
        np.take(self._vecs, self._takes[newest], axis=0, out=out)
        return int(self._ends[newest])
