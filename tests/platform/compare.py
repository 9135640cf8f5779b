"""The Python half of ``tests/platform/aarch64.sh``: the checks the shell script cannot say well.

Host-side commands (the project's virtualenv):

- ``mirror`` prints the Debian archive of the machine's own apt sources (deb822
  ``/etc/apt/sources.list.d/*.sources`` or one-line ``*.list`` / ``/etc/apt/sources.list``),
  so no mirror is ever written into the repository; ``TRR_AARCH64_MIRROR`` overrides it.
- ``requirements WHEEL`` prints the device's requirements from the project wheel's metadata,
  one a line, for pip: the base dependencies, the ``hand`` extra, and mne (of the ``export``
  extra) because ``trr-edge replay`` reads FIF recordings with it.
- ``angles HOST.npz GUEST.npz [...]`` compares replays pairwise: same prediction times, same
  shape, all finite, and max |diff| of the angles at most ``--tol`` degrees; prints the
  max |diff|.
- ``predictions TELEMETRY.jsonl`` counts the predictions a ``trr-edge run`` wrote (each with
  finite angles) and fails below ``--at-least``.
- ``learn-requirements WHEEL --torch VERSION`` prints the learn extra's requirements
  (``trr-edge learn``) with torch pinned to VERSION (a CPU-only aarch64 release).
- ``torch-deps SITE`` prints the requirements of the torch installed (``--no-deps``) in the
  site directory SITE that an aarch64 CPU install needs: pip evaluates environment markers on
  the host, not for ``--platform``, so the x86_64-only CUDA packages would be asked for.
- ``keep DIR --bundle BUNDLE --recording FIF`` lays out a tiny learner's world in ``DIR``:
  the bundle deployed into ``DIR/dev`` (``current``), kept segments of the recording's windows
  in ``DIR/keep`` (labels: the recording's angles) and ``DIR/config.yaml`` (1-2 epochs).
- ``decided KEEP_DIR`` checks that a learner round logged ``trained`` and then ``rejected``
  or ``deployed``, and prints them.
- ``int8 X86_FLOAT X86_INT8 ARM_FLOAT ARM_INT8`` measures the int8 model on each platform
  against that platform's float replay and the two int8 replays against each other (mean
  and max |diff|), prints them beside what the bundle's manifest records (``--bundle``), and
  fails when the aarch64 int8 replay differs from its float one, or from the x86 int8
  replay, by more than ``--bound`` degrees; ``--platform`` (the guest's
  ``edge.model.runtime_platform()`` as JSON) names the aarch64 side, and ``--record`` writes
  its difference in the form of the manifest's ``int8.platforms`` entries.

Guest-side command (the emulated Python of the arm64 root):

- ``imports`` imports every module of ``edge`` and ``firmware_bridge`` (walking the
  packages), loads every ``trr_edge.sinks`` entry point, checks that the installed
  ``trr-edge`` distribution's device requirements are installed, that the interpreter runs on
  aarch64, and that the MindRove SDK loaded its aarch64 library.

A failed check is one line on stderr and exit 1 (a :class:`CheckFailed`), as the project's
command-line tools report user errors; the shell script shows it with its step's log.
"""

import email.parser
import importlib
import json
import math
import os
import platform
import re
import sys
import zipfile
from pathlib import Path

from edge.cliutil import ArgumentParser, run
from edge.errors import UserError

PROG = "tests/platform/compare.py"
PACKAGES = ("edge", "firmware_bridge")
DEVICE_EXTRAS = ("hand",)
# packages of other extras the device needs all the same: replay of FIF recordings
DEVICE_EXTRA_PACKAGES = {"export": ("mne",)}
SOURCES_LIST = Path("/etc/apt/sources.list")
SOURCES_DIR = Path("/etc/apt/sources.list.d")
OS_RELEASE = Path("/etc/os-release")


