"""``trr-export``: the workstation commands (synth, train, bundle, predict, evaluate, demo,
label-video, sync, record, session, recover): the parser and :func:`main`; the commands
themselves are :mod:`export.commands`.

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
    int_at_least,
    main_for,
    nonnegative_float,
    positive_float,
    positive_int,
)
from export.commands import (
    cmd_bundle,
    cmd_demo,
    cmd_evaluate,
    cmd_label_video,
    cmd_predict,
    cmd_record,
    cmd_recover,
    cmd_session,
    cmd_sync,
    cmd_synth,
    cmd_train,
)
from export.kinds import MODEL_KINDS

PROG = "trr-export"


def _deprecated_subjects(_text):
    raise argparse.ArgumentTypeError(
        "in synth the number of recordings is now --count N (--subjects names recordings "
        "in train and evaluate); e.g. trr-export synth --out data/ --count 3")


def _minutes_list(text):
    """``--calibrate 0.5,1,2``: positive minutes, comma-separated."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"give minutes, comma-separated (e.g. 0.5,1,2), got "
                                         f"{text!r}")
    return [positive_float(t) for t in items]


def _add_training_data_args(p, data_help="directory of .fif recordings", required=True):
    p.add_argument("--data", required=required,
                   help=data_help if required else f"{data_help} (needed unless --resume, which "
                   "reads the run's own)")
    p.add_argument("--subjects", help="comma-separated recording names, e.g. "
                   "Subject_01,Subject_02 (default: all in --data)")
    p.add_argument("--epochs", type=positive_int, default=200, help="maximum epochs")
    p.add_argument("--seed", type=int, default=0, help="random seed")


def _add_recentre(p):
    p.add_argument("--recentre", choices=["on", "off"], default="on",
                   help="re-centre each training recording on its own z-score and Riemannian "
                   "mean (on), or pool them for one z-score and one reference (off, the "
                   "behaviour before re-centring)")


def _add_side_args(p):
    """--arm, --mirror, --camera-mirrored: which hand the camera must see (docs/labels.md)."""
    p.add_argument("--arm", choices=["right", "left"], default="right",
                   help="the arm the armband is on; the camera must see that hand (or, with "
                   "--mirror, the other one); a hand of the wrong side counts as no hand")
    p.add_argument("--mirror", action="store_true",
                   help="the camera watches the OTHER hand doing the same movement (no hand "
                   "on the armband's side, e.g. a prosthesis): its angles are taken as the "
                   "armband side's")
    p.add_argument("--camera-mirrored", action="store_true",
                   help="the frames are mirror images (a selfie view saved mirrored) "
                   "(default: an ordinary camera or video, not mirrored)")


