"""Which recordings an evaluation uses, checked before any training.

:func:`recording_refs` names them as task references (:class:`~export.backends.RecordingRef`):
the data directory's recordings (``--subjects``, the re-donned sessions set aside), or the
first N emg2pose users, each composed into one recording (:mod:`export.emg2pose`).
:func:`describe` reads each once (labels; the intra folds' length) and keeps a light
description, :func:`check_shared` refuses recordings of different set-ups (joints, rate; for
loso the channel count), :func:`cross_pairs` pairs each recording with its re-donned
session for ``--adapt``, and :func:`check_people` checks that every person's sessions can take
the new-person rows (``--protocol loso --adapt S [--calibrate M,...]``).
"""

import logging

import numpy as np

from edge.errors import UserError
from export.backends import RecordingRef
from export.emg2pose import COMPOSE_RULE, index_files, select_sessions
from export.evaluation.protocols import (
    intra_blocks,
    scored_targets,
    spec_at,
    spec_of,
    split_session,
    valid_ends,
)
from export.kinds import MODEL_KINDS
from export.recordings import TRAINED_ANNOTATION, list_recordings
from export.synth import donned_path, split_donned
from export.train import MIN_SEQUENCES

log = logging.getLogger(__name__)


def _emg2pose_refs(files, users):
    """One composed recording per selected emg2pose user (:mod:`export.emg2pose`)."""
    index = index_files(files)
    if not index:
        raise UserError("--users selects emg2pose users, but the data directory holds EMG-FK "
                        ".fif recordings only: name those with --subjects")
    if len(index) < len(files):
        log.info("--users: %d file(s) that are not emg2pose recordings left out",
                 len(files) - len(index))
    by_path = {f.path: f for f in index}
    refs = []
    for user, session, paths in select_sessions(index, users):
        first = by_path[paths[0]]
        context = spec_at(first.fs, first.n_channels).context
        refs.append(RecordingRef.of(user, paths, COMPOSE_RULE, context))
        log.info("--users: %s, session %s: %d file(s)", user, session, len(paths))
    return refs


def recording_refs(data_dir, subjects, users):
    """The recordings to evaluate, as task references."""
    if users is not None:
        if subjects:
            raise UserError("--users and --subjects both choose recordings: give one (--users "
                            "for an emg2pose directory, --subjects for named files)")
        if users < 1:
            raise UserError(f"--users {users}: give at least 1")
        return _emg2pose_refs(list_recordings(data_dir), users)
    files = split_donned(list_recordings(data_dir, subjects), subjects)
    return [RecordingRef.of(f.stem, [f]) for f in files]


def describe(refs, folds=None, adapt_s=None):
    """Read every recording once, before any training, and check what the protocols need
    (labels; with ``folds`` the intra folds' length).  Returns a light description of each:
    the tasks read the recordings again themselves, so a large evaluation does not stay in
    memory here.  With ``adapt_s`` also its two sessions (:func:`split_session`):
    ``marked`` (split at its annotation), ``calibration_s`` and ``heldout_s`` (seconds),
    ``scored`` (the held-out targets after the first ``adapt_s`` s) and
    ``calibration_ends`` (the calibration session's valid sequence ends)."""
    out = []
    for ref in refs:
        rec = ref.load()
        bad = rec.require_labels(what="evaluation")
        if folds is not None:
            intra_blocks(rec, folds)
        spec = spec_of(rec)
        d = {"name": rec.name, "fs": rec.fs, "channels": rec.emg.shape[0],
             "joints": tuple(rec.joint_names), "valid": len(valid_ends(spec, rec, bad))}
        if adapt_s is not None:
            calib, held, marked = split_session(rec, bad)
            d.update(marked=marked, calibration_s=calib[0].shape[1] / rec.fs,
                     heldout_s=held[0].shape[1] / rec.fs,
                     scored=len(scored_targets(spec, held, rec.fs, adapt_s)),
                     calibration_ends=scored_targets(spec, calib, rec.fs, 0.0))
        out.append(d)
    return out


