"""What the network is fed: the fitted feature state and the labelled sequences.

:class:`FeatureMaker` fits the feature state (z-score, references; per recording with
re-centring; the TDF or raw-EMG scale for those kinds) on training EMG and turns a recording
into sequences with the one batch feature core of :mod:`edge.features` (raw-EMG kinds:
:mod:`edge.rawemg`).  :func:`labelled_sequences` pairs the sequences with their targets and
leaves out those whose target sample is bad or NaN; :func:`rotated_training_sequences` makes
the electrode-rotation copies of the augmentation.  The rules (labels, re-centring,
augmentation, raw-EMG inputs) are those of :mod:`export.train`.
"""

from dataclasses import dataclass

import numpy as np

from edge.features import (
    FeatureSpec,
    FeatureState,
    band_covariances,
    batch_features,
    covariances_to_features,
    fit_recentred,
    fit_state,
    fit_zscore,
    make_sequences,
    rotate_covariances,
    tangent_distances,
)
from edge.rawemg import INPUTS as RAW_INPUTS
from edge.rawemg import fit_raw_scale, raw_windows, sequence_ends
from edge.rawemg import standardised as raw_standardised
from edge.tdf import fit_tdf_scale, tdf_features
from export.kinds import MODEL_KINDS
from export.train.config import augment_refusal

ROTATION_SHIFTS = (1, -1)  # electrodes; the emg2pose augmentation's +-1