class CheckFailed(UserError):
    """A check of the platform proof failed; the message says what differs and where."""


# --- apt sources -----------------------------------------------------------------------------


def _one_line_entries(text):
    """(types, uris, suites) of each ``deb URI SUITE COMPONENT...`` line."""
    for line in text.splitlines():
        line = re.sub(r"\[[^\]]*\]", " ", line.split("#", 1)[0]).split()
        if len(line) >= 3:
            yield [line[0]], [line[1]], [line[2]]


def _deb822_entries(text):
    """(types, uris, suites) of each enabled stanza of a ``.sources`` file."""
    for stanza in re.split(r"\n\s*\n", text):
        fields, key = {}, None
        for line in stanza.splitlines():
            if line.startswith("#") or not line.strip():
                continue
            if line[0] in " \t" and key:  # a continuation line
                fields[key] += " " + line.strip()
                continue
            key, _, value = line.partition(":")
            key = key.strip().lower()
            fields[key] = value.strip()
        if fields.get("enabled", "yes").lower() == "no":
            continue
        yield (fields.get("types", "").split(), fields.get("uris", "").split(),
               fields.get("suites", "").split())


def apt_mirror(sources_list=SOURCES_LIST, sources_dir=SOURCES_DIR, os_release=OS_RELEASE):
    """The Debian archive URI of the machine's apt sources.

    Binary (``deb``) entries only, not the security archive; an entry for the machine's own
    release (``VERSION_CODENAME`` of os-release, with or without ``-updates``) comes before
    any other (a third-party repository of its own suite name), else the first one in apt's
    reading order.
    """
    files = [Path(sources_list)] if Path(sources_list).is_file() else []
    if Path(sources_dir).is_dir():
        files += sorted(p for p in Path(sources_dir).iterdir()
                        if p.suffix in (".list", ".sources") and p.is_file())
    codename = None
    try:
        for line in Path(os_release).read_text().splitlines():
            if line.startswith("VERSION_CODENAME="):
                codename = line.split("=", 1)[1].strip().strip('"') or None
    except OSError:
        pass  # no os-release: the first Debian entry will do
    candidates = []
    for path in files:
        try:
            text = path.read_text()
        except OSError:
            continue  # an unreadable list is apt's business, not ours
        entries = _deb822_entries(text) if path.suffix == ".sources" else _one_line_entries(text)
        for types, uris, suites in entries:
            if "deb" not in types:
                continue
            suites = [s for s in suites if not re.search(r"-security$|/updates$", s)]
            for uri in uris:
                if suites and uri.startswith(("http://", "https://", "file:/")):
                    own = codename is not None and any(
                        s.removesuffix("-updates") == codename for s in suites)
                    candidates.append((not own, len(candidates), uri.rstrip("/")))
    if not candidates:
        raise CheckFailed(
            f"no Debian archive found in the apt sources ({sources_list}, {sources_dir}/"
            "*.sources, *.list); add one there or set TRR_AARCH64_MIRROR=URL of a Debian "
            "mirror")
    return min(candidates)[2]


# --- requirements ----------------------------------------------------------------------------


def _name(spec):
    match = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", spec)
    return match.group(1).lower().replace("_", "-") if match else spec.strip()


