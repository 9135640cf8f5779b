"""``trr-edge``: the device commands (run, replay, check, record-playback, deploy, learn).

``run`` reloads its config file and bundle on SIGHUP (``systemctl reload trr-edge``); the
command-line flags given at start stay applied on every reload (see :mod:`edge.daemon`).
``deploy`` puts a bundle in place next to the running one (:mod:`edge.bundle.deploy`).
``learn`` is the learner beside the daemon; it needs torch, so its body lives outside
``edge`` and is found through the entry-point group :data:`LEARNER_GROUP`.

One dialect (:mod:`edge.cliutil`): what a command reads is an option (``--bundle``,
``--input``), what it writes ``--out`` (deploy's target ``--to``); the int8 model is ``--int8``.
"""

import logging
import shutil
import subprocess
import sys

from edge.bundle.deploy import deploy_bundle
from edge.cliutil import (
    ArgumentParser,
    add_command,
    add_force,
    add_operand,
    add_tool_options,
    input_file,
    int_at_least,
    main_for,
    nonnegative_float,
    output_file,
    positive_float,
    rate_hz,
    save_npz,
)
from edge.config import load_config
from edge.endpoints import registry
from edge.errors import UserError
from edge.validate import validate

PROG = "trr-edge"
#: Where ``trr-edge learn`` finds its implementation (pyproject's entry points).
LEARNER_GROUP = "trr_edge.learner"
LEARN_EXTRA = "trr-edge learn needs the learn extra: pip install 'trr-edge[learn]'"
log = logging.getLogger("trr-edge")


def _load(bundle_path, quantized=False):
    # heavy (numpy, scipy, onnxruntime): imported by the commands that load a model
    from edge.bundle import load_bundle
    from edge.model import Model

    if not bundle_path:
        raise UserError("no bundle: pass --bundle DIR or set 'bundle:' in the config")
    bundle = load_bundle(bundle_path)
    return bundle, Model(bundle, quantized=quantized)


def cmd_run(args):
    # heavy (numpy, scipy, onnxruntime): only the commands that run a model import them
    from edge.bundle import load_bundle
    from edge.daemon import Daemon
    from edge.model import Model

    overrides = {"bundle": args.bundle, "source": args.source, "hand": args.hand,
                 "rate_hz": args.rate, "telemetry": args.telemetry,
                 "duration_s": args.duration,
                 "int8": True if args.int8 else (False if args.float else None)}
    overrides["view"] = args.view  # --view [HOST:]PORT over the config's view:
    overrides["also"] = args.also  # --also SINK (repeatable) replaces the config's also:

    def read_config():
        # the same on start and on every reload: the file, then the start's flags over it
        cfg = load_config(args.config, overrides)
        if args.summary_every is not None:
            cfg.monitor.summary_every_s = args.summary_every
        if args.adapt is not None:
            cfg.adapt.seconds = args.adapt  # checked with the rest by validate()
        if args.labels is not None:  # --labels, --mirror, --arm: the labels section
            cfg.labels.source = args.labels
        if args.mirror:
            cfg.labels.mirror = True
        if args.arm is not None:
            cfg.labels.arm = args.arm
        return cfg

    cfg = read_config()
    logging.getLogger().setLevel(cfg.log_level.upper() if not args.verbose else logging.DEBUG)
    if not cfg.bundle:
        raise UserError("no bundle: pass --bundle DIR or set 'bundle:' in the config")
    bundle = load_bundle(cfg.bundle)
    # the validation `check` runs, before the model is loaded (Daemon runs it again)
    validate(cfg, bundle)
    model = Model.chosen(bundle, cfg.int8)
    daemon = Daemon(cfg, bundle, model)
    daemon.config_loader = read_config  # SIGHUP: re-read, re-validate, swap or keep the old
    daemon.install_signals()
    log.info("%s", bundle.summary())
    log.info("model: %s", model.choice)
    population_notice(bundle, cfg)
    log.info("source %s -> hand %s at %g Hz (a prediction every %d samples)", cfg.source,
             cfg.hand, cfg.rate_hz, daemon.step)
    return daemon.run(cfg.duration_s)


def population_notice(bundle, cfg):
    """Say what a population bundle does for its wearer: adapt over the first
    ``adapt.seconds`` (the hand follows the model before that, unadapted), or warn that with
    adaptation off it runs as trained on other people."""
    if not bundle.population:
        return
    n = len(bundle.population)
    if cfg.adapt.seconds > 0:
        log.info("population bundle (%d people): it adapts to the wearer over the first %g s "
                 "of signal (adapt.seconds); until then the hand follows the model unadapted",
                 n, cfg.adapt.seconds)
    else:
        log.warning("population bundle (%d people) with adaptation off: it runs as trained on "
                    "other people; set adapt.seconds (default 60) so it adapts to the wearer", n)