class FeatureMaker:
    """Fits the feature state on training EMG and turns recordings into sequences.

    Parameters
    ----------
    kind : str
        A key of :data:`MODEL_KINDS`.
    zscore : {"pooled", "per-subject"}
        Which statistics a recording that was not trained on is featurised with: the
        stored (pooled) state, or its own (the paper's cross-subject setting: its own
        z-score, and with ``recentre`` also its own reference, i.e. re-centring over the
        whole recording; without ``recentre`` the training references).  Without
        ``recentre`` it also chooses how the references are fitted (see
        :func:`edge.features.fit_state`).
    recentre : bool
        Re-centre every training recording (group) on its own state (:mod:`export.train`).
        Ignored by TDF and raw-EMG models.
    fs : float
        Sampling rate of the recordings (windows of 0.3 s every 0.1 s at any rate).
    n_channels : int
        EMG channels of the recordings.
    stretch : bool
        A study option (``benchmarks.new_person_options``), not in any bundle: after
        re-centring, scale each recording's tangent vectors per band so that their dispersion
        (mean squared norm, the mean squared Riemannian distance to its own mean) is 1; a
        training recording (group) by its own windows, one not trained on by its own whole
        recording. Needs ``recentre``; no device path applies it.
    """

    def __init__(self, kind, zscore="pooled", recentre=True, fs=500.0, n_channels=8,
                 stretch=False):
        if kind not in MODEL_KINDS:
            raise ValueError(f"unknown model {kind!r}; choose from {', '.join(MODEL_KINDS)}")
        if zscore not in ("pooled", "per-subject"):
            raise ValueError(f"zscore must be 'pooled' or 'per-subject', got {zscore!r}")
        self.kind, self.zscore = kind, zscore
        self.info = MODEL_KINDS[kind]
        self.recentre = bool(recentre) and self.info["features"] == "cmts"
        self.spec = FeatureSpec.design(self.info["bands"], fs=fs, n_channels=n_channels)
        self.state = None
        self.tdf_scale = None
        self.raw_scale = None  # raw-EMG kinds: (2, n_channels) mean and std of their input
        self.train_states = None  # with recentre: the own state of each training recording
        self.stretch = bool(stretch)
        if self.stretch and not self.recentre:
            raise ValueError("stretch needs re-centred covariance features (recentre=True)")
        self.train_scales = None  # with stretch: per training recording, the factor per band
        self.train_dispersion = None  # with stretch: pooled training dispersion per band

    def fit(self, emgs, groups=None):
        """Fit on training EMG; ``groups`` labels the recording each one comes from (parts
        with the same label are re-centred together; default: each its own)."""
        if self.info["features"] == "tdf":
            self.tdf_scale = fit_tdf_scale(self.spec, emgs)
        elif self.info["features"] in RAW_INPUTS:
            self.raw_scale = fit_raw_scale(self.spec, emgs, self.info["features"])
        elif self.recentre:
            self.state, self.train_states = fit_recentred(
                self.spec, emgs, groups, per_recording_zscore=self.zscore == "per-subject")
            if self.stretch:
                self._fit_dispersion(emgs, groups)
        else:
            self.state = fit_state(self.spec, emgs,
                                   per_recording_zscore=self.zscore == "per-subject")
        return self

    def _fit_dispersion(self, emgs, groups):
        """The stretch factors: per band, one over the root of the dispersion of each
        training group's re-centred vectors (pooled over the group's recordings)."""
        groups = list(range(len(emgs))) if groups is None else list(groups)
        sq = [(tangent_distances(self.spec, batch_features(self.spec, s, e)[1]) ** 2)
              for e, s in zip(emgs, self.train_states, strict=True)]
        by_group = {g: np.concatenate([q for q, k in zip(sq, groups, strict=True) if k == g])
                    .mean(axis=0) for g in dict.fromkeys(groups)}
        self.train_dispersion = np.concatenate(sq).mean(axis=0)
        self.train_scales = [1.0 / np.sqrt(by_group[g]) for g in groups]

    def _own(self, emg):
        """The fitted state to use for one recording that was not trained on."""
        if self.raw_scale is not None:
            return self.raw_scale if self.zscore == "pooled" else fit_raw_scale(
                self.spec, [emg], self.info["features"])
        if self.zscore == "pooled":
            return self.state if self.tdf_scale is None else self.tdf_scale
        if self.tdf_scale is not None:
            return fit_tdf_scale(self.spec, [emg])
        if self.recentre:  # its own z-score and own reference: re-centred on itself
            return fit_state(self.spec, [emg])
        # the recording's own z-score (unsupervised: EMG only), the training references
        mean, std = fit_zscore(self.spec, [emg])
        return FeatureState(mean, std, self.state.reference, self.state.reference_invsqrt)

    def training_state(self, i):
        """The state of training recording ``i`` (its own with ``recentre``)."""
        if self.raw_scale is not None:
            return self.raw_scale
        if self.train_states is not None:
            return self.train_states[i]
        return self.state if self.tdf_scale is None else self.tdf_scale

    def training_scale(self, i):
        """The stretch factor per band of training recording ``i`` (None without stretch)."""
        return None if self.train_scales is None else self.train_scales[i]

    def _scaled(self, f, scale):
        """Window vectors ``f`` with each band's block times ``scale[b]``; without a scale
        and with stretch, the recording's own factor (dispersion 1)."""
        if scale is None:
            if not self.stretch:
                return f
            scale = 1.0 / np.sqrt((tangent_distances(self.spec, f) ** 2).mean(axis=0))
        n = len(f)
        return (f.reshape(n, self.spec.n_bands, -1) * np.asarray(scale)[:, None]).reshape(n, -1)

    def sequences(self, emg, state=None, scale=None):
        """Sequences of a whole recording, with ``state`` (default: see ``zscore``) and,
        with stretch, the factor per band ``scale`` (default: the recording's own).

        Returns
        -------
        ends : ndarray, shape (n_sequences,)
        x : ndarray, shape (n_sequences, seq_len, n_features), float32
            Raw-EMG kinds: ``(n_sequences, context, n_channels)``.
        """
        if self.info["features"] in RAW_INPUTS:
            z, ends = self.raw_signal(emg, state)
            return ends, raw_windows(z, ends, self.spec.context)
        state = self._own(emg) if state is None else state
        if self.info["features"] == "tdf":
            ends, f = tdf_features(self.spec, state, emg)
        else:
            ends, f = batch_features(self.spec, state, emg)
            f = self._scaled(f, scale)
        ends, x = make_sequences(self.spec, ends, f)
        return ends, x.astype(np.float32)

    def raw_signal(self, emg, state=None):
        """Raw-EMG kinds: the z-scored input signal of a recording and its sequence ends.

        Returns
        -------
        z : ndarray, shape (n_times, n_channels), float32
        ends : ndarray, shape (n_sequences,)
        """
        state = self._own(emg) if state is None else state
        z = raw_standardised(self.spec, state, emg, self.info["features"])
        return z, sequence_ends(self.spec, len(z))

    def rotated_sequences(self, emg, state, shift, scale=None):
        """Sequences of a recording whose windows' covariances are rotated by ``shift``
        electrodes (``P C P^T``, :func:`edge.features.rotate_covariances`), tangent vectors
        at ``state``'s reference (with stretch times ``scale``); the same ends as
        :meth:`sequences`."""
        if self.info["features"] != "cmts":
            raise augment_refusal(self.kind)
        ends, covs = band_covariances(self.spec, state, emg)
        f = self._scaled(covariances_to_features(rotate_covariances(covs, shift), state),
                         scale)
        ends, x = make_sequences(self.spec, ends, f)
        return ends, x.astype(np.float32)



