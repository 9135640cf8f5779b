""""Train in the break": record a session, then synchronise, train, bundle, check, deploy.

:func:`run_session` is ``trr-export session``. In one directory ``OUT``:

1. ``record`` (:func:`export.labels.record.record`): EMG and camera labels for ``minutes``,
   synchronised at the end when the recording is long enough -> ``OUT/recording.fif``,
   ``landmarks.npz``, ``emg_clock.npz``, ``session.json``; with ``label_delay_ms`` the
   person's known delay replaces the estimate (:func:`apply_label_delay`, written back to
   ``recording.fif``, noted in ``session.json`` under ``label_delay``);
2. train TRR with the paper's recipe on the first part of the recording (``1 - holdout``;
   ``BAD_*`` spans left out) -> ``OUT/run/``; with ``init`` (a population run), calibrate it
   instead (:func:`export.train.finetune`, the calibration schedule): the init is checked in
   the pre-flight (a run of a kind that can be fine-tuned, the armband's channels and rate)
   and recorded in ``session.json``, ``run.json`` and ``verdict.json``, and the planned length
   is :data:`INIT_TRAINING_MINUTES` of training data besides the held-out part;
3. freeze the bundle -> ``OUT/bundle/`` (ONNX, verified against PyTorch by the writer);
4. check it as the device does (``trr-edge check``: hashes, meaning, model session);
5. predict the whole recording with the bundle and score only the held-out part (predictions
   whose every window lies after the cut), in degrees: what the person should expect from EMG
   alone;
6. the deployment checks (:func:`deployment_checks`), printed and written to
   ``OUT/verdict.json``: the held-out error beats the mean pose by a margin
   (:data:`MAX_NMSE`), the labels were synchronised (or their delay given), enough labelled
   minutes went into training (:data:`MIN_LABELLED_MINUTES`) and the held-out part has
   labelled predictions (:data:`MIN_HELDOUT_PREDICTIONS`);
7. with ``deploy``, and only when every check passed (or ``deploy_anyway``, with a warning
   naming the failed ones): put the bundle in the device's bundle directory
   (:func:`edge.bundle.deploy.deploy_bundle`: a new directory, then an atomic switch of
   ``current``) and say how to make the running daemon take it (``systemctl reload
   trr-edge``). A refused deployment returns exit code 1 (what was asked was not done); the
   recording, the run and the bundle are kept, and the output says how to deploy it anyway.

Every output location is checked before the recording starts, so an hour of work is never
refused at the end; nothing is replaced without ``force``. A recording that ended early
(Ctrl-C, a stalled camera, a lost armband) is kept, and training is skipped with a message
that says how to train it later.
"""

import json
import logging
import math
import os
import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from edge.bundle import MANIFEST, load_bundle
from edge.bundle.deploy import check_device_dir, deploy_bundle
from edge.cliutil import output_dir
from edge.errors import UserError
from edge.model import Model
from edge.synthetic import JOINT_NAMES
from export.bundle_writer import check_bundle_out, write_bundle
from export.labels.record import check_session_dir, record
from export.labels.stores import BAD_NO_HAND
from export.labels.stream import disk_full_message, is_disk_full
from export.labels.sync import BAD_SYNC, apply_offset, held_span
from export.predict import predict_angles, score_prediction
from export.recordings import read_recording, write_recording
from export.train import (
    CALIBRATION,
    TrainConfig,
    TrainingInterrupted,
    TrainingTerminated,
    check_init,
    check_run_dir,
    clear_run,
    finetune,
    init_info,
    init_record,
    read_init,
    save_run,
    sigterm_as_interrupt,
    train_model,
)
from export.train.data import MIN_LABELLED_MINUTES, labelled_data
from export.train.runs import run_bytes

log = logging.getLogger(__name__)

BANDS = {"paper": "trr", "simplified": "trr-simplified"}
VERDICT = "verdict.json"
EXIT_REFUSED = 1  # deployment asked for and refused: not done; everything made is kept