def _add_record_args(p, record_only=False, minutes_help=None):
    """The options of record and session; ``record_only``: those only record has (none now);
    ``minutes_help``: --minutes has no fixed default and this help (session's)."""
    p.add_argument("--minutes", type=positive_float, default=None if minutes_help else 8.0,
                   help=minutes_help or "minutes of EMG to record, counted from the first "
                   "sample")
    p.add_argument("--source", default="mindrove",
                   help="EMG source: mindrove, playback:FILE.csv, synthetic or replay:REC.fif")
    p.add_argument("--camera", default="0",
                   help="camera device index or node, or a video file (played in real time)")
    p.add_argument("--loop", action="store_true",
                   help="play a video file given as --camera again from its start when it "
                   "ends (its times going on), for trying without a camera")
    p.add_argument("--hand", default="none",
                   help="drive a hand with the camera's angles while recording: none, "
                   "serial:PORT[,BAUD] or leap:PORT")
    p.add_argument("--preview", action="store_true",
                   help="show the camera image with the hand status (needs a display)")
    # live view of the session (edge/view, docs/view.md), for record and session alike
    p.add_argument("--view", metavar="[HOST:]PORT",
                   help="serve a read-only live view of the recording on this port (host "
                   "127.0.0.1 unless given): the camera's image with the hand's landmarks, "
                   "the counters and how much of each joint's range was seen")
    _add_side_args(p)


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
    s.add_argument("--population", action="store_true",
                   help="people of one population: the muscles' layout and roles shared, "
                   "with personal gains, positions, spectra, forearm size and ring placement "
                   "(for cross-person evaluation and population models); without it every "
                   "subject has an unrelated anatomy")
    add_force(s, "existing Subject_XX.fif files in --out")
    s.set_defaults(func=cmd_synth)

    t = add_command(sub, "train", help="train TRR on recordings",
                    description="Train the Temporal Riemannian Regressor on FIF recordings "
                    "and save a run (state_dict checkpoint, JSON pipeline state, "
                    "validation block). Prints the minutes with valid labels used per "
                    "recording. Every epoch that improves the validation loss writes the run "
                    "(marked in progress in run.json; a killed run keeps it). Ctrl-C or "
                    "SIGTERM after the first epoch saves the best weights so far, marked "
                    "interrupted in run.json (exit 130, SIGTERM 143); --resume RUN goes on "
                    "from the last finished epoch. See docs/train.md.")
    _add_training_data_args(t, required=False)
    t.add_argument("--out", help="run directory to write (needed unless --resume)")
    t.add_argument("--resume", metavar="RUN",
                   help="go on with the interrupted (or killed) run in RUN from its last "
                   "finished epoch, on its recordings with its settings (default: a new run)")
    t.add_argument("--init", metavar="RUN",
                   help="calibrate: fine-tune the run in RUN (e.g. a population model) on the "
                   "recordings of --data with the calibration schedule (its kind, bands and "
                   "armband; --epochs overrides the schedule's 60) instead of training from "
                   "scratch (default: from scratch); see docs/train.md")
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
    # --resume refuses an option given with another value than the run's: it needs the defaults
    t.set_defaults(func=cmd_train, train_defaults={
        k: t.get_default(k) for k in ("epochs", "seed", "zscore", "recentre", "augment",
                                      "until_annotation", "model")})

    b = add_command(sub, "bundle", help="freeze a run into a device bundle",
                    description="Export a run to ONNX, check it against PyTorch, and write "
                    "a bundle directory with its pipeline spec and sha256 manifest.")
    add_operand(b, "--run", "RUN", "run directory from 'trr-export train'")
    b.add_argument("--out", required=True, help="bundle directory to write")
    b.add_argument("--int8", action="store_true",
                   help="also write the int8 model (model.int8.onnx, dynamically quantised)")
    b.add_argument("--int8-platform", action="append", metavar="FILE",
                   help="with --int8: add the int8 model's difference measured on another "
                   "platform (a JSON record, e.g. the emulated aarch64 check's "
                   "run/aarch64-int8.json, or 'trr-edge measure-int8') to the manifest, "
                   "repeatable; the daemon there then chooses int8 when it is within one "
                   "servo step (docs/bundle.md)")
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
                    "130); failed tasks leave their cells missing in the report (exit 1). "
                    "--protocol loso --adapt S adds the new-person rows (and new_person.png): "
                    "each person's later session run by a population model of the others, "
                    "adapting, calibrated with --calibrate. See docs/evaluation/cluster.md "
                    "and docs/evaluation/cross-session.md.")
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
                   "does, without and with adaptation on its first SECONDS; with --protocol "
                   "loso also the new-person rows: a population model of the others run on "
                   "each person's held-out session (after its 'model trained' annotation) "
                   "without and with adaptation, scored after its first SECONDS (default: "
                   "none)")
    e.add_argument("--calibrate", type=_minutes_list, metavar="M1,M2,...",
                   help="with --protocol loso --adapt: also calibrate the population model on "
                   "the first M minutes of each person's calibration session (before the "
                   "annotation), against a model of those M minutes alone and one of the "
                   "whole session; comma-separated minutes, e.g. 0.5,1,2 (default: none)")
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

    lv = add_command(sub, "label-video", help="joint angles of the hand in a video, or live "
                     "from a camera over LSL",
                     description="Run the MediaPipe Hands model (world landmarks) on every "
                     "frame of a video and write an npz with 't' (n, seconds, the file's "
                     "frame times), 'angles' (n x 15 interior angles in degrees, bundle "
                     "joint order, NaN where no hand), 'detected' and 'refused' (n, bool: a "
                     "hand of the wrong side) and 'side' (JSON). Or live: --camera N|FILE "
                     "--lsl [NAME] streams each frame's angles (NaN: no hand) to an LSL outlet "
                     "stamped with the frame's capture time, until Ctrl-C/SIGTERM. Needs the "
                     "record extra (and lsl for --lsl): pip install 'trr-edge[record,lsl]'. "
                     "See docs/labels.md.")
    add_operand(lv, "--input", "VIDEO", "video file (e.g. .mp4, .avi, .gif) to label into "
                "--out", required=False)
    lv.add_argument("--out", help="output file, must end in .npz (with --input)")
    lv.add_argument("--camera", metavar="N|FILE",
                    help="live: a camera device index or node, or a video file played in real "
                    "time; needs --lsl")
    lv.add_argument("--lsl", nargs="?", const="trr-labels", metavar="NAME",
                    help="live: stream the angles as the LSL stream NAME (default: trr-labels)")
    lv.add_argument("--loop", action="store_true",
                    help="live: play a video file given as --camera again when it ends")
    lv.add_argument("--duration", type=positive_float, metavar="S",
                    help="live: stop after S seconds (default: until Ctrl-C/SIGTERM or the "
                    "end of a file)")
    _add_side_args(lv)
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
                     "part (degrees), and checks it (held-out NMSE, sync, labelled minutes: the "
                     "verdict in OUT/verdict.json); with --deploy, and only when every check "
                     "passes, put the bundle in the device's bundle directory with an atomic "
                     "switch of its 'current' link (refused: exit 1, each failed check and what "
                     "to do printed, the bundle kept). Every output is checked before the "
                     "recording starts. See docs/record.md.")
    se.add_argument("--out", required=True, help="session directory to write (recording, "
                    "run/, bundle/)")
    _add_record_args(se, minutes_help="minutes of EMG to record, counted from the first "
                     "sample: 8, or with --init 2 minutes of training data plus the held-out "
                     "part (2.5 at --holdout 0.2: a population model needs no more)")
    se.add_argument("--holdout", type=positive_float, default=0.2,
                    help="share of the recording, at its end, kept out of training to report "
                    "the error (at most 0.5)")
    se.add_argument("--bands", choices=["paper", "simplified"], default="paper",
                    help="three bands (the paper's) or one (simplified)")
    se.add_argument("--epochs", type=positive_int, help="maximum epochs: 200, or with --init "
                    "the calibration schedule's 60")
    se.add_argument("--seed", type=int, default=0, help="random seed")
    se.add_argument("--init", metavar="RUN",
                    help="calibrate the run in RUN (a population model, trained on many "
                    "people) on the session instead of training from scratch, as 'trr-export "
                    "train --init'; checked against the armband before recording (default: "
                    "from scratch)")
    se.add_argument("--deploy", help="the device's bundle directory (e.g. /var/lib/trr-edge): "
                    "deploy the new bundle there when every check passes (held-out error, "
                    "sync, labelled minutes); refused: exit 1, the bundle kept")
    se.add_argument("--deploy-anyway", action="store_true",
                    help="with --deploy: deploy also when checks failed, with a warning that "
                    "names them")
    se.add_argument("--label-delay-ms", type=float, metavar="MS",
                    help="the labels' known delay behind the EMG in ms (e.g. from 'trr-export "
                    "sync' on a longer session with this camera and armband), applied instead "
                    "of the estimate; the sync check then passes (default: the estimate, "
                    "applied only when confident)")
    se.add_argument("--max-nmse", type=positive_float, default=0.8,
                    help="held-out NMSE a model must reach to be deployed (1.0 is the mean "
                    "pose)")
    se.add_argument("--min-labelled-minutes", type=nonnegative_float,
                    help="minutes of training data with a hand in view (outside BAD_* spans) "
                    "a model must be trained on to be deployed: 2, or with --init 1 (a "
                    "population model calibrated on 1 minute beats one trained on it from scratch)")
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