def split_part(part):
    """``(emg, angles, bad or None)`` of a training part given with or without its mask."""
    if len(part) == 3:
        return part
    emg, ang = part
    return emg, ang, None


def valid_targets(angles, ends, bad=None):
    """True for each sequence end whose label is valid: finite angles, not in ``bad``."""
    ok = np.isfinite(angles[:, ends]).all(axis=0)
    if bad is not None:
        ok &= ~np.asarray(bad, bool)[ends]
    return ok


@dataclass
class Sequences:
    """The labelled sequences of a list of parts (only those with a valid target)."""

    x: np.ndarray  # (n, seq_len, n_features), float32
    y: np.ndarray  # (n, n_joints), degrees
    part: np.ndarray  # (n,) index of the part each sequence comes from
    ends: np.ndarray  # (n,) target sample of each sequence in its part
    n_left_out: int  # sequences without a valid target


def labelled_sequences(maker, parts, training=False):
    """Sequences and targets of ``parts`` for a fitted :class:`FeatureMaker`, without the
    sequences whose target is bad (see :mod:`export.train`).

    ``training``: the parts are the maker's training recordings, in fit order (each is then
    featurised with its own state when re-centred).
    """
    xs, ys, which, kept, left_out = [], [], [], [], 0
    for i, part in enumerate(parts):
        emg, ang, bad = split_part(part)
        ends, x = (maker.sequences(emg, maker.training_state(i), maker.training_scale(i))
                   if training else maker.sequences(emg))
        ok = valid_targets(ang, ends, bad)
        left_out += int((~ok).sum())
        # no copy when every target is valid: raw-EMG sequences are large (see export.train)
        xs.append(x if ok.all() else x[ok])
        ys.append(ang[:, ends[ok]].T)
        which.append(np.full(int(ok.sum()), i))
        kept.append(ends[ok])
    return Sequences(xs[0] if len(xs) == 1 else np.concatenate(xs), np.concatenate(ys),
                     np.concatenate(which), np.concatenate(kept), left_out)


def rotated_training_sequences(maker, parts, seqs, shifts=ROTATION_SHIFTS):
    """For each shift, the rotated copy of every sequence of ``seqs`` (the
    :func:`labelled_sequences` of the training ``parts``), in the same order.

    Returns
    -------
    list of ndarray, each shape like ``seqs.x``
    """
    out = []
    for shift in shifts:
        xs = []
        for i, part in enumerate(parts):
            emg = split_part(part)[0]
            ends, x = maker.rotated_sequences(emg, maker.training_state(i), shift,
                                              maker.training_scale(i))
            xs.append(x[np.isin(ends, seqs.ends[seqs.part == i])])
        out.append(np.concatenate(xs))
    return out