# The held-out NMSE a model must reach to be deployed (1.0: the held-out angles' own mean).
# The mean pose of the training part scores 1.02-1.04 on held-out data, models that learned
# little 0.83-0.88 (the under-trained raw-EMG networks of docs/evaluation/baselines.md) and a
# trained TRR 0.16-0.34 on synthetic sessions.  At 0.8 the model explains at least a fifth of
# the angles' variance on EMG it never saw: clearly more than the mean pose, with room for the
# noise of a short held-out part, and not so strict that a usable real-EMG model is refused.
MAX_NMSE = 0.8
# Labelled predictions the held-out NMSE is computed from: 50 are 5 s at the 100 ms hop;
# fewer are one or two finger movements, not an estimate of the error.
MIN_HELDOUT_PREDICTIONS = 50
# A label delay is tens to hundreds of milliseconds (sync searches -400 ... +1000 ms).
MAX_LABEL_DELAY_MS = 5000.0
# Minutes a session records without --minutes: from scratch 8; calibrating a population model
# (--init) the 2 minutes of training data that docs/train.md measured, plus the held-out part
# (2.5 min at --holdout 0.2), so that the labelled-minutes check can pass.
SCRATCH_MINUTES = 8.0
INIT_TRAINING_MINUTES = 2.0
# The labelled minutes a calibration needs at the least (--min-labelled-minutes not given):
# calibrated on 1 minute a population model beats itself alone (on average; for 4 of 6 people)
# and a model of those minutes from scratch (for all 6) (docs/evaluation/new-person.md);
# 2 minutes of training data are planned, so a session that loses some to BAD_* spans (the
# hand out of view, the sync's edge) still passes.
INIT_MIN_LABELLED_MINUTES = 1.0


@dataclass
class SessionOutcome:
    """What :func:`run_session` produced."""

    exit_code: int
    out: Path
    bundle: Path = None
    heldout: object = None  # export.predict.Score over the held-out part, or None
    deployed: object = None  # edge.bundle.deploy.Deployed, or None
    verdict: object = None  # Verdict of the deployment checks, or None


@dataclass(frozen=True)
class Check:
    """One deployment check: its name, whether it passed, the figure, what to do if not."""

    name: str
    passed: bool
    figure: str
    fix: str = ""

    def line(self):
        if self.passed:
            return f"  {self.name}: ok, {self.figure}"
        return f"  {self.name}: FAILED, {self.figure}; {self.fix}"


@dataclass
class Verdict:
    """The deployment checks of a session (:func:`deployment_checks`)."""

    checks: list
    limits: dict = field(default_factory=dict)

    @property
    def passed(self):
        return all(c.passed for c in self.checks)

    @property
    def failed(self):
        return [c for c in self.checks if not c.passed]

    def to_dict(self):
        return {"passed": self.passed, "failed": [c.name for c in self.failed],
                "limits": dict(self.limits), "checks": [asdict(c) for c in self.checks]}


def _length(minutes):
    return f"{minutes * 60:.0f} s" if minutes < 1 else f"{minutes:.1f} min"


def _minutes_check(labelled_min, min_minutes, detection_rate):
    seen = (f" (hand seen in {detection_rate:.0%} of frames)"
            if detection_rate is not None else "")
    # decided on the figure as printed: "2.00 min" (a few held samples short) passes 2
    return Check("labelled minutes", round(labelled_min, 2) >= min_minutes,
                 f"{labelled_min:.2f} min of training data with a valid label{seen}, "
                 f"needs {min_minutes:g} min",
                 "keep the whole hand in the camera's view, with more light, and record "
                 "longer (--minutes)")


def _heldout_check(n_scored, heldout_min):
    return Check("held-out labels", n_scored >= MIN_HELDOUT_PREDICTIONS,
                 f"{n_scored} labelled predictions in the held-out last {_length(heldout_min)}, "
                 f"needs {MIN_HELDOUT_PREDICTIONS}",
                 "keep the whole hand in view until the end of the recording, or record "
                 "longer")


