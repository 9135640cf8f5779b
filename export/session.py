""""Train in the break": record a session, then synchronise, train, bundle, check, deploy.

:func:`run_session` is ``trr-export session``. In one directory ``OUT``:

1. ``record`` (:func:`export.labels.record.record`): EMG and camera labels for ``minutes``,
   synchronised at the end when the recording is long enough -> ``OUT/recording.fif``,
   ``landmarks.npz``, ``emg_clock.npz``, ``session.json``;
2. train TRR with the paper's recipe on the first part of the recording (``1 - holdout``;
   ``BAD_*`` spans left out) -> ``OUT/run/``;
3. freeze the bundle -> ``OUT/bundle/`` (ONNX, verified against PyTorch by the writer);
4. check it as the device does (``trr-edge check``: hashes, meaning, model session);
5. predict the whole recording with the bundle and score only the held-out part (predictions
   whose every window lies after the cut), in degrees: what the person should expect from EMG
   alone;
6. with ``deploy``: put the bundle in the device's bundle directory
   (:func:`edge.bundle.deploy.deploy_bundle`: a new directory, then an atomic switch of
   ``current``) and say how to make the running daemon take it (``systemctl reload trr-edge``).

Every output location is checked before the recording starts, so an hour of work is never
refused at the end; nothing is replaced without ``force``. A recording that ended early
(Ctrl-C, a stalled camera, a lost armband) is kept, and training is skipped with a message
that says how to train it later.
"""

import logging
from dataclasses import dataclass
from pathlib import Path

from edge.bundle import load_bundle
from edge.bundle.deploy import deploy_bundle
from edge.errors import UserError
from edge.model import Model
from export.bundle_writer import check_bundle_out, write_bundle
from export.labels.record import check_session_dir, record
from export.predict import predict_angles, score_prediction
from export.recordings import read_recording
from export.train import TrainConfig, check_run_dir, save_run, train_model

log = logging.getLogger(__name__)

BANDS = {"paper": "trr", "simplified": "trr-simplified"}


@dataclass
class SessionOutcome:
    """What :func:`run_session` produced."""

    exit_code: int
    out: Path
    bundle: Path = None
    heldout: object = None  # export.predict.Score over the held-out part, or None
    deployed: object = None  # edge.bundle.deploy.Deployed, or None


def _check_outputs(out, force):
    """Every location the session writes, checked up front."""
    out = check_session_dir(out, force)
    check_run_dir(out / "run", force)
    check_bundle_out(out / "bundle", force)
    return out


def heldout_score(bundle, rec, cut):
    """Score of the bundle's predictions whose windows all lie at or after sample ``cut``."""
    t, angles = predict_angles(bundle, rec)
    keep = t - bundle.spec.context + 1 >= cut
    if not keep.any():
        return None
    return score_prediction(rec, t[keep], angles[keep], bundle.joints.names)


def run_session(out, minutes=8.0, holdout=0.2, epochs=200, bands="paper", seed=0,
                deploy=None, force=False, progress=print, **record_options):
    """Record, synchronise, train, bundle, check, score and optionally deploy.

    Parameters
    ----------
    out : path
        The session directory.
    minutes : float
        Length of the recording.
    holdout : float
        Share of the recording (its end) kept out of training to report the error, in (0, 0.5].
    epochs, bands, seed
        As for ``trr-export train``.
    deploy : path, optional
        The device's bundle directory (e.g. ``/var/lib/trr-edge``).
    **record_options
        Passed to :func:`export.labels.record.record` (source, camera, hand, preview, view,
        config, labels, ...).

    Returns
    -------
    SessionOutcome
    """
    if not 0 < holdout <= 0.5:
        raise UserError(f"--holdout {holdout:g} must be a share of the recording in (0, 0.5], "
                        "e.g. 0.2 for the last fifth")
    if bands not in BANDS:
        raise UserError(f"--bands must be one of {', '.join(BANDS)}, got {bands!r}")
    if deploy is not None:
        deploy = Path(deploy)
        if deploy.exists() and not deploy.is_dir():
            raise UserError(f"--deploy {deploy} is not a directory; give the device's bundle "
                            "directory, e.g. /var/lib/trr-edge")
    out = _check_outputs(out, force)

    progress(f"[1/5] recording {minutes:g} min into {out}")
    result = record(out, minutes=minutes, force=force, progress=progress, **record_options)
    if result.exit_code != 0:
        progress(f"recording ended early ({result.status}: {result.message}); what was recorded "
                 f"is in {out}. Train on it later with: trr-export train --data {out} "
                 f"--out {out / 'run'}")
        return SessionOutcome(result.exit_code, out)

    rec = read_recording(out / "recording.fif")
    cut = int(round(rec.n_times * (1.0 - holdout)))
    bad = rec.bad_mask()
    rec.require_labels(bad[:cut], what="training")
    progress(f"[2/5] training on the first {cut / rec.fs / 60:.1f} min; the last "
             f"{(rec.n_times - cut) / rec.fs / 60:.1f} min are held out")
    cfg = TrainConfig(epochs=epochs, seed=seed)
    trained = train_model(BANDS[bands], [(rec.emg[:, :cut], rec.angles[:, :cut], bad[:cut])],
                          cfg, progress=progress, fs=rec.fs, joint_names=rec.joint_names)
    save_run(trained, out / "run", [out.name], cfg,
             extra={"session": str(out), "heldout_from_sample": cut}, overwrite=force)

    progress("[3/5] freezing the bundle")
    write_bundle(out / "run", out / "bundle", progress=progress, overwrite=force)

    progress("[4/5] checking the bundle as the device does")
    bundle = load_bundle(out / "bundle")
    Model(bundle)
    progress(bundle.summary())

    progress("[5/5] held-out error")
    score = heldout_score(bundle, rec, cut)
    if score is None:
        progress("held-out part: no prediction with a valid label (no hand seen there?); no "
                 "error to report")
    else:
        progress(f"held-out (last {(rec.n_times - cut) / rec.fs / 60:.1f} min): "
                 + score.summary())
    deployed = None
    if deploy is not None:
        deployed = deploy_bundle(out / "bundle", deploy)
        progress(f"deployed to {deployed.bundle_dir}; {deployed.current} -> {deployed.target}. "
                 "A running daemon takes it with: sudo systemctl reload trr-edge")
        progress(f"or run it by hand: trr-edge run --bundle {deployed.current}")
    else:
        progress(f"run it: trr-edge run --bundle {out / 'bundle'} --hand serial:/dev/ttyACM0")
    return SessionOutcome(0, out, out / "bundle", score, deployed)
