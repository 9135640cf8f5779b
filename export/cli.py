"""``trr-export``: the workstation commands (synth, train, bundle, predict, evaluate, demo,
label-video, sync, record, session, recover).

Every command that writes checks its outputs before the work starts and replaces nothing
without ``--force`` (see :mod:`edge.cliutil` for the shared rules).  One dialect with
``trr-edge``: what a command reads is an option (``--data``, ``--run``, ``--bundle``,
``--input``), what it writes ``--out``; the int8 model is ``--int8``.
"""

import argparse
import sys

from edge.cliutil import (
    ArgumentParser,
    add_command,
    add_force,
    add_old_flag,
    add_operand,
    add_tool_options,
    input_file,
    int_at_least,
    main_for,
    nonnegative_float,
    output_dir,
    output_file,
    positive_float,
    positive_int,
    save_npz,
)
from edge.errors import UserError
from export.kinds import MODEL_KINDS

PROG = "trr-export"


def _deprecated_subjects(_text):
    raise argparse.ArgumentTypeError(
        "in synth the number of recordings is now --count N (--subjects names recordings "
        "in train and evaluate); e.g. trr-export synth --out data/ --count 3")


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
                          source=args.source, camera=args.camera, hand=args.hand,
                          preview=args.preview)
    if outcome.exit_code == 130:
        raise KeyboardInterrupt(f"the session so far is in {outcome.out}")
    return outcome.exit_code


def _add_training_data_args(p, data_help="directory of .fif recordings"):
    p.add_argument("--data", required=True, help=data_help)
    p.add_argument("--subjects", help="comma-separated recording names, e.g. "
                   "Subject_01,Subject_02 (default: all in --data)")
    p.add_argument("--epochs", type=positive_int, default=200, help="maximum epochs")
    p.add_argument("--seed", type=int, default=0, help="random seed")


def _add_recentre(p):
    p.add_argument("--recentre", choices=["on", "off"], default="on",
                   help="re-centre each training recording on its own z-score and Riemannian "
                   "mean (on), or pool them for one z-score and one reference (off, the "
                   "behaviour before re-centring)")


def _add_record_args(p, record_only=False):
    p.add_argument("--minutes", type=positive_float, default=8.0,
                   help="length of the session")
    p.add_argument("--source", default="mindrove",
                   help="EMG source: mindrove, playback:FILE.csv, synthetic or replay:REC.fif")
    p.add_argument("--camera", default="0",
                   help="camera device index or node, or a video file (played in real time)")
    p.add_argument("--hand", default="none",
                   help="drive a hand with the camera's angles while recording: none, "
                   "serial:PORT[,BAUD] or leap:PORT")
    p.add_argument("--preview", action="store_true",
                   help="show the camera image with the hand status (needs a display)")
    if record_only:  # live view of the session (edge/view, docs/view.md)
        p.add_argument("--view", metavar="[HOST:]PORT",
                       help="serve a read-only live view of the camera's hand and the EMG "
                       "counters on this port (host 127.0.0.1 unless given)")