def _sync_check(sync, label_delay_ms):
    sync = sync or {"status": "missing", "reason": "session.json has no sync report"}
    status = sync.get("status", "missing")
    if label_delay_ms is not None:
        est = (f"; replaces the estimate {sync['offset_ms']:+.0f} ms ({status})"
               if "offset_ms" in sync else f"; the estimate was {status}")
        return Check("sync", True, f"label delay given: {label_delay_ms:+.0f} ms "
                     f"(--label-delay-ms){est}")
    if status == "ok":
        return Check("sync", True, f"applied: labels lag the EMG by {sync['offset_ms']:+.0f} "
                     f"ms (correlation {sync['correlation']:.3f})")
    given = ("or give the delay you know with --label-delay-ms MS (measured by 'trr-export "
             "sync' on a longer session with this camera and armband)")
    fixes = {
        "skipped": f"record 2 minutes or more with the fingers moving, {given}",
        "weak": "the EMG and the labels hardly correlate: check the armband (snug, "
                "electrodes on the skin, the arm the camera sees), keep the whole hand in view "
                f"with more light, move the fingers more, and record again; {given}",
        "disagree": f"the delay was not constant: record again without interruptions, {given}",
        "edge": f"the delay may lie outside the search range: {given}",
    }
    corr = f", correlation {sync['correlation']:.3f}" if "correlation" in sync else ""
    reason = sync.get("reason", "")
    figure = f"NOT applied ({status}{corr})"
    if status in ("skipped", "missing") and reason:
        figure += f": {reason.split(':')[0]}"
    return Check("sync", False, figure, fixes.get(status, f"record again, {given}"))


def _error_check(score, max_nmse):
    if score is None:
        return Check("held-out error", False,
                     "not measured: no labelled prediction in the held-out part",
                     "see held-out labels")
    nmse = score.mean_nmse
    # decided on the figure as printed: "NMSE 0.800" passes a limit of 0.8
    return Check("held-out error", round(nmse, 3) <= max_nmse,
                 f"NMSE {nmse:.3f} (1.0 is the mean pose; needs {max_nmse:g} or less), MAE "
                 f"{score.mean_mae:.2f} deg",
                 "the model predicts the angles not clearly better than the mean pose: fix the "
                 "failed checks above if any, check the armband (snug, the same place, "
                 "electrodes on the skin), move the fingers through their range, and record "
                 "again")


def deployment_checks(score, sync, labelled_minutes, heldout_minutes, detection_rate=None,
                      label_delay_ms=None, max_nmse=MAX_NMSE,
                      min_labelled_minutes=MIN_LABELLED_MINUTES):
    """The checks a session's model passes before it is deployed.

    Parameters
    ----------
    score : export.predict.Score or None
        The held-out score (None: no labelled prediction there).
    sync : dict or None
        The sync report of ``session.json`` (``status``, ``offset_ms``, ``correlation``,
        ``reason``).
    labelled_minutes : float
        Minutes of the training part with a valid label.
    heldout_minutes : float
        Length of the held-out part, for the message.
    detection_rate : float, optional
        Share of camera frames with a hand (``session.json``), for the message.
    label_delay_ms : float, optional
        The delay the person gave (``--label-delay-ms``); the sync check then passes.
    max_nmse, min_labelled_minutes : float
        The limits (:data:`MAX_NMSE`, :data:`MIN_LABELLED_MINUTES`).

    Returns
    -------
    Verdict
        In the order: labelled minutes, held-out labels, sync, held-out error.
    """
    checks = [_minutes_check(labelled_minutes, min_labelled_minutes, detection_rate),
              _heldout_check(score.n_scored if score is not None else 0, heldout_minutes),
              _sync_check(sync, label_delay_ms),
              _error_check(score, max_nmse)]
    return Verdict(checks, {"max_nmse": max_nmse, "min_labelled_minutes": min_labelled_minutes,
                            "min_heldout_predictions": MIN_HELDOUT_PREDICTIONS})


