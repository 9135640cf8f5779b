"""The ``trr-export`` commands: one function per command, handed its parsed arguments.

:mod:`export.cli` builds the parser and calls these; each command checks its outputs before
the work starts, replaces nothing without ``--force`` (:mod:`edge.cliutil`), and loads its own
modules when it runs, so ``--help`` and the light commands never import torch, mne or
mediapipe.
"""

import sys

from edge.cliutil import input_file, output_dir, output_file, save_npz
from edge.errors import UserError

PROG = "trr-export"


def cmd_synth(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from export.synth import synthetic_names, write_synthetic

    output_dir(args.out, args.force, synthetic_names(args.count, args.donned))
    paths = write_synthetic(args.out, args.count, args.minutes, args.seed, args.offset_ms,
                            progress=print, overwrite=args.force, donned=args.donned)
    print(f"{len(paths)} synthetic recording(s) in {args.out}")


def _subjects(text):
    return [s.strip() for s in text.split(",") if s.strip()] if text else None


def cmd_train(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from export.recordings import list_recordings, read_recording
    from export.synth import split_donned
    from export.train import (
        TrainConfig,
        TrainingInterrupted,
        check_run_dir,
        save_run,
        train_model,
    )

    out = check_run_dir(args.out, args.force)
    bands = {"paper": "trr", "simplified": "trr-simplified"}[args.bands]
    if args.model is not None:
        if args.bands != "paper" and args.model != bands:
            raise UserError(f"--bands {args.bands} chooses the TRR kind {bands}; with --model "
                            f"{args.model} leave out --bands")
        bands = args.model
    files = split_donned(list_recordings(args.data, _subjects(args.subjects)),
                         _subjects(args.subjects))
    parts, rates, names = [], set(), None
    for f in files:
        rec = read_recording(f)
        rates.add(rec.fs)
        names = names or tuple(rec.joint_names)
        stop = rec.annotation_sample() if args.until_annotation else None
        if args.until_annotation and stop is None:
            raise UserError(f"{f} has no 'model trained' annotation; drop --until-annotation")
        # the labels in BAD_* spans (and NaN angles) are not trained on
        bad = rec.require_labels(rec.bad_mask()[:stop], what="training")
        parts.append((rec.emg[:, :stop], rec.angles[:, :stop], bad))
        left_out = (f" ({bad.sum() / rec.fs / 60:.1f} min without valid labels left out)"
                    if bad.any() else "")
        print(f"{f.name}: {parts[-1][0].shape[1] / rec.fs / 60:.1f} min of training "
              f"data{left_out}")
    if len(rates) > 1:
        listed = ", ".join(f"{r:g}" for r in sorted(rates))
        raise UserError(f"the recordings have different sampling rates ({listed} Hz): train "
                        "on recordings of one rate")
    cfg = TrainConfig(epochs=args.epochs, seed=args.seed)
    extra = {"until_annotation": bool(args.until_annotation)}
    try:
        trained = train_model(bands, parts, cfg, zscore=args.zscore, progress=print,
                              recentre=args.recentre == "on", augment=args.augment,
                              fs=rates.pop(), joint_names=names)
    except TrainingInterrupted as exc:
        save_run(exc.trained, out, [f.stem for f in files], cfg, extra=extra, overwrite=True)
        h = exc.history
        raise KeyboardInterrupt(
            f"the best weights so far (epoch {h['best_epoch']} of {h['epochs_run']} finished, "
            f"val loss {h['best_val_loss']:.4f}) saved to {out}, marked interrupted in "
            f"{out / 'run.json'}") from None
    save_run(trained, out, [f.stem for f in files], cfg, extra=extra, overwrite=True)
    h = trained.history
    print(f"best epoch {h['best_epoch']} (val loss {h['best_val_loss']:.4f}); run saved to "
          f"{out}")


def cmd_bundle(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from export.bundle_writer import write_bundle

    write_bundle(args.run, args.out, quantize="int8" if args.int8 else None, progress=print,
                 overwrite=args.force)


def cmd_predict(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    import logging

    from edge.bundle import load_bundle
    from export.predict import (
        PLOT_JOINTS,
        check_joints,
        check_step,
        parse_joints,
        plot_prediction,
        predict_angles,
        score_prediction,
    )
    from export.recordings import read_recording  # with the others above

    out = output_file(args.out, args.force, suffix=".npz")
    plot = output_file(args.plot, args.force, flag="--plot", suffix=".png") if args.plot \
        else None
    if args.joints is not None and plot is None:
        raise UserError("--joints chooses the joints of the plot; add --plot FILE.png")
    src = input_file(args.input)
    bundle = load_bundle(args.bundle)
    names = bundle.joints.names
    check_step(bundle.spec, args.step)
    joints = parse_joints(args.joints, names) if args.joints is not None else \
        [j for j in PLOT_JOINTS if j in names] or list(names[:3])
    rec = read_recording(src)
    bundle.check_source(rec.fs, rec.emg.shape[0])  # channels first: they say more than joints
    check_joints(names, rec)
    t, angles = predict_angles(bundle, rec, step=args.step, quantized=args.int8,
                               adapt_s=args.adapt, potato_sigma=args.potato)
    save_npz(out, angles=angles, t=t)
    print(f"{len(t)} predictions written to {out}")
    score = score_prediction(rec, t, angles, names)
    if score is None:
        logging.getLogger(__name__).warning(
            "%s has no valid recorded angles at any prediction (BAD_* spans or NaN angles "
            "throughout): no MAE or NMSE", src)
    else:
        print(score.summary())
        if args.verbose:
            print("\n".join(score.table()))
    if plot is not None:
        plot_prediction(plot, rec, t, angles, names, joints)
        print(f"plot of {', '.join(joints)} written to {plot}")


def _print_summary(summary):
    for kind, s in summary.items():
        covered, total = s["subjects"]
        if not covered:
            print(f"{kind:16s} missing (no subject has all its tasks done)")
            continue
        print(f"{kind:16s} MAE {s['mae'][0]:6.2f} ± {s['mae'][1]:.2f} deg   "
              f"NMSE {s['nmse'][0]:.3f} ± {s['nmse'][1]:.3f}"
              f"{f'   ({covered} of {total} subjects)' if covered < total else ''}")


def cmd_evaluate(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from export.evaluate import EvaluationIncomplete, evaluate
    from export.train import TrainConfig

    kinds = _subjects(args.models) or []
    try:
        summary = evaluate(args.data, args.protocol, kinds, args.out, folds=args.folds,
                           subjects=_subjects(args.subjects),
                           cfg=TrainConfig(epochs=args.epochs, seed=args.seed),
                           progress=print, overwrite=args.force,
                           recentre=args.recentre == "on", adapt_s=args.adapt,
                           users=args.users, backend=args.backend, workers=args.workers,
                           address=args.address)
    except EvaluationIncomplete as exc:
        _print_summary(exc.summary)
        print(f"report (incomplete) in {args.out}/report.md")
        raise
    _print_summary(summary)
    print(f"report in {args.out}/report.md")


def cmd_demo(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from pathlib import Path

    from edge.bundle import MANIFEST
    from export.demo import run_demo
    from export.synth import synthetic_names
    from export.train import RUN_FILES

    root = Path(args.dir)
    output_dir(root, args.force, flag="--dir")
    if not (root / "bundle" / MANIFEST).is_file():
        # the demo writes data/, run/ and bundle/ below --dir: refuse to replace leftovers
        # (an interrupted demo, or someone's files) unless asked
        output_dir(root / "data", args.force, synthetic_names(1), flag="--dir")
        output_dir(root / "run", args.force, RUN_FILES, flag="--dir")
        bundle = root / "bundle"
        if bundle.exists() and (not bundle.is_dir() or any(bundle.iterdir())):
            raise UserError(f"{bundle} exists and is not a bundle (no {MANIFEST}); move it "
                            "away or choose another --dir")
    return run_demo(args.dir, args.seconds, args.minutes, args.epochs)


def cmd_label_video(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from export.labels.video import label_video, save_labels

    out = output_file(args.out, args.force, suffix=".npz")
    labels = label_video(input_file(args.input), progress=print)
    save_labels(out, labels)
    print(f"{len(labels.t)} frames ({labels.t[-1]:.1f} s): hand in "
          f"{int(labels.detected.sum())} ({labels.share_detected:.0%}); angles written to {out}")


def cmd_sync(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    import json
    import logging
    from pathlib import Path

    from export.labels.sync import BAD_SYNC, estimate_offset, sync_recording
    from export.recordings import read_recording, write_recording

    src = input_file(args.input)
    out = output_file(args.out, args.force, suffix=".fif")
    report_path = (output_file(args.report, args.force, flag="--report", suffix=".json")
                   if args.report else None)
    if out.resolve() == src.resolve():
        raise UserError(f"--out {out} is the input; write the synchronised recording to a new "
                        "file so that the original labels are kept")
    if not 0 < args.min_correlation <= 1:
        raise UserError(f"--min-correlation {args.min_correlation:g} is not a correlation; "
                        "use a value in (0, 1], e.g. 0.2")
    rec = read_recording(src)
    if any(desc == BAD_SYNC for _, _, desc in rec.annotations):
        logging.getLogger(__name__).warning(
            "%s already has %s annotations: it looks synchronised; the estimate should be "
            "near 0 ms", src, BAD_SYNC)
    report = estimate_offset(rec.emg, rec.angles, rec.fs, min_correlation=args.min_correlation)
    for i, seg in enumerate(report.segments, 1):
        print(f"quarter {i}: {seg.offset_ms:+6.0f} ms  correlation {seg.correlation:.3f}"
              f"{'' if seg.confident else '  (weak)'}")
    write_recording(sync_recording(rec, report.shift_to_apply), out)
    if report_path is not None:
        doc = {"input": str(src), "output": str(out), **report.to_dict()}
        try:
            Path(report_path).parent.mkdir(parents=True, exist_ok=True)
            Path(report_path).write_text(json.dumps(doc, indent=2) + "\n")
        except OSError as exc:
            raise UserError(f"cannot write {report_path}: {exc.strerror or exc}; choose "
                            "another --report") from exc
    if report.applied:
        print(f"labels lag the EMG by {report.offset_ms:+.0f} ms (correlation "
              f"{report.correlation:.3f}); shifted angles written to {out}")
    else:
        print(f"NOT synchronised ({report.status}): {report.reason}; the angles were written "
              f"to {out} unshifted")


def cmd_record(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from export.labels.record import check_session_dir, record

    check_session_dir(args.out, args.force)
    result = record(args.out, args.minutes, source=args.source, camera=args.camera,
                    hand=args.hand, preview=args.preview, force=args.force, progress=print,
                    view=args.view)
    if result.status == "interrupted":
        raise KeyboardInterrupt(f"{result.message}; the session so far is in {result.out}")
    if result.status == "fault":
        raise UserError(f"the session ended early: {result.message}; what was recorded is "
                        f"in {result.out}")
    if result.status == "terminated":
        print(f"{PROG}: {result.message}; the session so far is in {result.out}",
              file=sys.stderr)
    return result.exit_code


def cmd_recover(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from export.labels.recover import recover

    recover(args.input, args.out, force=args.force, progress=print)
    return 0


def cmd_session(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from export.session import run_session

    outcome = run_session(args.out, minutes=args.minutes, holdout=args.holdout,
                          epochs=args.epochs, bands=args.bands, seed=args.seed,
                          deploy=args.deploy, force=args.force, progress=print,
                          deploy_anyway=args.deploy_anyway, label_delay_ms=args.label_delay_ms,
                          max_nmse=args.max_nmse,
                          min_labelled_minutes=args.min_labelled_minutes,
                          source=args.source, camera=args.camera, hand=args.hand,
                          preview=args.preview)
    if outcome.exit_code == 130:
        raise KeyboardInterrupt(f"the session so far is in {outcome.out}")
    return outcome.exit_code