def device_requirements(wheel, extras=DEVICE_EXTRAS, extra_packages=None):
    """The device's requirement lines from the ``Requires-Dist`` of a built wheel."""
    extra_packages = DEVICE_EXTRA_PACKAGES if extra_packages is None else extra_packages
    try:
        with zipfile.ZipFile(wheel) as z:
            meta = [n for n in z.namelist() if n.endswith(".dist-info/METADATA")]
            if len(meta) != 1:
                raise CheckFailed(f"{wheel} is not a wheel with one METADATA; build it with "
                                  "'pip wheel --no-deps .'")
            msg = email.parser.Parser().parsestr(z.read(meta[0]).decode())
    except (OSError, zipfile.BadZipFile) as exc:
        raise CheckFailed(f"cannot read the project wheel {wheel} ({exc}); build it with "
                          "'pip wheel --no-deps .'") from exc
    lines = []
    for req in msg.get_all("Requires-Dist") or []:
        spec, _, marker = req.partition(";")
        extra = re.fullmatch(r"""\s*extra\s*==\s*["']([^"']+)["']\s*""", marker)
        if not marker.strip():
            lines.append(spec.strip())
        elif extra is None:
            lines.append(req.strip())  # an environment marker: pip evaluates it
        elif extra.group(1) in extras or _name(spec) in extra_packages.get(extra.group(1), ()):
            lines.append(spec.strip())
    if not lines:
        raise CheckFailed(f"{wheel} declares no requirements; is it the trr-edge wheel?")
    return lines


def learn_requirements(wheel, torch_version):
    """The learn extra's requirement lines, torch pinned to ``torch_version`` (no local
    ``+cpu`` label)."""
    base = set(device_requirements(wheel, extras=(), extra_packages={}))
    lines = [r for r in device_requirements(wheel, extras=("learn",), extra_packages={})
             if r not in base]
    if not any(_name(r) == "torch" for r in lines):
        raise CheckFailed(f"{wheel} has no learn extra with torch; is it this version's wheel?")
    pin = f"torch=={torch_version.split('+')[0]}"
    return [pin if _name(r) == "torch" else r for r in lines]


#: Packages of a torch wheel's requirements that are GPU runtimes, never needed on the Pi.
GPU_PACKAGES = re.compile(r"^(nvidia-|cuda-|triton$)")


def torch_deps(site):
    """The requirement lines of ``SITE/torch-*.dist-info`` a CPU-only aarch64 install needs:
    no extras, nothing only for x86_64, no GPU runtime."""
    metas = sorted(Path(site).glob("torch-*.dist-info/METADATA"))
    if not metas:
        raise CheckFailed(f"no torch in {site}: install it there first (pip install --no-deps "
                          "--target)")
    msg = email.parser.Parser().parsestr(metas[-1].read_text())
    lines = []
    for req in msg.get_all("Requires-Dist") or []:
        spec, _, marker = req.partition(";")
        if "extra" in marker or "x86_64" in marker or GPU_PACKAGES.match(_name(spec)):
            continue
        lines.append(req.strip())
    return lines