def apply_label_delay(rec, delay_ms, applied_shift=0):
    """``rec`` with its labels moved so that they lag by ``delay_ms`` in all.

    ``applied_shift`` (samples) is what the session's synchronisation already applied to
    ``rec``; the rest is applied as :func:`export.labels.sync.sync_recording` would, the
    ``BAD_no_hand`` spans move with the labels (they are on the labels' clock) and
    ``BAD_sync`` marks the held samples.

    Returns
    -------
    rec : Recording
        ``rec`` itself when nothing moves.
    shift : int
        The total shift in samples.
    """
    shift = int(round(delay_ms * rec.fs / 1000.0))
    delta = shift - int(applied_shift)
    if delta == 0:
        return rec, shift
    n, fs = rec.n_times, rec.fs
    ann = []
    for onset, duration, desc in rec.annotations:
        if desc == BAD_SYNC:
            continue
        if desc == BAD_NO_HAND:
            s, e = int(round(onset * fs)), int(round((onset + duration) * fs))
            s, e = max(0, s - delta), min(n, e - delta)
            if e > s:
                ann.append((s / fs, (e - s) / fs, desc))
            continue
        ann.append((onset, duration, desc))
    # the held samples of the whole shift, and those of this step (the start of a smaller
    # shift than the one applied): neither holds a label of its own
    for s, e in {held_span(n, shift), held_span(n, delta)}:
        if e > s:
            ann.append((s / fs, (e - s) / fs, BAD_SYNC))
    return replace(rec, angles=apply_offset(rec.angles, delta), annotations=sorted(ann)), shift


def _replace_file(path, write):
    """Write ``path`` through a temporary directory beside it and rename it into place."""
    tmp = path.parent / f".session-writing-{os.getpid()}"
    try:
        tmp.mkdir(exist_ok=True)
        write(tmp / path.name)
        os.replace(tmp / path.name, path)
    except OSError as exc:
        raise UserError(f"cannot write {path}: {exc.strerror or exc}; make {path.parent} "
                        "writable and run the session again") from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _write_json(path, doc):
    _replace_file(path, lambda p: p.write_text(json.dumps(doc, indent=2) + "\n"))


def _given_delay(out, rec, summary, delay_ms, progress):
    """Apply the person's label delay to the session's recording (written back)."""
    sync = summary.get("sync") or {}
    applied = int(sync.get("applied_shift", 0)) if sync.get("status") == "ok" else 0
    moved, shift = apply_label_delay(rec, delay_ms, applied)
    if moved is not rec:
        _replace_file(out / "recording.fif", lambda p: write_recording(moved, p))
    summary["label_delay"] = {"given_ms": float(delay_ms), "shift": shift,
                              "estimate_applied_shift": applied,
                              "note": "the delay given with --label-delay-ms replaces the "
                                      "estimate; recording.fif holds the labels moved by it"}
    _write_json(out / "session.json", summary)
    progress(f"label delay given: {delay_ms:+.0f} ms ({shift} samples) applied instead of the "
             f"estimate (sync {sync.get('status', 'missing')})")
    return moved


def _check_outputs(out, force):
    """Every location the session writes, checked up front."""
    out = check_session_dir(out, force)
    output_dir(out, force, (VERDICT,))
    check_run_dir(out / "run", force)
    check_bundle_out(out / "bundle", force)
    return out