def cmd_replay(args):
    # heavy (numpy, scipy, onnxruntime): only the commands that run a model import them
    import numpy as np

    from edge.monitor import Monitor, SystemProbe
    from edge.pipeline import Pipeline, adapt_options, step_for_rate
    from edge.sources.replay import ReplaySource

    out = output_file(args.out, args.force, suffix=".npz")
    input_file(args.input)
    cfg = load_config(args.config)
    # replay's own defaults: no adaptation, no artifact gate (the angles of predict)
    cfg.adapt.seconds, cfg.potato.threshold_sigma = args.adapt, args.potato
    bundle, model = _load(args.bundle, args.int8)
    validate(cfg, bundle, source=False, hand=False)  # replay has its own source, no hand
    source = ReplaySource(args.input, realtime=False, chunk=args.chunk)
    bundle.check_source(source.fs, source.n_channels)
    step = step_for_rate(bundle.spec, args.rate)
    n, context = source.emg.shape[1], bundle.spec.context
    if n < context:
        raise UserError(f"{args.input} is {n / source.fs:.2f} s long ({n} samples); a "
                        f"prediction needs at least {context / source.fs:.2f} s ({context} "
                        "samples, one sequence of windows): use a longer recording")
    ts, raws = [], []
    # a Monitor counts the windows skipped over the whole run (no summary line, no probe)
    monitor = Monitor(SystemProbe(vcgencmd=None), summary_every_s=0)
    pipe = Pipeline(bundle, model, step, saturation=cfg.stream.saturation_uv,
                    settle=cfg.stream.settle_samples, monitor=monitor,
                    on_prediction=lambda t, raw, _g: (ts.append(t), raws.append(raw.copy())),
                    **adapt_options(cfg))
    source.start()
    while not source.finished:
        chunk = source.read()
        if chunk.shape[1]:
            pipe.push(chunk)
    angles = np.stack(raws) if raws else np.zeros((0, bundle.n_joints), np.float32)
    save_npz(out, angles=angles, t=np.asarray(ts, dtype=np.int64))
    skipped, artifacts = monitor.skipped_windows, monitor.artifact_windows
    ad = pipe.adaptation
    adapted = ""
    if ad.enabled:
        adapted = (f"; adapted at sample {ad.switch_sample}" if ad.adapted else
                   f"; not adapted (the recording is shorter than --adapt {args.adapt:g} s)")
    print(f"{len(ts)} predictions at {args.rate:g} Hz written to {out}"
          f"{f'; {skipped} windows skipped' if skipped else ''}"
          f"{f'; {artifacts} artifact windows' if artifacts else ''}{adapted}")


def cmd_check(args):
    """Verify a bundle and/or a config with the validation `run` uses (edge.validate)."""
    cfg = load_config(args.config) if args.config else None
    bundle_path = args.bundle or (cfg.bundle if cfg is not None else None)
    if not bundle_path:
        if cfg is None:
            raise UserError("nothing to check: pass --bundle DIR and/or --config FILE")
        print(f"config {args.config}: ok (source {cfg.source}, hand {cfg.hand}, "
              f"{cfg.rate_hz:g} Hz); without a bundle the rate, guard.safe_pose and the "
              "hand's joint order are not checked: add --bundle DIR")
        return 0
    bundle, _ = _load(bundle_path)
    if bundle.int8_path is not None:
        _load(bundle_path, quantized=True)
    if cfg is not None:
        validate(cfg, bundle)
        print(f"config {args.config}: ok (source {cfg.source}, hand {cfg.hand}, "
              f"{cfg.rate_hz:g} Hz)")
    print(bundle.summary())
    print(model_choices(bundle, cfg.int8 if cfg is not None else None))
    print(f"ok: {len(bundle.manifest['files'])} files verified against the manifest")


def model_choices(bundle, requested=None):
    """The model `run` takes here, and on every other platform the bundle records an int8
    difference for (``check``'s line)."""
    # heavy (onnxruntime): only check, which has loaded the model already, comes here
    from edge.model import choose_int8, runtime_platform

    here = runtime_platform()
    lines = [f"model here ({here['machine']}): {choose_int8(bundle, requested, here)[1]}"]
    for d in bundle.int8_deltas:
        if d.machine and d.machine != here["machine"]:
            there = {"machine": d.machine, "isa": list(d.isa)}
            lines.append(f"model on {d.machine}: {choose_int8(bundle, requested, there)[1]}")
    return "\n".join(lines)