def make_keep(directory, bundle_dir, recording, epochs=2):
    """A deploy directory, kept segments of ``recording`` and a learner's config in
    ``directory`` (host side; see the module's docstring)."""
    import numpy as np
    import yaml

    from edge.bundle import load_bundle
    from edge.bundle.deploy import deploy_bundle
    from edge.features import batch_features
    from edge.learning.keep import Segment, features_identity, write_segment
    from edge.model import Model
    from edge.recordings import read_recording

    d = Path(directory)
    deploy_bundle(bundle_dir, d / "dev", name="first")
    bundle = load_bundle(d / "dev" / "current")
    rec = read_recording(recording)
    spec = bundle.spec
    ends, feats = batch_features(spec, bundle.state, rec.emg)
    ends, x = np.asarray(ends, np.int64), np.asarray(feats, np.float32)
    k = spec.seq_len
    pred = np.full((len(ends), bundle.n_joints), np.nan, np.float32)
    pred[k - 1:] = Model(bundle).predict_batched(
        np.stack([x[i - k + 1:i + 1] for i in range(k - 1, len(ends))]))
    angles = np.asarray(rec.angles, np.float32).T  # (n_times, J): the label at each end
    labels = angles[np.minimum(ends - 1, angles.shape[0] - 1)]
    meta = {"fs": spec.fs, "hop": spec.hop, "seq_len": k, "joints": list(bundle.joints.names),
            "features_sha256": features_identity(bundle), "delay_ms": 0.0,
            "model_sha256": bundle.manifest["files"]["model.onnx"]["sha256"]}
    (d / "keep").mkdir(parents=True, exist_ok=True)
    for i, part in enumerate(np.array_split(np.arange(len(ends)), 3)):
        write_segment(d / "keep" / f"seg-{i + 1:06d}.npz", Segment(
            end=ends[part], x=x[part], valid=np.ones(len(part), bool),
            adapted=np.zeros(len(part), bool), pred=pred[part],
            label_t=ends[part].astype(np.float64), label_y=labels[part], meta=meta))
    seconds = len(ends) * spec.hop / spec.fs
    cfg = {"bundle": str(d / "dev" / "current"),
           "learn": {"keep_dir": str(d / "keep"), "every_labelled_s": 10, "holdout_s": 10,
                     "epochs": epochs, "margin_deg": 0.0}}
    (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    return f"{len(ends)} windows ({seconds:.0f} s) in 3 segments"


def decided(keep_dir):
    from edge.learning import decisions

    recs = decisions.read(keep_dir)
    events = [r["event"] for r in recs]
    if len(events) < 2 or events[0] != "trained" or events[-1] not in ("rejected", "deployed"):
        raise CheckFailed(f"{keep_dir}: the learner logged {events or 'nothing'}, expected "
                          "trained then rejected or deployed")
    last = recs[-1]
    return (f"{last['event']}: running {last.get('running_ae', float('nan')):.2f} deg, "
            f"candidate {last.get('candidate_ae', float('nan')):.2f} deg, trained "
            f"{recs[0]['windows']} windows in {recs[0]['seconds']:.0f} s")


# --- results ---------------------------------------------------------------------------------


def replay_diff(host, guest):
    """|angles of ``host`` - angles of ``guest``| (degrees, float64) and the prediction
    times, for two replays of the same recording; CheckFailed unless they are that."""
    import numpy as np

    try:
        with np.load(host) as a, np.load(guest) as b:
            ha, ga, ht, gt = a["angles"], b["angles"], a["t"], b["t"]
    except (OSError, KeyError, ValueError) as exc:
        raise CheckFailed(f"cannot read the replays {host} and {guest}: {exc}") from exc
    if ha.shape != ga.shape or ht.shape != gt.shape or not np.array_equal(ht, gt):
        raise CheckFailed(
            f"{guest} has {ga.shape} angles at {gt.size} times, {host} {ha.shape} at "
            f"{ht.size}: the replays are not of the same predictions")
    if not ha.size:
        raise CheckFailed(f"{host} holds no predictions: the recording is too short")
    if not (np.isfinite(ha).all() and np.isfinite(ga).all()):
        raise CheckFailed(f"non-finite angles in {host} or {guest}")
    return np.abs(ha.astype(float) - ga.astype(float)), ht


def compare_angles(pairs, tol):
    """Max |diff| (degrees) over pairs of replay files; CheckFailed beyond ``tol``."""
    import numpy as np

    worst, report = 0.0, []
    for host, guest in pairs:
        diff, ht = replay_diff(host, guest)
        i, j = np.unravel_index(int(np.argmax(diff)), diff.shape)
        d = float(diff[i, j])
        report.append(f"{Path(guest).name}: {diff.shape[0]} predictions x {diff.shape[1]} joints, "
                      f"max |diff| {d:.3g} deg (prediction {i}, joint {j})")
        if d > tol:
            raise CheckFailed(f"aarch64 and x86 replays differ by {d:.3g} deg > {tol:g} deg at "
                              f"prediction {i} (t {int(ht[i])}), joint {j}: {guest} vs {host}")
        worst = max(worst, d)
    return worst, report


def compare_int8(x86_float, x86_int8, arm_float, arm_int8, bound):
    """The int8 model against the float one on each platform, and across platforms.

    Returns
    -------
    figures : dict
        ``"aarch64"``, ``"x86_64"`` (int8 vs that platform's float replay) and ``"across"``
        (aarch64 int8 vs x86 int8): each ``{"n", "mean", "max"}`` in degrees, ``n`` the
        number of predictions.

    Raises
    ------
    CheckFailed
        The aarch64 int8 replay differs from its float replay, or from the x86 int8 one, by
        more than ``bound`` degrees (or the replays are not of the same predictions).
    """
    figures = {}
    for key, (a, b) in {"aarch64": (arm_float, arm_int8), "x86_64": (x86_float, x86_int8),
                        "across": (x86_int8, arm_int8)}.items():
        diff, _ = replay_diff(a, b)
        figures[key] = {"n": int(diff.shape[0]), "mean": float(diff.mean()),
                        "max": float(diff.max())}
    for key, what in (("aarch64", "its float replay"), ("across", "the x86 int8 replay")):
        got = figures[key]["max"]
        if got > bound:
            raise CheckFailed(
                f"the aarch64 int8 replay differs from {what} by up to {got:.3g} deg (mean "
                f"{figures[key]['mean']:.3g}), more than the {bound:g} deg allowed: the int8 "
                f"model computes other angles on aarch64 ({arm_int8} vs "
                f"{arm_float if key == 'aarch64' else x86_int8})")
    return figures


def recorded_int8(manifest_path):
    """The lines of the int8 differences a bundle's manifest records, one per platform."""
    from edge.bundle import int8_deltas

    try:
        manifest = json.loads(Path(manifest_path).read_text())
    except (OSError, ValueError) as exc:
        raise CheckFailed(f"cannot read the bundle manifest {manifest_path}: {exc}") from exc
    deltas = int8_deltas(manifest, manifest_path)
    if not deltas:
        raise CheckFailed(f"{manifest_path} records no int8 difference: write the bundle with "
                          "'trr-export bundle --run RUN --int8'")
    return [f"bundle records {d.describe()} ({d.n_sequences} validation sequences, ONNX "
            f"Runtime {d.onnxruntime or '?'})" for d in deltas]


def int8_model_sha(manifest_path):
    """The sha256 of the int8 model a bundle's manifest lists, or None."""
    from edge.bundle import MODEL_INT8

    files = json.loads(Path(manifest_path).read_text()).get("files", {})
    return files.get(MODEL_INT8, {}).get("sha256")


def count_predictions(path):
    """Telemetry rows of a run, each with a non-empty list of finite angles."""
    n = 0
    try:
        with open(path) as f:
            for k, line in enumerate(f, 1):
                row = json.loads(line)
                angles = row.get("angles") or []
                if not angles or not all(math.isfinite(a) for a in angles):
                    raise CheckFailed(f"{path} line {k}: a prediction without finite angles")
                n += 1
    except OSError as exc:
        raise CheckFailed(f"no telemetry at {path} ({exc.strerror}): the run made no "
                          "prediction") from exc
    except json.JSONDecodeError as exc:
        raise CheckFailed(f"{path} is not JSON lines ({exc})") from exc
    return n


# --- the guest -------------------------------------------------------------------------------


def module_names(package):
    """Every module of a package, walked on disk (the package itself first)."""
    import pkgutil

    pkg = importlib.import_module(package)
    names = [package]
    for info in pkgutil.walk_packages(pkg.__path__, package + ".", onerror=lambda name: None):
        names.append(info.name)
    return names


def check_guest(packages=PACKAGES, machine=None):
    """Import everything; return the lines that say what was checked.

    ``machine`` is the interpreter's (``platform.machine()``) unless given (tests).
    """
    from importlib.metadata import PackageNotFoundError, distribution, entry_points

    machine = platform.machine() if machine is None else machine
    lines = [f"{machine} Python {platform.python_version()}"]
    if machine != "aarch64":
        raise CheckFailed(f"this Python runs on {machine}, not aarch64: start it "
                          "through qemu-aarch64-static")
    failed, count = [], 0
    for package in packages:
        for name in module_names(package):
            count += 1
            try:
                importlib.import_module(name)
            except Exception as exc:  # noqa: BLE001 - every failure is reported, by module
                failed.append(f"{name} ({type(exc).__name__}: {exc})")
    if failed:
        raise CheckFailed(f"{len(failed)} of {count} modules fail to import: "
                          + "; ".join(failed))
    lines.append(f"{count} modules of {', '.join(packages)} imported, edge from "
                 f"{Path(importlib.import_module('edge').__file__).parent}")
    sinks = entry_points(group="trr_edge.sinks")
    for ep in sinks:
        ep.load()
    lines.append(f"sink entry points loaded: {', '.join(sorted(ep.name for ep in sinks))}")
    missing = []
    for req in distribution("trr-edge").requires or []:
        spec, _, marker = req.partition(";")
        if marker.strip() and not any(f'"{e}"' in marker for e in DEVICE_EXTRAS):
            continue
        try:
            distribution(_name(spec))
        except PackageNotFoundError:
            missing.append(spec.strip())
    if missing:
        raise CheckFailed("device requirements not installed: " + ", ".join(missing))
    from mindrove.board_shim import BoardControllerDLL

    lib = BoardControllerDLL.get_instance().lib._name
    if "/aarch64/" not in lib:
        raise CheckFailed(f"the MindRove SDK loaded {lib}, not its aarch64 library")
    lines.append(f"MindRove SDK library: {os.path.relpath(lib, Path(lib).parents[3])}")
    return lines


# --- command line ----------------------------------------------------------------------------


def build_parser():
    parser = ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("mirror", help="the Debian archive of the machine's apt sources")
    p.set_defaults(func=lambda a: print(os.environ.get("TRR_AARCH64_MIRROR") or apt_mirror()))
    p = sub.add_parser("requirements", help="the device's requirements, one a line")
    p.add_argument("wheel", help="the project's wheel")
    p.set_defaults(func=lambda a: print("\n".join(device_requirements(a.wheel))))
    p = sub.add_parser("learn-requirements", help="the learn extra's requirements, one a line")
    p.add_argument("wheel", help="the project's wheel")
    p.add_argument("--torch", required=True, help="the torch version to pin")
    p.set_defaults(func=lambda a: print("\n".join(learn_requirements(a.wheel, a.torch))))
    p = sub.add_parser("torch-deps", help="an aarch64 CPU torch's requirements, one a line")
    p.add_argument("site", help="the site directory torch was installed into (--no-deps)")
    p.set_defaults(func=lambda a: print("\n".join(torch_deps(a.site))))
    p = sub.add_parser("keep", help="a tiny learner's world: deploy dir, kept data, config")
    p.add_argument("dir", help="where to lay it out")
    p.add_argument("--bundle", required=True, help="the bundle to deploy (with network.npz)")
    p.add_argument("--recording", required=True, help="a FIF recording with angles")
    p.add_argument("--epochs", type=int, default=2, help="learn.epochs of the config")
    p.set_defaults(func=lambda a: print(make_keep(a.dir, a.bundle, a.recording, a.epochs)))
    p = sub.add_parser("decided", help="check the learner's decisions log")
    p.add_argument("keep_dir", help="the learner's keep directory")
    p.set_defaults(func=lambda a: print(decided(a.keep_dir)))
    p = sub.add_parser("angles", help="compare host and guest replays")
    p.add_argument("files", nargs="+", help="HOST.npz GUEST.npz pairs")
    p.add_argument("--tol", type=float, default=1e-3, help="degrees")
    p.add_argument("--max-file", help="also write the max |diff| to this file")
    p.set_defaults(func=_angles)
    p = sub.add_parser("predictions", help="count the predictions of a run's telemetry")
    p.add_argument("telemetry", help="the run's --telemetry file")
    p.add_argument("--at-least", type=int, default=1, help="fewest predictions accepted")
    p.set_defaults(func=_predictions)
    p = sub.add_parser("int8", help="the int8 model against the float one, per platform")
    p.add_argument("files", nargs=4, metavar="NPZ",
                   help="X86_FLOAT X86_INT8 ARM_FLOAT ARM_INT8 replays of one recording")
    p.add_argument("--bound", type=float, default=0.5, help="degrees")
    p.add_argument("--bundle", help="the bundle, for the differences its manifest records")
    p.add_argument("--platform", help="JSON of the aarch64 side's runtime_platform()")
    p.add_argument("--record", help="write the aarch64 difference as an int8.platforms entry")
    p.add_argument("--note", help="write a one-line summary to this file")
    p.set_defaults(func=_int8)
    p = sub.add_parser("imports", help="(in the emulated Python) import the device side")
    p.set_defaults(func=lambda a: print("\n".join(check_guest())))
    return parser


def _angles(args):
    if len(args.files) % 2:
        raise CheckFailed("angles takes HOST.npz GUEST.npz pairs: give an even number of files")
    pairs = list(zip(args.files[::2], args.files[1::2], strict=True))
    worst, report = compare_angles(pairs, args.tol)
    print("\n".join(report))
    print(f"max |diff| {worst:.3g} deg (tolerance {args.tol:g} deg)")
    if args.max_file:
        Path(args.max_file).write_text(f"{worst:.3g}\n")


def _int8(args):
    figures = compare_int8(*args.files, args.bound)
    arm = {"machine": "aarch64", "onnxruntime": None, "isa": []}
    if args.platform:
        try:
            arm = json.loads(Path(args.platform).read_text())
        except (OSError, ValueError) as exc:
            raise CheckFailed(f"cannot read the aarch64 platform {args.platform}: {exc}") from exc
    isa = " ".join(arm.get("isa") or []) or "no ISA flags"
    a, x, c = figures["aarch64"], figures["x86_64"], figures["across"]
    print(f"aarch64 ({isa}, ONNX Runtime {arm.get('onnxruntime') or '?'}) int8 vs float: "
          f"{a['n']} predictions, |diff| mean {a['mean']:.3g} max {a['max']:.3g} deg "
          f"(bound {args.bound:g} deg)")
    print(f"x86_64 int8 vs float: |diff| mean {x['mean']:.3g} max {x['max']:.3g} deg")
    print(f"aarch64 int8 vs x86_64 int8: |diff| mean {c['mean']:.3g} max {c['max']:.3g} deg "
          f"(bound {args.bound:g} deg)")
    if args.bundle:
        print("\n".join(recorded_int8(Path(args.bundle) / "manifest.json")))
    if args.record:
        entry = {**arm, "n_sequences": a["n"], "mean_abs_diff_deg": a["mean"],
                 "max_abs_diff_deg": a["max"]}
        sha = int8_model_sha(Path(args.bundle) / "manifest.json") if args.bundle else None
        if sha:  # the model it was measured on: the bundle writer compares it
            entry["model_sha256"] = sha
        Path(args.record).write_text(json.dumps(entry, indent=1) + "\n")
    if args.note:
        Path(args.note).write_text(
            f"int8 vs float max {a['max']:.3g} deg on aarch64, {x['max']:.3g} on x86_64\n"
            f"aarch64 int8 vs x86_64 int8 max {c['max']:.3g} deg, bound {args.bound:g}\n")


def _predictions(args):
    n = count_predictions(args.telemetry)
    print(f"{n} predictions")
    if n < args.at_least:
        raise CheckFailed(f"{args.telemetry}: {n} predictions, expected at least "
                          f"{args.at_least}: the daemon streamed but did not predict")


def main(argv=None):
    args = build_parser().parse_args(argv)
    return run(args.func, args, PROG)


if __name__ == "__main__":
    sys.exit(main())