def _check_limits(deploy, deploy_anyway, label_delay_ms, max_nmse, min_labelled_minutes):
    if deploy_anyway and deploy is None:
        raise UserError("--deploy-anyway overrides the checks of --deploy DIR; give the "
                        "device's bundle directory with --deploy, e.g. /var/lib/trr-edge")
    if label_delay_ms is not None and not (math.isfinite(label_delay_ms)
                                           and abs(label_delay_ms) <= MAX_LABEL_DELAY_MS):
        raise UserError(f"--label-delay-ms {label_delay_ms:g} is not a label delay; give the "
                        f"delay in milliseconds within +-{MAX_LABEL_DELAY_MS:g}, e.g. 120 "
                        "(positive: the labels lag the EMG)")
    if not (math.isfinite(max_nmse) and 0 < max_nmse <= 1):
        raise UserError(f"--max-nmse {max_nmse:g} must be in (0, 1] (1.0 is the mean pose), "
                        f"e.g. {MAX_NMSE:g}")
    if not (math.isfinite(min_labelled_minutes) and min_labelled_minutes >= 0):
        raise UserError(f"--min-labelled-minutes {min_labelled_minutes:g} must be 0 or more, "
                        f"e.g. {MIN_LABELLED_MINUTES:g}")


def heldout_score(bundle, rec, cut):
    """Score of the bundle's predictions whose windows all lie at or after sample ``cut``."""
    t, angles = predict_angles(bundle, rec)
    keep = t - bundle.spec.context + 1 >= cut
    if not keep.any():
        return None
    return score_prediction(rec, t[keep], angles[keep], bundle.joints.names)


def planned_minutes(minutes, holdout, init):
    """The session's length: ``minutes``, or without it :data:`SCRATCH_MINUTES` (from
    scratch) or :data:`INIT_TRAINING_MINUTES` of training data plus the held-out part (with
    ``init``)."""
    if minutes is not None:
        return minutes
    return INIT_TRAINING_MINUTES / (1.0 - holdout) if init is not None else SCRATCH_MINUTES


def check_session_init(init, bands):
    """The pre-flight of ``session --init RUN`` before the source opens: RUN holds a run of a
    kind that can be fine-tuned, with the ``bands`` asked (``"paper"``: any).  Returns
    ``(init_dir, its check_init info, what the session records of it)``."""
    init_dir = Path(init)
    flag = f"--init {init}"
    run = read_init(init_dir, flag)
    info = init_info(run)
    check_init(info, bands=None if bands == "paper" else bands, name=flag)
    return init_dir, info, init_record(init_dir, run)


