"""The ``trr-export`` commands: one function per command, handed its parsed arguments.

:mod:`export.cli` builds the parser and calls these; each command checks its outputs before
the work starts, replaces nothing without ``--force`` (:mod:`edge.cliutil`), and loads its own
modules when it runs, so ``--help`` and the light commands never import torch, mne or
mediapipe.
"""

import signal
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
                            progress=print, overwrite=args.force, donned=args.donned,
                            population=args.population)
    kind = " of one population" if args.population else ""
    print(f"{len(paths)} synthetic recording(s){kind} in {args.out}")


def _subjects(text):
    return [s.strip() for s in text.split(",") if s.strip()] if text else None


# train's options that --resume takes from the run (a different value is refused)
RESUMED = ("epochs", "seed", "zscore", "recentre", "augment", "until_annotation")


def cmd_train(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from pathlib import Path

    from export.train import RUN_FILE, TrainingTerminated, sigterm_as_interrupt

    # SIGTERM (a stopped service, a scheduler's time limit) ends training as Ctrl-C does; once
    # the loop has ended it waits until the run is saved (export.train.loop, hold_sigterm)
    with sigterm_as_interrupt() as sigterm:
        try:
            return _train(args, sigterm)
        except TrainingTerminated:
            # raised only before an epoch finished: no checkpoint of this training exists
            if args.resume:
                kept = f"{args.resume} is as it was; resume it again with --resume"
            elif args.out is not None and (Path(args.out) / RUN_FILE).is_file():
                kept = (f"{args.out} holds a checkpoint marked in progress; go on with: "
                        f"{PROG} train --resume {args.out}")
            else:
                kept = f"nothing was kept (no run written to {args.out})"
            print(f"{PROG}: terminated by SIGTERM before the first epoch finished: {kept}",
                  file=sys.stderr)
            return 143


def _resume_settings(args):
    """``(run dir, run.json, resume state)`` of ``--resume``, with the command's options checked
    against the run's (refused when they differ) and set to the run's."""
    import json
    from pathlib import Path

    from export.train import RUN_FILE, load_resume  # torch behind it: loaded when train runs

    run_dir = Path(args.resume)
    if args.out is not None and Path(args.out).resolve() != run_dir.resolve():
        raise UserError(f"--resume {run_dir} goes on in the run's own directory; leave out "
                        f"--out {args.out}")
    try:
        run = json.loads((run_dir / RUN_FILE).read_text())
        training = run["training"]
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"--resume {run_dir} holds no readable run ({RUN_FILE}: "
                        f"{getattr(exc, 'strerror', None) or exc}); give the --out of an "
                        "interrupted 'trr-export train'") from exc
    status = training.get("status")
    if status == "finished" or (status is None and not training.get("interrupted")):
        raise UserError(f"--resume {run_dir}: the run finished (best epoch "
                        f"{training.get('best_epoch')} of {training.get('epochs_run')}); "
                        "there is nothing to resume: train a new run with --out")
    state = load_resume(run_dir)
    if state is None or "data" not in training:
        raise UserError(f"--resume {run_dir} has no resume state (resume.pt, and the data in "
                        f"{RUN_FILE}): train it again with --out {run_dir} --force")
    if state.get("kind") != run["kind"]:
        raise UserError(f"--resume {run_dir}: its resume.pt is of a {state.get('kind')} run, "
                        f"its {RUN_FILE} of a {run['kind']} one: train it again with --out "
                        f"{run_dir} --force")
    recorded = {"epochs": training["config"]["epochs"], "seed": training["config"]["seed"],
                "zscore": run["zscore"], "recentre": "on" if training["recentre"] else "off",
                "augment": training["augment"],
                "until_annotation": bool(training.get("until_annotation"))}
    kind = {"paper": "trr", "simplified": "trr-simplified"}[args.bands]
    given = {**{k: getattr(args, k) for k in RESUMED},
             "model": args.model if args.model is not None else
             (kind if args.bands != "paper" else None)}
    recorded["model"] = run["kind"]
    for key, value in given.items():
        if value != args.train_defaults.get(key) and value != recorded[key]:
            flag = "--" + key.replace("_", "-")
            if key == "model" and args.model is None:  # the kind came from --bands
                was = f"as a {recorded[key]} run, not {value} (--bands {args.bands})"
                flag = "--bands"
            elif isinstance(value, bool):
                was = f"with {flag}" if recorded[key] else f"without {flag}"
            else:
                was = f"with {flag} {recorded[key]}, not {value}"
            raise UserError(f"--resume {run_dir}: the run was trained {was}; leave out {flag} "
                            "(a resumed run keeps its settings)")
    subjects = _subjects(args.subjects)
    if subjects is not None and subjects != training["subjects"]:
        raise UserError(f"--resume {run_dir}: the run was trained on "
                        f"{','.join(training['subjects'])}; leave out --subjects")
    for key in RESUMED:
        setattr(args, key, recorded[key])
    args.model = run["kind"]
    return run_dir, run, state