def cmd_measure_int8(args):
    """The bundle's int8 model against its float model on a recording, on this machine: the
    record ``trr-export bundle --int8-platform`` adds to the bundle."""
    # heavy (numpy, onnxruntime): only the commands that run a model import them
    import json

    import numpy as np

    from edge.bundle import MODEL_INT8
    from edge.features import StreamingFeatures, make_sequences
    from edge.model import int8_difference
    from edge.sources.replay import read_emg

    out = output_file(args.out, args.force, suffix=".json")
    input_file(args.input)
    bundle, _ = _load(args.bundle)
    bundle.model_file(quantized=True)  # a bundle without int8: the message says how
    emg, fs = read_emg(args.input)
    bundle.check_source(fs, emg.shape[0])
    feats = StreamingFeatures(bundle.spec, bundle.state)  # the device's features, hop apart
    ends, vectors = [], []
    for i in range(0, emg.shape[1], 5000):
        feats.push(emg[:, i : i + 5000])
        ends.append(feats.ends.copy())
        vectors.append(feats.vectors.copy())
    _, seqs = make_sequences(bundle.spec, np.concatenate(ends), np.concatenate(vectors))
    if not len(seqs):
        raise UserError(f"{args.input} is too short for one sequence of windows "
                        f"({bundle.spec.context / fs:.2f} s); use a recording of a minute or more")
    record = int8_difference(bundle, seqs.astype(np.float32))
    record["model_sha256"] = bundle.manifest["files"][MODEL_INT8]["sha256"]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1) + "\n")
    isa = " ".join(record["isa"]) or "no listed integer features"
    print(f"|int8 - float| mean {record['mean_abs_diff_deg']:.3f} max "
          f"{record['max_abs_diff_deg']:.3f} deg on {record['machine']} ({isa}), "
          f"{len(seqs)} sequences; record written to {out}: add it to the bundle with "
          f"'trr-export bundle --run RUN --out DIR --int8 --int8-platform {out.name}'")


def cmd_record_playback(args):
    # heavy (numpy; mne for a .fif): only this command writes playback files
    from edge.sources.recording_file import write_playback_file

    out = output_file(args.out, args.force)
    input_file(args.input)
    out.parent.mkdir(parents=True, exist_ok=True)
    n = write_playback_file(args.input, out)
    print(f"{n} samples written to {out} (the SDK's file format, armband row layout); "
          f"stream it with --source playback:{out}")