def run_session(out, minutes=None, holdout=0.2, epochs=None, bands="paper", seed=0,
                deploy=None, force=False, progress=print, deploy_anyway=False,
                label_delay_ms=None, max_nmse=MAX_NMSE,
                min_labelled_minutes=None, init=None, **record_options):
    """Record, synchronise, train, bundle, check, score and deploy when the checks pass.

    Parameters
    ----------
    out : path
        The session directory.
    minutes : float, optional
        Length of the recording (default :func:`planned_minutes`: 8, or with ``init`` 2 minutes
        of training data plus the held-out part).
    holdout : float
        Share of the recording (its end) kept out of training to report the error, in (0, 0.5].
    epochs, bands, seed
        As for ``trr-export train`` (``epochs`` None: 200, or with ``init`` the calibration
        schedule's).
    init : path, optional
        A run (a population model) to calibrate on the session instead of training from
        scratch (``trr-export train --init``).
    deploy : path, optional
        The device's bundle directory (e.g. ``/var/lib/trr-edge``); the bundle is deployed
        there only when every deployment check passes.
    deploy_anyway : bool
        Deploy also when checks failed (a warning names them); needs ``deploy``.
    label_delay_ms : float, optional
        The labels' known delay behind the EMG: applied instead of the estimate, and the sync
        check passes.
    max_nmse : float
        The held-out NMSE the model must reach (:data:`MAX_NMSE`).
    min_labelled_minutes : float, optional
        Minutes of labelled training data needed (None: :data:`MIN_LABELLED_MINUTES`, or with
        ``init`` :data:`INIT_MIN_LABELLED_MINUTES`).
    **record_options
        Passed to :func:`export.labels.record.record` (source, camera, hand, preview, view,
        config, labels, ...).

    Returns
    -------
    SessionOutcome
        ``exit_code`` 0, or :data:`EXIT_REFUSED` when ``deploy`` was refused by the checks,
        or the recording's exit code when it ended early, or 130 / 143 when Ctrl-C / SIGTERM
        stopped the training step (after its first epoch the run so far is kept in
        ``OUT/run``; a SIGTERM after training had finished waits until the finished run is
        saved, then stops the session before the bundle).
    """
    if not 0 < holdout <= 0.5:
        raise UserError(f"--holdout {holdout:g} must be a share of the recording in (0, 0.5], "
                        "e.g. 0.2 for the last fifth")
    if bands not in BANDS:
        raise UserError(f"--bands must be one of {', '.join(BANDS)}, got {bands!r}")
    if min_labelled_minutes is None:
        min_labelled_minutes = (MIN_LABELLED_MINUTES if init is None else
                                INIT_MIN_LABELLED_MINUTES)
    _check_limits(deploy, deploy_anyway, label_delay_ms, max_nmse, min_labelled_minutes)
    init_dir = init_doc = None
    later = ""  # how to train the recording later
    if init is not None:
        if Path(init).resolve() == (Path(out) / "run").resolve():
            raise UserError(f"--init {init} is the run this session writes (--out {out}): it "
                            "would be replaced before it is calibrated; give the population "
                            "run's own directory")
        init_dir, info, init_doc = check_session_init(init, bands)
        later = f" --init {init}"

        def check_source(src):  # after the pre-flight, before anything is recorded
            check_init(info, n_channels=src.n_channels, joint_names=JOINT_NAMES, fs=src.fs,
                       name=f"--init {init}")
            progress(f"pre-flight: init ok ({init_doc['kind']} run {init_dir}, "
                     f"{info['n_channels']} channels at {info['fs']:g} Hz, trained on "
                     f"{len(init_doc['people'])} recording(s))")

        record_options["check_source"] = check_source
    minutes = planned_minutes(minutes, holdout, init)
    if deploy is not None:  # the device's directory too, before the recording
        try:
            deploy = check_device_dir(deploy)
        except UserError as exc:
            raise UserError(f"--deploy: {exc}") from None
    out = _check_outputs(out, force)
    if force:
        # nothing of an older session may stand beside this one: its verdict, its run, its
        # bundle (a session that ends early would leave them, and the commands it prints
        # would be refused)
        (out / VERDICT).unlink(missing_ok=True)
        clear_run(out / "run")
        if (out / "bundle" / MANIFEST).is_file():
            shutil.rmtree(out / "bundle")

    progress(f"[1/6] recording {minutes:g} min into {out}")
    result = record(out, minutes=minutes, force=force, progress=progress, **record_options)
    if result.exit_code != 0:
        progress(f"recording ended early ({result.status}: {result.message}); what was recorded "
                 f"is in {out}. Train on it later with: trr-export train --data {out} "
                 f"--out {out / 'run'}{later}")
        return SessionOutcome(result.exit_code, out)

    summary = dict(result.summary or {})
    if init_doc is not None:
        summary["init"] = init_doc
        _write_json(out / "session.json", summary)
    rec = read_recording(out / "recording.fif")
    if label_delay_ms is not None:
        rec = _given_delay(out, rec, summary, label_delay_ms, progress)
    cut = int(round(rec.n_times * (1.0 - holdout)))
    bad = rec.bad_mask()
    rec.require_labels(bad[:cut], what="training")
    labelled_min = float((~bad[:cut]).sum() / rec.fs / 60.0)
    heldout_min = (rec.n_times - cut) / rec.fs / 60.0
    what = "training" if init is None else f"calibrating {init} (a {init_doc['kind']} run)"
    progress(f"[2/6] {what} on the first {cut / rec.fs / 60:.1f} min ({labelled_min:.1f} min "
             f"labelled); the last {heldout_min:.1f} min are held out")
    progress(labelled_data("recording.fif (training part)", bad[:cut], rec.fs).line())
    if init is None:
        cfg = TrainConfig(epochs=200 if epochs is None else epochs, seed=seed)
    else:
        cfg = CALIBRATION.train_config(seed=seed, epochs=epochs)
    extra = {"session": str(out), "heldout_from_sample": cut, "label_delay_ms": label_delay_ms,
             "labelled_minutes": round(labelled_min, 4),
             **({"init": init_doc} if init_doc is not None else {})}

    unwritten = []

    def checkpoint(trained, loop_state):
        # every improving epoch: a SIGKILL or a power cut keeps the best weights so far; one
        # that cannot be written is a warning (once), training goes on and the end saves again
        try:
            save_run(trained, out / "run", [out.name], cfg, extra=extra, overwrite=True)
        except OSError as exc:
            if not unwritten:
                log.warning("checkpoint of epoch %d not written to %s (%s); training goes on, "
                            "the finished run is saved at the end", loop_state["epoch"],
                            out / "run", exc.strerror or exc)
            unwritten.append(loop_state["epoch"])

    def save(trained):
        try:
            save_run(trained, out / "run", [out.name], cfg, extra=extra, overwrite=True)
        except OSError as exc:
            then = ("train the recording again with: trr-export train --data "
                    f"{out} --out RUN{later}")
            if is_disk_full(exc):
                raise UserError(disk_full_message(out / "run", run_bytes(trained), then)) from exc
            raise UserError(f"cannot write the run to {out / 'run'} ({exc.strerror or exc}): "
                            f"make it writable, then {then}") from exc

    clear_run(out / "run")  # --force: no file of an older run stays beside the new checkpoints
    # SIGTERM in the break ends training as Ctrl-C does; once the loop has ended it waits until
    # the run is saved (export.train.loop, hold_sigterm), then the session stops there
    with sigterm_as_interrupt() as sigterm:
        try:
            parts = [(rec.emg[:, :cut], rec.angles[:, :cut], bad[:cut])]
            if init is None:
                trained = train_model(BANDS[bands], parts, cfg, progress=progress, fs=rec.fs,
                                      joint_names=rec.joint_names, on_checkpoint=checkpoint)
            else:
                trained = finetune(init_dir, parts, cfg, fs=rec.fs, joint_names=rec.joint_names,
                                   progress=progress, on_checkpoint=checkpoint)
        except TrainingTerminated:  # raised only before an epoch finished: nothing written
            progress(f"training stopped by SIGTERM before its first epoch finished: no run "
                     f"kept; train the recording later with: trr-export train --data {out} "
                     f"--out {out / 'run'}{later}")
            return SessionOutcome(143, out)
        except TrainingInterrupted as exc:
            save(exc.trained)
            h = exc.history
            stopped = "SIGTERM" if exc.signal == "SIGTERM" else "Ctrl-C"
            progress(f"training stopped by {stopped}: the best weights so far (epoch "
                     f"{h['best_epoch']} of {h['epochs_run']} finished) are in {out / 'run'}, "
                     f"marked interrupted; freeze them with: trr-export bundle --run "
                     f"{out / 'run'} --out {out / 'bundle'}")
            return SessionOutcome(143 if exc.signal == "SIGTERM" else 130, out)
        except KeyboardInterrupt:  # Ctrl-C before the first epoch finished: nothing written
            progress(f"training stopped by Ctrl-C before its first epoch finished: no run kept; "
                     f"train the recording later with: trr-export train --data {out} "
                     f"--out {out / 'run'}{later}")
            return SessionOutcome(130, out)
        save(trained)
    if sigterm.held:
        progress(f"SIGTERM came after training had finished: the finished run is saved in "
                 f"{out / 'run'}; the session stops before the bundle: freeze it with: "
                 f"trr-export bundle --run {out / 'run'} --out {out / 'bundle'}")
        return SessionOutcome(143, out)

    progress("[3/6] freezing the bundle")
    write_bundle(out / "run", out / "bundle", progress=progress, overwrite=force)

    progress("[4/6] checking the bundle as the device does")
    bundle = load_bundle(out / "bundle")
    Model(bundle)
    progress(bundle.summary())

    progress("[5/6] held-out error")
    score = heldout_score(bundle, rec, cut)
    if score is None:
        progress("held-out part: no prediction with a valid label (no hand seen there?); no "
                 "error to report")
    else:
        progress(f"held-out (last {heldout_min:.1f} min): " + score.summary())

    progress("[6/6] deployment checks")
    verdict = deployment_checks(score, summary.get("sync"), labelled_min, heldout_min,
                                (summary.get("camera") or {}).get("detection_rate"),
                                label_delay_ms, max_nmse, min_labelled_minutes)
    return decide_deployment(out, verdict, deploy, deploy_anyway, score, progress, init_doc)