def check_people(descs, adapt_s, calibrate):
    """Raise :class:`UserError` (one line) unless every person's held-out session has targets
    after its first ``adapt_s`` s and every calibration of ``calibrate`` (minutes) fits in
    every calibration session; say once which recordings have no "model trained" annotation
    (split at their middle)."""
    unmarked = [d["name"] for d in descs if not d["marked"]]
    if unmarked:
        log.warning("%s: no '%s' annotation, so split at the middle: the first half is the "
                    "calibration session, the second the held-out one", ", ".join(unmarked),
                    TRAINED_ANNOTATION)
    short = [d for d in descs if not d["scored"]]
    if short:
        d = short[0]
        raise UserError(f"--adapt {adapt_s:g}: the held-out session of {d['name']} (after its "
                        f"split) is {d['heldout_s']:.1f} s long, with no valid target after its "
                        f"first {adapt_s:g} s to score: give a shorter --adapt or leave the "
                        "recording out with --subjects")
    if calibrate:
        d = min(descs, key=lambda d: d["calibration_s"])
        longest = max(calibrate)
        if longest * 60.0 > d["calibration_s"]:
            raise UserError(f"--calibrate {longest:g}: the calibration session of {d['name']} "
                            f"(before its split) is {d['calibration_s'] / 60.0:.2f} min long; "
                            "give minutes up to that (or leave the recording out with "
                            "--subjects)")
        shortest = min(calibrate)
        for d in descs:
            n = int(np.sum(d["calibration_ends"] < round(shortest * 60.0 * d["fs"])))
            if n < MIN_SEQUENCES:
                raise UserError(f"--calibrate {shortest:g}: the first {shortest:g} min of "
                                f"{d['name']}'s calibration session hold {n} sequences with a "
                                f"valid label; a calibration trains on at least "
                                f"{MIN_SEQUENCES}: give more minutes")


def check_shared(descs, protocol):
    """One joint set and rate over all recordings (loso: one channel count too)."""
    keys = ["joints", "fs"] + (["channels"] if protocol == "loso" else [])
    for key in keys:
        values = {d[key] for d in descs}
        if len(values) > 1:
            listed = ", ".join(f"{d['name']}: {_show(key, d[key])}" for d in descs)
            raise UserError(f"the recordings differ in their {_WHAT[key]} ({listed}); one "
                            "evaluation needs recordings of one set-up: choose them with "
                            "--subjects (or evaluate each set in its own --out)")


_WHAT = {"joints": "joints", "fs": "sampling rate", "channels": "EMG channel count"}


def _show(key, value):
    if key == "joints":
        return f"{len(value)} joints {value[0]}..."
    return f"{value:g} Hz" if key == "fs" else f"{value} ch"


def cross_pairs(refs, kinds, adapt_s, required=True):
    """``([(first ref, donned ref)], kinds a bundle can hold)`` for ``--adapt``; checked
    before any training.  ``required`` (intra): no re-donned session is an error; otherwise
    (loso, whose ``--adapt`` also gives the new-person rows) there are just no
    cross-session rows."""
    if adapt_s is None:
        return [], []
    if not adapt_s > 0:
        raise UserError(f"--adapt {adapt_s:g}: the cross-session column adapts on a positive "
                        "number of seconds (e.g. --adapt 60)")
    cross_kinds = [k for k in kinds if MODEL_KINDS[k]["features"] == "cmts"]
    if not cross_kinds:
        raise UserError("--adapt: none of --models can be frozen into a bundle (time-domain "
                        "features); add trr, trr-simplified or mlp-cmts")
    pairs, alone = [], []
    for ref in refs:
        d = donned_path(ref.files[0]) if len(ref.files) == 1 else None
        if d is not None and d.is_file():
            pairs.append((ref, RecordingRef.of(d.stem, [d])))
        else:
            alone.append((ref, d))
    if pairs or required:  # some re-donned: say which recordings have none
        for ref, d in alone:
            log.warning("%s has no re-donned session%s: no cross-session row for it",
                        ref.name, f" {d.name}" if d is not None else "")
    if not pairs and required:
        raise UserError("--adapt needs re-donned sessions next to the recordings "
                        "(Subject_XX_donned.fif): make them with 'trr-export synth --donned' "
                        "or leave out --adapt")
    return pairs, cross_kinds