def build_parser():
    p = ArgumentParser(prog=PROG, description="TRR Edge workstation tools.")
    add_tool_options(p)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = add_command(sub, "synth", help="write synthetic EMG-FK recordings (FIF)",
                    description="Write synthetic recordings in the EMG-FK FIF layout: "
                    "8 EMG (µV), 3 gyroscope, 3 accelerometer and 15 angle channels at "
                    "500 Hz, with a 'model trained' annotation at the middle. The files are "
                    "named Subject_01.fif ..., as the real recordings.")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--count", type=positive_int, default=1,
                   help="number of recordings (subjects) to write")
    s.add_argument("--subjects", type=_deprecated_subjects,
                   help="replaced by --count in synth (an error that says so)")
    s.add_argument("--minutes", type=positive_float, default=2.0,
                   help="minutes per recording")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--offset-ms", type=nonnegative_float, default=0.0,
                   help="constant lag of the angles behind the EMG in ms")
    s.add_argument("--donned", action="store_true",
                   help="also write each subject's re-donned session, Subject_XX_donned.fif "
                   "(ring rotated by about one electrode, new contact gains, new motion); "
                   "train and evaluate use it only when named with --subjects")
    add_force(s, "existing Subject_XX.fif files in --out")
    s.set_defaults(func=cmd_synth)

    t = add_command(sub, "train", help="train TRR on recordings",
                    description="Train the Temporal Riemannian Regressor on FIF recordings "
                    "and save a run (state_dict checkpoint, JSON pipeline state, "
                    "validation block). Ctrl-C after the first epoch saves the best weights "
                    "so far, marked interrupted in run.json (exit 130).")
    _add_training_data_args(t)
    t.add_argument("--out", required=True, help="run directory to write")
    t.add_argument("--bands", choices=["paper", "simplified"], default="paper",
                   help="TRR with three bands (paper) or one (simplified)")
    t.add_argument("--model", choices=list(MODEL_KINDS), default=None,
                   help="model kind (default: trr, or trr-simplified with --bands simplified); "
                   "only trr, trr-simplified and mlp-cmts can be frozen into a bundle; "
                   "docs/evaluation/baselines.md")
    t.add_argument("--zscore", choices=["pooled", "per-subject"], default="pooled",
                   help="z-score EMG over all recordings (pooled) or per subject")
    t.add_argument("--until-annotation", action="store_true",
                   help="train only on the part before the 'model trained' annotation")
    _add_recentre(t)
    t.add_argument("--augment", choices=["rotate"], default=None,
                   help="also train on every sequence with the electrode ring rotated by "
                   "+1 and -1 electrode, covariances P C P^T (default: no augmentation)")
    add_force(t, "an existing run in --out")
    t.set_defaults(func=cmd_train)

    b = add_command(sub, "bundle", help="freeze a run into a device bundle",
                    description="Export a run to ONNX, check it against PyTorch, and write "
                    "a bundle directory with its pipeline spec and sha256 manifest.")
    add_operand(b, "--run", "RUN", "run directory from 'trr-export train'")
    b.add_argument("--out", required=True, help="bundle directory to write")
    b.add_argument("--int8", action="store_true",
                   help="also write the int8 model (model.int8.onnx, dynamically quantised)")
    add_old_flag(b, "--quantize", "--int8", choices=["int8"])
    add_force(b, "an existing bundle in --out")
    b.set_defaults(func=cmd_bundle)

    pr = add_command(sub, "predict", help="offline angles of a recording",
                     description="Batch features and ONNX Runtime over a whole recording; "
                     "writes an npz with 'angles' (N x 15, degrees) and 't' (N, sample "
                     "index of the last sample of each prediction's newest window). With "
                     "the recording's angles it prints MAE (deg) and NMSE over the "
                     "predictions whose target lies outside BAD_* spans (per joint with -v).")
    pr.add_argument("--bundle", required=True, help="bundle directory")
    pr.add_argument("--input", required=True, help="recording (.fif)")
    pr.add_argument("--out", required=True, help="output file, must end in .npz")
    pr.add_argument("--step", type=int, default=None,
                    help="samples between predictions, a divisor of the bundle's hop "
                    "(default: the hop)")
    pr.add_argument("--int8", action="store_true",
                    help="use the bundle's int8 model (model.int8.onnx)")
    pr.add_argument("--adapt", type=nonnegative_float, default=0.0, metavar="SECONDS",
                    help="adapt to the recording's first SECONDS as the device does (runs "
                    "the device's streaming path, as 'trr-edge replay --adapt'); 0: off, "
                    "batch features with the bundle's state")
    pr.add_argument("--potato", type=nonnegative_float, default=0.0, metavar="SIGMA",
                    help="skip artifact windows beyond SIGMA standard deviations, as the "
                    "device's potato.threshold_sigma (streaming path); 0: off")
    pr.add_argument("--plot", help="also draw predicted against recorded angles over time, "
                    "BAD_* spans shaded, to this PNG file (default: no plot)")
    pr.add_argument("--joints", help="comma-separated joints of --plot, bundle names "
                    "(default: Index_PIP,Middle_PIP,Thumb_MCP)")
    add_force(pr, "an existing --out or --plot")
    pr.set_defaults(func=cmd_predict)

    e = add_command(sub, "evaluate", help="the paper's evaluation protocols",
                    description="Intra-subject contiguous folds or leave-one-subject-out; "
                    "NMSE and absolute error, overall and per joint; writes results.csv, "
                    "report.md and per_joint.png. The work is a list of tasks (one per "
                    "recording, fold and model) run in this process, a local process pool or "
                    "on Ray, each stored in OUT/tasks/ as it finishes: the same command run "
                    "again (after Ctrl-C, a killed run or failed tasks) reuses them. Ctrl-C "
                    "keeps the finished tasks, with their metrics in partial_results.csv (exit "
                    "130); failed tasks leave their cells missing in the report (exit 1). See "
                    "docs/evaluation/cluster.md.")
    _add_training_data_args(e, "directory of recordings: EMG-FK .fif or emg2pose .hdf5")
    e.add_argument("--users", type=positive_int, metavar="N",
                   help="emg2pose: the first N users (sorted), one session each (the one with "
                   "the most samples), composed into one recording per user: the first halves "
                   "of its files, then the second halves (default: every file on its own)")
    e.add_argument("--protocol", choices=["intra", "loso"], required=True,
                   help="intra-subject folds or leave-one-subject-out")
    e.add_argument("--folds", type=int_at_least(2), default=10,
                   help="contiguous folds per recording (intra)")
    e.add_argument("--models", default="trr,trr-simplified,mlp-tdf,mlp-cmts",
                   help=f"comma-separated, of {', '.join(MODEL_KINDS)}")
    e.add_argument("--out", required=True, help="report directory")
    _add_recentre(e)
    e.add_argument("--adapt", type=positive_float, metavar="SECONDS",
                   help="also the cross-session rows: train on each recording, run the "
                   "bundle on its re-donned session Subject_XX_donned.fif as the device "
                   "does, without and with adaptation on its first SECONDS (default: none)")
    e.add_argument("--backend", choices=["local", "ray"], default="local",
                   help="where the tasks run: local processes, or Ray (a local instance, or "
                   "a cluster with --address; needs the cluster extra)")
    e.add_argument("--workers", type=positive_int, metavar="N",
                   help="local: worker processes (1: in this process); ray without "
                   "--address: CPUs of the local instance (default: the CPU count, at most "
                   "one per task)")
    e.add_argument("--address", metavar="ADDR",
                   help="ray: join the running cluster at ADDR (auto, or HOST:PORT of the "
                   "head node) instead of starting a local instance (default: none)")
    add_force(e, "existing report files in --out (its stored tasks are reused)")
    e.set_defaults(func=cmd_evaluate)

    d = add_command(sub, "demo", help="make a demo bundle (once) and run the daemon on it",
                    description="Synthetic recording -> training -> bundle in DIR (skipped "
                    "when DIR/bundle exists), then 'trr-edge run' on the live synthetic "
                    "source for a few seconds, printing angles and the latency summary.")
    d.add_argument("--dir", default="demo", help="working directory")
    d.add_argument("--seconds", type=positive_float, default=8.0,
                   help="how long the daemon runs")
    d.add_argument("--minutes", type=positive_float, default=3.0,
                   help="minutes of training data")
    d.add_argument("--epochs", type=positive_int, default=25, help="maximum epochs")
    add_force(d, "leftovers of an unfinished demo in --dir/data and --dir/run (an existing "
              "--dir/bundle is always re-used)")
    d.set_defaults(func=cmd_demo)

    lv = add_command(sub, "label-video", help="joint angles of the hand in a video",
                     description="Run the MediaPipe Hands model (world landmarks) on every "
                     "frame of a video and write an npz with 't' (n, seconds, the file's "
                     "frame times), 'angles' (n x 15 interior angles in degrees, bundle "
                     "joint order, NaN where no hand) and 'detected' (n, bool). Needs the "
                     "record extra: pip install 'trr-edge[record]'.")
    add_operand(lv, "--input", "VIDEO", "video file (e.g. .mp4, .avi, .gif)")
    lv.add_argument("--out", required=True, help="output file, must end in .npz")
    add_force(lv, "an existing --out")
    lv.set_defaults(func=cmd_label_video)

    sy = add_command(sub, "sync", help="estimate and remove the delay of the angle labels",
                     description="Estimate the constant delay of the angles behind the EMG "
                     "(move command of the 15-50 Hz EMG envelope against the joint speed, "
                     "per quarter of the recording, shifts -400 ... +1000 ms in 10 ms steps) "
                     "and write a copy with angle[t] = IN angle[t + shift]; the samples "
                     "with no source hold the nearest label and are annotated BAD_sync. "
                     "When the correlation is weak or the quarters disagree, nothing is shifted "
                     "and the report says why. See docs/sync.md.")
    add_operand(sy, "--input", "IN", "recording (.fif)")
    sy.add_argument("--out", required=True, help="output recording, must end in .fif")
    sy.add_argument("--report", help="also write the estimate as JSON (offset_ms, segments "
                    "with offset_ms and correlation per quarter) to this .json file "
                    "(default: none)")
    sy.add_argument("--min-correlation", type=positive_float, default=0.2,
                    help="peak correlation a quarter needs to count (two must, and agree)")
    add_force(sy, "an existing --out and --report")
    sy.set_defaults(func=cmd_sync)

    rc = add_command(sub, "record", help="record armband EMG and camera angle labels",
                     description="Record a session: EMG from the armband (or another "
                     "source) and the hand's joint angles from a camera (MediaPipe Hands), on "
                     "one clock, into --out: recording.fif (EMG-FK layout, angles resampled "
                     "to the EMG's 500 Hz, BAD_no_hand where no hand was seen for more than "
                     "200 ms), landmarks.npz, emg_clock.npz and session.json. Recordings of "
                     "2 minutes or more are synchronised at the end. Ctrl-C keeps what was "
                     "recorded (exit 130); a camera or armband that stops ends the session "
                     "with the data written (exit 1). See docs/record.md. Needs the record "
                     "extra: pip install 'trr-edge[record]'.")
    rc.add_argument("--out", required=True, help="session directory to write")
    _add_record_args(rc, record_only=True)
    add_force(rc, "existing session files in --out")
    rc.set_defaults(func=cmd_record)

    se = add_command(sub, "session", help="record, then train in the break, bundle, check, "
                     "deploy", description="The whole loop in one directory: record a session "
                     "(as 'record'), synchronise it, train TRR on its first part, freeze and "
                     "check the bundle as the device does, print the error on the held-out last "
                     "part (degrees) and the command that runs the new bundle; with --deploy, "
                     "put the bundle in the device's bundle directory with an atomic switch of "
                     "its 'current' link. Every output is checked before the recording starts. "
                     "See docs/record.md.")
    se.add_argument("--out", required=True, help="session directory to write (recording, "
                    "run/, bundle/)")
    _add_record_args(se)
    se.add_argument("--holdout", type=positive_float, default=0.2,
                    help="share of the recording, at its end, kept out of training to report "
                    "the error (at most 0.5)")
    se.add_argument("--bands", choices=["paper", "simplified"], default="paper",
                    help="three bands (the paper's) or one (simplified)")
    se.add_argument("--epochs", type=positive_int, default=200, help="maximum epochs")
    se.add_argument("--seed", type=int, default=0, help="random seed")
    se.add_argument("--deploy", help="the device's bundle directory (e.g. /var/lib/trr-edge): "
                    "deploy the new bundle there")
    add_force(se, "an existing session, run or bundle in --out")
    se.set_defaults(func=cmd_session)

    rv = add_command(sub, "recover", help="write the session of a recording that did not end",
                     description="A recording streams what it records to SESSION/partial/ "
                     "every second; after a crash, a power cut or a full disk, write the "
                     "session from it: the same files a normal end writes (recording.fif, "
                     "landmarks.npz, emg_clock.npz, session.json), with status 'interrupted' "
                     "and what was recovered in session.json. PARTIAL_DIR is only read. See "
                     "docs/record.md.")
    add_operand(rv, "--input", "PARTIAL_DIR", "the partial/ directory of the session (or the "
                "session directory holding it)")
    rv.add_argument("--out", required=True, help="session directory to write (it may be "
                    "the one holding PARTIAL_DIR)")
    add_force(rv, "existing session files in --out")
    rv.set_defaults(func=cmd_recover)
    return p


def main(argv=None):
    # progress lines of long jobs (training, evaluation) must reach a log file or a pipe as
    # they are printed, not when a block buffer fills
    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)
    return main_for(build_parser, PROG, argv)


if __name__ == "__main__":
    sys.exit(main())