def _init_settings(args):
    """``(init run dir, its run.json)`` of ``train --init RUN``, with the options that
    contradict a calibration refused (each one line) before any recording is read."""
    from pathlib import Path

    from export.train import check_init, init_info, read_init  # torch behind: train runs

    init_dir, flag = Path(args.init), f"--init {args.init}"
    if args.out is not None and Path(args.out).resolve() == init_dir.resolve():
        raise UserError(f"{flag} --out {args.out}: the calibrated run would replace the run it "
                        "starts from; give another --out")
    if args.recentre != "on":
        raise UserError(f"{flag} calibrates on the person's own re-centred features; leave "
                        "out --recentre off")
    if args.augment is not None:
        raise UserError(f"{flag}: a calibration does not augment; leave out --augment")
    run = read_init(init_dir, flag)
    # --bands is checked when given other than its default (the init's bands are used)
    check_init(init_info(run), kind=args.model,
               bands=None if args.bands == "paper" else args.bands, name=flag)
    if args.zscore != args.train_defaults["zscore"] and args.zscore != run.get("zscore",
                                                                               "pooled"):
        raise UserError(f"{flag} was trained with --zscore {run.get('zscore', 'pooled')}; "
                        "leave out --zscore (the init's is used)")
    return init_dir, run


def _train(args, sigterm):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    import logging
    from pathlib import Path

    from export.recordings import list_recordings, read_recording
    from export.synth import split_donned
    from export.train import (
        CALIBRATION,
        RunWriter,
        TrainConfig,
        TrainingInterrupted,
        check_init_unchanged,
        check_run_dir,
        clear_run,
        finetune,
        init_record,
        train_model,
    )
    from export.train.data import (  # with the others above
        check_same_data,
        fingerprint,
        labelled_data,
        too_little_labelled,
        total_line,
        total_minutes,
    )

    if args.resume and args.init is not None:
        raise UserError(f"--resume goes on with a run in its own settings; --init {args.init} "
                        "starts a new calibration: give one of them (a calibrated run resumes "
                        "with --resume alone)")
    init_dir, init = None, None  # a calibration: the init run and what run.json says of it
    if args.resume:
        out, run, state = _resume_settings(args)
        init = run["training"].get("init")  # a calibrated run goes on as a calibration
        init_dir = Path(init["run"]) if init else None
        subjects = run["training"]["subjects"]
        data_dir = Path(args.data or run["training"]["data"]["dir"])
        if args.data is None and not data_dir.is_dir():
            raise UserError(f"--resume {out}: its recordings were in {data_dir}, which is not "
                            "a directory (any more): give their place with --data DIR")
        bands = run["kind"]
        if init is not None:
            check_init_unchanged(init, out)
        print(f"resuming {out} after epoch {state['epoch']} of {args.epochs} (best epoch "
              f"{state['best_epoch']}, val loss {state['best']:.4f})")
    else:
        if args.out is None or args.data is None:
            raise UserError("train needs --data DIR and --out RUN (a new run), or --resume RUN "
                            "(to go on with an interrupted one)")
        if args.init is not None:
            init_dir, init_run = _init_settings(args)
            init = init_record(init_dir, init_run)
        out, state, data_dir = check_run_dir(args.out, args.force), None, Path(args.data)
        subjects = _subjects(args.subjects)
        bands = {"paper": "trr", "simplified": "trr-simplified"}[args.bands]
        if args.model is not None:
            if args.bands != "paper" and args.model != bands:
                raise UserError(f"--bands {args.bands} chooses the TRR kind {bands}; with "
                                f"--model {args.model} leave out --bands")
            bands = args.model
        if init_dir is not None:
            bands = init_run["kind"]
            print(f"calibrating {init_dir} ({bands}, trained on "
                  f"{', '.join(init['people']) or 'recordings it does not name'})")
    files = split_donned(list_recordings(data_dir, subjects), subjects)
    parts, rates, names, used, prints = [], set(), None, [], []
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
        used.append(labelled_data(f.name, bad, rec.fs))
        prints.append(fingerprint(f.name, *parts[-1]))
        print(used[-1].line())
    print(total_line(used))
    if (warning := too_little_labelled(used)) is not None:
        logging.getLogger(__name__).warning(warning)
    if len(rates) > 1:
        listed = ", ".join(f"{r:g}" for r in sorted(rates))
        raise UserError(f"the recordings have different sampling rates ({listed} Hz): train "
                        "on recordings of one rate")
    if args.resume:
        check_same_data(run["training"]["data"]["recordings"], prints, out, data_dir)
        cfg = TrainConfig(**run["training"]["config"])
    elif init_dir is not None:
        # the calibration schedule; --epochs, when given, overrides its epochs
        cfg = CALIBRATION.train_config(seed=args.seed, epochs=None if args.epochs ==
                                       args.train_defaults["epochs"] else args.epochs)
        clear_run(out)
    else:
        cfg = TrainConfig(epochs=args.epochs, seed=args.seed)
        clear_run(out)  # --force: no file of an older run stays beside the new checkpoints
    stems = [f.stem for f in files]
    extra = {"until_annotation": bool(args.until_annotation),
             "labelled_minutes": round(total_minutes(used), 4),
             "data": {"dir": str(data_dir.resolve()), "recordings": [
                 {**p, **u.to_dict()} for p, u in zip(prints, used, strict=True)]},
             **({"init": init} if init is not None else {})}
    # a checkpoint that cannot be written is a warning and training goes on in memory; the
    # last save that cannot be written is a UserError (export.train.runs, RunWriter)
    writer = RunWriter(out, stems, cfg, extra=extra, progress=print,
                       resumable=state["epoch"] if state is not None else None)
    fs = rates.pop()
    try:
        if init_dir is not None:
            trained = finetune(init_dir, parts, cfg, fs=fs, joint_names=names, progress=print,
                               on_checkpoint=writer.checkpoint, resume=state,
                               layers=init["layers"])
        else:
            trained = train_model(bands, parts, cfg, zscore=args.zscore, progress=print,
                                  recentre=args.recentre == "on", augment=args.augment, fs=fs,
                                  joint_names=names, on_checkpoint=writer.checkpoint,
                                  resume=state)
    except TrainingInterrupted as exc:
        writer.save(exc.trained, exc.state)
        h = exc.history
        kept = (f"the best weights so far (epoch {h['best_epoch']} of {h['epochs_run']} "
                f"finished, val loss {h['best_val_loss']:.4f}) saved to {out}, marked "
                f"interrupted in {out / 'run.json'}; go on with: {PROG} train --resume {out}")
        if exc.signal == "SIGTERM":
            print(f"{PROG}: terminated by SIGTERM: {kept}", file=sys.stderr)
            return 143
        raise KeyboardInterrupt(kept) from None
    writer.save(trained)
    h = trained.history
    print(f"best epoch {h['best_epoch']} (val loss {h['best_val_loss']:.4f}); run saved to "
          f"{out}")
    if sigterm.held:
        # training had finished: the run was saved whole, the work asked for is done (exit 0)
        print(f"{PROG}: SIGTERM came after training had finished; the finished run was saved "
              f"to {out} first, nothing was lost", file=sys.stderr)
    return 0