def cmd_deploy(args):
    result = deploy_bundle(args.bundle, args.to, name=args.name)
    print(f"deployed {args.bundle} as {result.bundle_dir}; {result.current} -> "
          f"{result.target}" + (f" (was {result.previous})" if result.previous else ""))
    reload_cmd = ["systemctl", "reload", "trr-edge"]
    if not args.reload:
        print(f"the running service still uses the old bundle: run "
              f"'sudo {' '.join(reload_cmd)}' (or pass --reload)")
        return 0
    if shutil.which("systemctl") is None:
        print(f"systemctl is not available here: run '{' '.join(reload_cmd)}' on the device "
              "(or send SIGHUP to the trr-edge run process)")
        return 0
    try:
        done = subprocess.run(reload_cmd, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise UserError(f"the bundle is deployed but '{' '.join(reload_cmd)}' failed ({exc});"
                        " run it by hand, or restart the service") from exc
    if done.returncode != 0:
        why = (done.stderr or done.stdout).strip().splitlines()
        raise UserError(f"the bundle is deployed but '{' '.join(reload_cmd)}' failed "
                        f"({why[-1] if why else f'exit status {done.returncode}'}); run it as "
                        "root (sudo), or restart the service")
    print(f"reload requested ({' '.join(reload_cmd)}); 'journalctl -u trr-edge' says whether "
          "the new bundle was taken or refused")
    return 0


def find_learner():
    """The learner's callable from :data:`LEARNER_GROUP`, or :class:`UserError` (one line)."""
    from importlib.metadata import entry_points  # only `learn` looks plug-ins up by group

    for ep in sorted(entry_points(group=LEARNER_GROUP), key=lambda e: e.name):
        try:
            return ep.load()
        except ImportError as exc:  # torch (or the learner itself) is not installed
            log.debug("learner %s cannot be loaded: %s", ep.value, exc)
            raise UserError(LEARN_EXTRA) from exc
    raise UserError(LEARN_EXTRA)


def cmd_learn(args):
    learner = find_learner()
    return learner(args.config, once=args.once, every=args.every, device_dir=args.device_dir)


def build_parser():
    p = ArgumentParser(prog=PROG, description="TRR Edge device runtime: EMG in, finger "
                       "joint angles out.")
    add_tool_options(p)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = add_command(sub, "run", help="run the daemon",
                    description="Stream EMG from a source through the bundle's model to a "
                    "hand. Flags override the config file.")
    r.add_argument("--config", help="YAML config, see docs/config.md (default: none, the "
                   "built-in settings)")
    r.add_argument("--bundle", help="bundle directory (default: the config's 'bundle:')")
    # the endpoint strings each flag takes, from the registry (a plug-in's kinds included)
    r.add_argument("--source", help=f"{registry.forms('source', ', ')} (default: the "
                   "config's, else synthetic)")
    r.add_argument("--hand", help=f"{registry.forms('hand', ', ')} (default: the config's, "
                   "else none)")
    r.add_argument("--also", action="append", metavar="SINK",
                   help=f"an output beside the hand, repeatable: {registry.forms('observer')} "
                   "(default: the config's also, else none; docs/lsl.md)")
    r.add_argument("--rate", type=rate_hz, help="predictions per second: 10, 20 or 50 "
                   "(default: the config's, else 10)")
    r.add_argument("--telemetry", help="append per-prediction timings to this JSONL file "
                   "(default: none)")
    r.add_argument("--duration", type=positive_float,
                   help="stop after this many seconds (default: run until stopped)")
    which = r.add_mutually_exclusive_group()
    which.add_argument("--int8", action="store_true",
                       help="run the bundle's int8 model (model.int8.onnx) (default: the "
                       "config's int8, else int8 where the bundle records it within one servo "
                       "step of the float model on this platform, else float; 'check' says "
                       "which)")
    which.add_argument("--float", action="store_true",
                       help="run the bundle's float model (model.onnx) whatever the config "
                       "and the bundle say")
    r.add_argument("--summary-every", type=positive_float,
                   help="seconds between summary lines (default: the config's, else 10)")
    r.add_argument("--adapt", type=nonnegative_float, metavar="SECONDS",
                   help="seconds of signal to adapt to the session on before switching to "
                   "its own z-score and references, 0 for none (default: the config's "
                   "adapt.seconds, else 60)")
    r.add_argument("--view", metavar="[HOST:]PORT",
                   help="serve a read-only live view of the hand and the device on this "
                   "port (host 127.0.0.1 unless given; 0.0.0.0:PORT for every network, with "
                   "a warning) (default: the config's view, else off; docs/view.md)")
    r.add_argument("--labels", metavar="camera:N|lsl:NAME",
                   help="labels while in use, kept for the learner: camera:N (a camera index "
                   "or a video file, read by trr-export label-video) or lsl:NAME (an LSL "
                   "stream of 15 angles) (default: the config's labels.source, else none; "
                   "docs/learning.md)")
    r.add_argument("--mirror", action="store_true",
                   help="the camera sees the other hand, the one without the armband "
                   "(default: the config's labels.mirror, else off)")
    r.add_argument("--arm", choices=("right", "left"),
                   help="the armband's side, for the camera's labels (default: the config's "
                   "labels.arm, else right)")
    r.epilog = "endpoint kinds (--source; --hand, --also):\n" + "\n".join(
        registry.summaries())
    r.set_defaults(func=cmd_run)

    rp = add_command(sub, "replay", help="run a recording through the device path",
                     description="Push a recording through the daemon's processing path as "
                     "fast as possible; writes an npz with 'angles' (model output, degrees) "
                     "and 't' (sample index of each prediction's newest window's last "
                     "sample), as 'trr-export predict' does.")
    rp.add_argument("--bundle", required=True, help="bundle directory")
    rp.add_argument("--input", required=True, help="recording: .fif (needs mne) or SDK .csv")
    rp.add_argument("--out", required=True, help="output file, must end in .npz")
    rp.add_argument("--rate", type=rate_hz, default=10.0,
                    help="predictions per second: 10, 20 or 50")
    rp.add_argument("--chunk", type=int_at_least(1), default=25,
                    help="samples per chunk pushed through the pipeline")
    rp.add_argument("--config", help="YAML config for the stream options (default: none, "
                    "the built-in settings)")
    rp.add_argument("--int8", action="store_true",
                    help="use the bundle's int8 model (model.int8.onnx)")
    rp.add_argument("--adapt", type=nonnegative_float, default=0.0, metavar="SECONDS",
                    help="adapt to the recording's first SECONDS of signal, as the daemon "
                    "does (adapt.rate and adapt.rotation from --config); 0: off")
    rp.add_argument("--potato", type=nonnegative_float, default=0.0, metavar="SIGMA",
                    help="skip artifact windows beyond SIGMA standard deviations of the "
                    "log distance (the daemon's potato.threshold_sigma, 2.5-3); 0: off")
    add_force(rp, "an existing --out")
    rp.set_defaults(func=cmd_replay)

    mi = add_command(sub, "measure-int8", help="measure the int8 model here",
                     description="Compute a recording's feature sequences as the device does "
                     "and run the bundle's float and int8 models on them; writes the "
                     "difference on this machine (mean and max |int8 - float|, degrees, with "
                     "the machine, ONNX Runtime and CPU features) as a JSON record, which "
                     "'trr-export bundle --int8-platform' adds to the bundle so that the "
                     "daemon here runs int8 by default when it is within one servo step.")
    mi.add_argument("--bundle", required=True, help="bundle directory (with model.int8.onnx)")
    mi.add_argument("--input", required=True, help="recording: .fif (needs mne) or SDK .csv")
    mi.add_argument("--out", required=True, help="the record to write, must end in .json")
    add_force(mi, "an existing --out")
    mi.set_defaults(func=cmd_measure_int8)

    c = add_command(sub, "check", help="verify a bundle and/or a config",
                    description="Verify a bundle (hashes, schema, model) and a config; "
                    "print a summary (exit 0) or the problem (exit 1).")
    c.add_argument("--bundle", help="bundle directory to verify (default: the config's "
                   "'bundle:', if any)")
    c.add_argument("--config", help="YAML config to validate (default: none)")
    c.set_defaults(func=cmd_check)

    w = add_command(sub, "record-playback", help="write a recording in the SDK's file format",
                    description="Convert a recording (.fif) to the SDK's file format with "
                    "the armband's row layout, for --source playback:FILE.")
    add_operand(w, "--input", "INPUT", "recording (.fif)")
    add_operand(w, "--out", "OUT", "output file (.csv)")
    add_force(w, "an existing --out")
    w.set_defaults(func=cmd_record_playback)

    dp = add_command(sub, "deploy", help="put a bundle in place for the service",
                     description="Copy a bundle into DIR/bundles/NAME (a new directory, "
                     "verified before it is used), then switch the DIR/current link to it in "
                     "one rename. Existing bundles are never replaced and old ones are kept. "
                     "The service's config names DIR/current; see docs/deploy-pi.md.")
    add_operand(dp, "--bundle", "BUNDLE", "bundle directory to deploy")
    dp.add_argument("--to", required=True, metavar="DIR",
                    help="the device's bundle directory, holding bundles/ and current "
                    "(e.g. /var/lib/trr-edge)")
    dp.add_argument("--name", help="name of the new directory under DIR/bundles (default: "
                    "the bundle's directory name and the UTC time, NAME-YYYYmmddTHHMMSSZ)")
    dp.add_argument("--reload", action="store_true", help="then ask the running service to "
                    "take it: 'systemctl reload trr-edge' (SIGHUP)")
    dp.set_defaults(func=cmd_deploy)

    ln = add_command(sub, "learn", help="fine-tune on the kept data, deploy only if better",
                     description="The learner beside the daemon: after learn.every_labelled_s "
                     "of new labelled signal kept by the daemon, fine-tune the running model, "
                     "compare both on the newest learn.holdout_s, and deploy the candidate "
                     "(then SIGHUP the daemon) only if it is better by learn.margin_deg. "
                     "Needs the learn extra; see docs/learning.md.")
    ln.add_argument("--config", required=True, help="the daemon's YAML config: 'bundle:' must "
                    "be a deploy directory's 'current' link; its learn: and labels: sections "
                    "are used")
    ln.add_argument("--once", action="store_true", help="one round (or one look at the kept "
                    "data when there is not enough), then exit")
    ln.add_argument("--every", type=positive_float, metavar="SECONDS", help="seconds of new "
                    "labelled signal per round (default: the config's learn.every_labelled_s)")
    ln.add_argument("--device-dir", metavar="DIR", help="where candidates are deployed "
                    "(default: the directory holding the config's 'current' link)")
    ln.set_defaults(func=cmd_learn)
    return p


def main(argv=None):
    return main_for(build_parser, PROG, argv)


if __name__ == "__main__":
    sys.exit(main())