def decide_deployment(out, verdict, deploy, deploy_anyway=False, score=None, progress=print,
                      init=None):
    """Print the verdict, write ``OUT/verdict.json``, then deploy ``OUT/bundle`` or refuse.

    Without ``deploy`` the failed checks are printed as what would stop a deployment; with
    it a failed check refuses the deployment (exit :data:`EXIT_REFUSED`, the way to deploy
    anyway printed) unless ``deploy_anyway``, which deploys with a warning naming them.
    ``init``: what the session records of the run it calibrated (``verdict.json``'s
    ``init``; None: trained from scratch).

    Returns
    -------
    SessionOutcome
    """
    bundle_dir = out / "bundle"
    doc = {"deploy": str(deploy) if deploy is not None else None,
           "deploy_anyway": bool(deploy_anyway), **verdict.to_dict(), "deployed": None,
           "init": init}
    failed = verdict.failed
    names = ", ".join(c.name for c in failed)
    refused = deploy is not None and failed and not deploy_anyway
    if not failed:
        progress(f"all {len(verdict.checks)} checks passed:")
        for c in verdict.checks:
            progress(c.line())
    elif deploy is None:
        progress(f"this model would not be deployed: {len(failed)} of {len(verdict.checks)} "
                 f"checks failed ({names})")
    elif refused:
        progress(f"NOT deployed to {deploy}: {len(failed)} of {len(verdict.checks)} checks "
                 f"failed ({names})")
    else:
        progress(f"warning: deploying with --deploy-anyway although {len(failed)} of "
                 f"{len(verdict.checks)} checks failed ({names})")
    for c in failed:
        progress(c.line())
    doc["exit_code"] = EXIT_REFUSED if refused else 0
    _write_json(out / VERDICT, doc)
    if refused:
        progress(f"the bundle is kept in {bundle_dir}; to deploy it anyway: trr-edge deploy "
                 f"--bundle {bundle_dir} --to {deploy} --reload (or run the session with "
                 "--deploy-anyway)")
        return SessionOutcome(EXIT_REFUSED, out, bundle_dir, score, None, verdict)
    deployed = None
    if deploy is not None:
        try:
            deployed = deploy_bundle(bundle_dir, deploy)
        except UserError as exc:  # the verdict must not say done for a deploy that failed
            doc.update(exit_code=1, deploy_error=str(exc))
            _write_json(out / VERDICT, doc)
            raise
        doc["deployed"] = str(deployed.bundle_dir)
        _write_json(out / VERDICT, doc)
        progress(f"deployed to {deployed.bundle_dir}; {deployed.current} -> {deployed.target}. "
                 "A running daemon takes it with: sudo systemctl reload trr-edge")
        progress(f"or run it by hand: trr-edge run --bundle {deployed.current}")
    else:
        progress(f"run it: trr-edge run --bundle {bundle_dir} --hand serial:/dev/ttyACM0")
    return SessionOutcome(0, out, bundle_dir, score, deployed, verdict)