def cmd_bundle(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    from export.bundle_writer import write_bundle

    write_bundle(args.run, args.out, quantize="int8" if args.int8 else None, progress=print,
                 overwrite=args.force, int8_platforms=args.int8_platform or ())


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
    width = max([16, *(len(k) for k in summary)])  # the new-person rows have long names
    for kind, s in summary.items():
        covered, total = s["subjects"]
        if not covered:
            print(f"{kind:{width}s} missing (no subject has all its tasks done)")
            continue
        print(f"{kind:{width}s} MAE {s['mae'][0]:6.2f} ± {s['mae'][1]:.2f} deg   "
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
                           address=args.address, calibrate=args.calibrate)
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


def _side(args):
    from export.labels.hands import HandSide  # numpy only; with the command that uses it

    return HandSide(args.arm, args.mirror, args.camera_mirrored)


def cmd_label_video(args):
    # each command loads its own modules (torch, mne, mediapipe behind them): the
    # others and --help stay fast
    if args.camera is not None or args.lsl is not None:
        return _label_live(args)
    if args.input is None:
        raise UserError("label-video needs --input VIDEO --out FILE.npz, or live --camera "
                        "N|FILE --lsl [NAME]")
    if args.out is None:
        raise UserError("label-video --input needs --out FILE.npz (the angles' file)")
    if args.loop or args.duration is not None:
        raise UserError("--loop and --duration are for the live mode (--camera --lsl); "
                        "leave them out with --input")
    # mediapipe behind it: loaded when the command runs
    from export.labels.video import label_video, save_labels

    out = output_file(args.out, args.force, suffix=".npz")
    labels = label_video(input_file(args.input), progress=print, side=_side(args))
    save_labels(out, labels)
    wrong = (f", {int(labels.refused.sum())} refused (a hand of the wrong side)"
             if labels.refused.any() else "")
    print(f"{len(labels.t)} frames ({labels.t[-1]:.1f} s): hand in "
          f"{int(labels.detected.sum())} ({labels.share_detected:.0%}){wrong}; angles written "
          f"to {out}")


def _label_live(args):
    # the light path (the record and lsl extras only): no torch, mne's training code, pyriemann
    from export.labels.live import stream_labels

    if args.camera is None or args.lsl is None:
        raise UserError("the live mode needs both --camera N|FILE and --lsl [NAME], e.g. "
                        "trr-export label-video --camera 0 --lsl trr-labels")
    if args.input is not None or args.out is not None:
        raise UserError("--input/--out label a file into an npz; --camera --lsl streams "
                        "live: give one or the other")
    _, stopped_by = stream_labels(args.camera, args.lsl, side=_side(args), loop=args.loop,
                                  duration=args.duration, progress=print)
    return 130 if stopped_by == signal.SIGINT else 0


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
                    view=args.view, loop=args.loop, side=_side(args))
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
                          preview=args.preview, view=args.view, loop=args.loop,
                          init=args.init, side=_side(args))
    if outcome.exit_code == 130:
        raise KeyboardInterrupt(f"the session so far is in {outcome.out}")
    return outcome.exit_code
