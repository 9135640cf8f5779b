"""The learner (``trr-edge learn``): fine-tune the running model on what the daemon kept, and
deploy the candidate only if it is better on the newest labelled signal.

Found by ``trr-edge learn`` through the entry-point group ``trr_edge.learner`` (edge imports
no torch). Its imports are torch, numpy and ``edge``, plus :mod:`export.nets` and
:mod:`export.bundle_writer` (which import no mne, pyriemann or matplotlib).

A round (:meth:`Learner.round`):

1. the running bundle is the config's ``bundle:`` (a deploy directory's ``current`` link); it
   must hold ``network.npz``;
2. the kept segments whose ``features_sha256`` is the running bundle's (or one of its learned
   ancestors': a candidate changes only the network) give targets (:func:`labels_at`) and
   sequences (:func:`sequences`); a round starts once ``learn.every_labelled_s`` of labelled
   windows newer than the last round's are kept;
3. the newest ``learn.holdout_s`` of labelled windows are held out; the rest (without the
   sequences overlapping the held-out ones) is split into training and a validation block
   (its newest fifth); the running network is fine-tuned for at most ``learn.epochs`` at
   ``learn.lr`` on one CPU thread, the best epoch on the validation block kept (epoch 0, the
   running weights, included);
4. both networks' mean absolute error (degrees) on the held-out windows, in torch; the
   candidate is deployed only if ``running_ae - candidate_ae >= learn.margin_deg`` and it was
   never rolled back: a bundle copied from the running one with the new ``model.onnx``
   (parity with torch checked), ``network.npz``, ``model.int8.onnx`` if the running bundle has
   one, and a ``training.learned`` record in pipeline.json; then ``deploy_bundle`` and SIGHUP
   to the daemon's pid of ``KEEP_DIR/daemon.json``.

Every step is logged, and ``trained``, ``rejected`` and ``deployed`` are appended to the
decisions log. SIGTERM ends the learner between steps (and between training batches).
"""

import copy
import json
import logging
import os
import shutil
import signal
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from edge.bundle import (
    MANIFEST,
    MODEL,
    MODEL_INT8,
    NETWORK,
    PIPELINE,
    load_bundle,
    write_manifest,
)
from edge.bundle.deploy import BUNDLES, CURRENT, check_device_dir, deploy_bundle
from edge.config import load_config
from edge.errors import UserError
from edge.learning import decisions
from edge.learning.keep import DAEMON_FILE, features_identity, labels_at, read_segments, sequences
from edge.model import Model, int8_difference
from export.bundle_writer import (
    INT8_SCHEME,
    PARITY_TOLERANCE_DEG,
    export_onnx,
    load_network,
    package_versions,
    parity,
    quantize_int8,
    save_network,
)

log = logging.getLogger("trr-edge.learn")

BATCH = 64
VALIDATION_SHARE = 0.2
#: Fewer held-out or training sequences than these: the round is rejected as too little data.
MIN_HELD_OUT = 20
MIN_TRAIN = 40
NO_WEIGHTS = ("bundle {path} has no network weights to learn from: re-write it with "
              "trr-export bundle --run RUN --out DIR (this version)")


class Stopped(Exception):
    """SIGTERM arrived: the learner ends between steps."""


def mean_ae(module, x, y):
    """Mean absolute error (degrees) of a degrees-output module on ``x`` against ``y``."""
    module.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(x), 512):
            out.append(module(torch.from_numpy(x[i:i + 512])).numpy())
    return float(np.mean(np.abs(np.concatenate(out) - y)))


def fine_tune(module, x_tr, y_tr, x_val, y_val, epochs, lr, seed=0, stop=None, say=None):
    """A copy of ``module`` trained on ``(x_tr, y_tr)`` (degrees) for at most ``epochs``;
    the epoch best on the validation block is kept (epoch 0: ``module`` itself).

    Returns ``(candidate, info)`` with ``epochs_run``, ``best_epoch``, ``val_ae`` per epoch."""
    say = say or (lambda _m: None)
    cand = copy.deepcopy(module)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    std, mean = cand.y_std, cand.y_mean
    xt = torch.from_numpy(x_tr)
    yt = (torch.from_numpy(y_tr) - mean) / std  # the network's own (standardised) units
    opt = torch.optim.Adam(cand.net.parameters(), lr=lr)
    best = mean_ae(cand, x_val, y_val)
    history = [best]
    best_state, best_epoch, run = copy.deepcopy(cand.state_dict()), 0, 0
    for epoch in range(1, epochs + 1):
        cand.train()
        order = torch.randperm(len(xt), generator=gen)
        for i in range(0, len(order), BATCH):
            if stop is not None and stop():
                raise Stopped
            idx = order[i:i + BATCH]
            opt.zero_grad()
            loss = torch.mean((cand.net(xt[idx]) - yt[idx]) ** 2)
            loss.backward()
            opt.step()
        run = epoch
        ae = mean_ae(cand, x_val, y_val)
        history.append(ae)
        say(f"epoch {epoch}/{epochs}: validation AE {ae:.3f} deg (best {min(history):.3f})")
        if ae < best:
            best, best_epoch, best_state = ae, epoch, copy.deepcopy(cand.state_dict())
    cand.load_state_dict(best_state)
    return cand.eval(), {"epochs_run": run, "best_epoch": best_epoch,
                         "val_ae_deg": [round(v, 4) for v in history]}


def same_features(bundle, device_dir=None):
    """The ``features_sha256`` values whose kept windows this bundle's network reads: its own
    and its learned ancestors' (a candidate changes the network only), and, with
    ``device_dir``, those of the learned bundles deployed there that list one of them (a
    candidate rolled back to this bundle ran on the same features)."""
    learned = bundle.pipeline.get("training", {}).get("learned") or {}
    ids = {features_identity(bundle), *learned.get("same_features", [])}
    if device_dir is None:
        return ids
    for pipeline in sorted(Path(device_dir, BUNDLES).glob(f"*/{PIPELINE}")):
        try:
            info = json.loads(pipeline.read_text())
            theirs = set(info["training"]["learned"]["same_features"])
            sha = json.loads((pipeline.parent / MANIFEST).read_text())["files"][PIPELINE][
                "sha256"]
        except (OSError, ValueError, KeyError, TypeError):
            continue  # not a learned bundle (or not readable): its windows are not counted
        if theirs & ids:
            ids.add(sha)
    return ids


def daemon_pid(keep_dir):
    """The running daemon's pid from ``KEEP_DIR/daemon.json``, or None (absent, unreadable or
    not alive)."""
    try:
        pid = int(json.loads((Path(keep_dir) / DAEMON_FILE).read_text())["pid"])
        os.kill(pid, 0)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return pid


class Learner:
    """The learner of one daemon config (see the module's docstring)."""

    def __init__(self, config_path, every=None, device_dir=None, stop=None, tune=None):
        self.cfg = load_config(config_path)
        self.config_path = config_path
        link = self.cfg.bundle
        if not link:
            raise UserError(f"{config_path} sets no 'bundle:'; the learner needs the deploy "
                            f"directory's '{CURRENT}' link there (e.g. "
                            "/var/lib/trr-edge/current)")
        if not os.path.islink(link):
            raise UserError(f"bundle: {link} in {config_path} is not a '{CURRENT}' link of a "
                            "deploy directory; deploy the bundle with 'trr-edge deploy --bundle "
                            f"{link} --to DIR' and set bundle: DIR/{CURRENT}")
        self.link = Path(link)
        self.device_dir = check_device_dir(device_dir if device_dir else self.link.parent)
        self.learn = self.cfg.learn
        self.every = float(every if every is not None else self.learn.every_labelled_s)
        self.keep_dir = Path(self.learn.keep_dir)
        self.stop = stop or (lambda: False)
        self.poll_s = min(30.0, max(0.2, self.every / 6.0))
        #: builds the candidate, :func:`fine_tune`'s signature (tests give a worse one)
        self.tune = tune or fine_tune

    # -- the kept data --------------------------------------------------------------------
    def _last_until(self):
        """The newest window end a round already used (from the decisions log), or -1."""
        ends = [r.get("until") for r in decisions.read(self.keep_dir)
                if r["event"] in ("trained", "rejected") and isinstance(r.get("until"), int)]
        return max(ends, default=-1)

    def _rolled_back(self):
        """The sha256 of every model.onnx the daemon rolled back (named by its sha256, or by
        its bundle under the device directory)."""
        shas = set()
        for r in decisions.read(self.keep_dir):
            if r["event"] != "rolled_back":
                continue
            if isinstance(r.get("model_sha256"), str):
                shas.add(r["model_sha256"])
            # the daemon names the rolled-back bundle ``candidate`` (its directory) and the one
            # it went back to ``restored``: only the first is refused
            if isinstance(r.get("candidate"), str):
                manifest = self.device_dir / BUNDLES / Path(r["candidate"]).name / MANIFEST
                try:
                    shas.add(json.loads(manifest.read_text())["files"][MODEL]["sha256"])
                except (OSError, ValueError, KeyError, TypeError):
                    pass  # a bundle no longer there cannot be deployed again either
        return shas

    def running(self):
        bundle = load_bundle(self.link)
        if bundle.network_path is None:
            raise UserError(NO_WEIGHTS.format(path=os.path.realpath(self.link)))
        return bundle

    def data(self, bundle):
        """``(X, Y, ends, n_new)`` of the kept segments of this bundle's features."""
        if not self.keep_dir.is_dir():
            return None, f"keep directory {self.keep_dir} does not exist yet (the daemon " \
                "makes it when it runs with labels)"
        segs = read_segments(self.keep_dir)  # a bad segment is named in the log and skipped
        if not segs:
            return None, f"no kept segments in {self.keep_dir} yet"
        ids = same_features(bundle, self.device_dir)
        mine = [s for s in segs if s.meta.get("features_sha256") in ids]
        if len(mine) < len(segs):
            log.info("%d of %d kept segment(s) were made with other features; not used",
                     len(segs) - len(mine), len(segs))
        if not mine:
            return None, f"none of the {len(segs)} kept segment(s) in {self.keep_dir} has " \
                "this bundle's features"
        spec = bundle.spec
        gap = self.cfg.labels.max_gap_ms
        targets = [labels_at(s, spec.fs, max_gap_ms=gap) for s in mine]
        x, y, ends = sequences(mine, spec.seq_len, spec.hop, targets)
        until = self._last_until()
        n_new = int(np.sum(ends > until))
        return (x, y, ends, n_new, window_step(mine, spec.hop)), None

    # -- a round --------------------------------------------------------------------------
    def check(self, what):
        if self.stop():
            raise Stopped
        log.info("%s", what)

    def round(self):
        """One look at the kept data and, when there is enough new, one round. Returns the
        decision record (or None: waiting)."""
        bundle = self.running()
        spec = bundle.spec
        got, why = self.data(bundle)
        if got is None:
            log.info("waiting: %s", why)
            return None
        x, y, ends, n_new, step = got  # a sequence per kept window: every `step` samples
        new_s = n_new * step / spec.fs
        if new_s < self.every:
            log.info("waiting: %.0f s of new labelled signal kept, a round needs %.0f s "
                     "(learn.every_labelled_s)", new_s, self.every)
            return None
        until = int(ends.max())
        order = np.argsort(ends, kind="stable")
        x, y, ends = x[order], y[order], ends[order]
        n_hold = int(round(self.learn.holdout_s * spec.fs / step))
        hold = np.zeros(len(ends), bool)
        hold[max(0, len(ends) - n_hold):] = True
        # no training sequence shares a window with a held-out one
        first = ends[hold].min() if hold.any() else until + 1
        train = ~hold & (ends <= first - spec.seq_len * spec.hop)
        n_tr = int(train.sum())
        base = {"until": until, "bundle": os.path.realpath(self.link),
                "model_sha256": bundle.manifest["files"][MODEL]["sha256"]}
        if hold.sum() < MIN_HELD_OUT or n_tr < MIN_TRAIN:
            why = (f"too little data: {n_tr} training and {int(hold.sum())} held-out sequences "
                   f"(at least {MIN_TRAIN} and {MIN_HELD_OUT})")
            log.info("rejected: %s", why)
            return decisions.append(self.keep_dir, "rejected", why=why, **base)
        xt, yt = x[train], y[train]
        n_val = max(1, int(round(VALIDATION_SHARE * n_tr)))
        running = load_network(bundle.network_path)[0]
        torch.set_num_threads(1)
        secs = (n_tr - n_val) * step / spec.fs
        self.check(f"training on {n_tr - n_val} sequences ({secs:.0f} s), validating on "
                   f"{n_val}, holding out {int(hold.sum())}; at most "
                   f"{self.learn.epochs} epoch(s) at lr {self.learn.lr:g}")
        t0 = time.monotonic()
        cand, info = self.tune(running, xt[:-n_val], yt[:-n_val], xt[-n_val:], yt[-n_val:],
                               self.learn.epochs, self.learn.lr, stop=self.stop, say=log.info)
        seconds = round(time.monotonic() - t0, 2)
        decisions.append(self.keep_dir, "trained", windows=n_tr - n_val, validation=n_val,
                         seconds=seconds, epochs=info["epochs_run"],
                         best_epoch=info["best_epoch"], **base)
        running_ae = mean_ae(running, x[hold], y[hold])
        cand_ae = mean_ae(cand, x[hold], y[hold])
        aes = {"running_ae": round(running_ae, 4), "candidate_ae": round(cand_ae, 4)}
        self.check(f"held-out AE: running {running_ae:.3f} deg, candidate {cand_ae:.3f} deg "
                   f"(margin {self.learn.margin_deg:g})")
        if running_ae - cand_ae < self.learn.margin_deg or running_ae - cand_ae <= 0.0:
            why = (f"not better by the margin: candidate {cand_ae:.3f} deg vs running "
                   f"{running_ae:.3f} deg on {int(hold.sum())} held-out sequences, needs "
                   f"{self.learn.margin_deg:g} deg less")
            log.info("rejected: %s", why)
            return decisions.append(self.keep_dir, "rejected", why=why, **aes, **base)
        record = {"rounds": int((bundle.pipeline.get("training", {}).get("learned") or {})
                                .get("rounds", 0)) + 1,
                  "windows": n_tr - n_val, "held_out": int(hold.sum()),
                  "running_ae_deg": aes["running_ae"], "candidate_ae_deg": aes["candidate_ae"],
                  "epochs": info["epochs_run"], "best_epoch": info["best_epoch"],
                  "parent_model_sha256": base["model_sha256"],
                  "same_features": sorted(same_features(bundle)),
                  "t": round(time.time(), 3)}
        tmp = Path(tempfile.mkdtemp(prefix=".candidate-", dir=self.keep_dir))
        try:
            self.check("writing the candidate bundle")
            sha = write_candidate(bundle, cand, tmp, record, x[hold])
            if sha in self._rolled_back():
                why = "this model was rolled back before; not deployed again"
                log.info("rejected: %s", why)
                return decisions.append(self.keep_dir, "rejected", why=why, **aes, **base)
            if os.path.realpath(self.link) != os.path.realpath(bundle.path):
                # the daemon rolled back (or a person deployed) while this round trained: the
                # candidate's parent and its comparison are not the running model's any more
                why = (f"{self.link} changed during the round (now "
                       f"{os.path.realpath(self.link)}); the next round starts from it")
                log.info("skipped: %s", why)
                return decisions.append(self.keep_dir, "skipped", why=why, **aes, **base)
            self.check("deploying the candidate")
            name = f"learned-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-r{record['rounds']}"
            done = deploy_bundle(tmp, self.device_dir, name=name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        log.info("deployed %s; %s -> %s", done.bundle_dir, done.current, done.target)
        prune_learned(self.device_dir, keep=(done.target, done.previous))
        pid = daemon_pid(self.keep_dir)
        if pid is None:
            log.info("no running daemon in %s: the daemon loads %s at its next start",
                     self.keep_dir / DAEMON_FILE, done.bundle_dir.name)
        else:
            os.kill(pid, signal.SIGHUP)
            log.info("sent SIGHUP to the daemon (pid %d) to load it", pid)
        return decisions.append(self.keep_dir, "deployed", bundle=done.bundle_dir.name,
                                candidate=sha, parent=base["model_sha256"], signalled=pid,
                                **aes, until=until)

    def run(self, once=False):
        while True:
            rec = self.round()
            if self.stop():
                raise Stopped
            if once:
                return rec
            wait = self.poll_s if rec is None else max(self.poll_s, 1.0)
            end = time.monotonic() + wait
            while time.monotonic() < end:
                if self.stop():
                    raise Stopped
                time.sleep(min(0.2, wait))


def write_candidate(bundle, module, out, learned, x_check):
    """Write the candidate bundle into the empty directory ``out``: the running bundle's files
    with a new model.onnx (parity with ``module`` checked on ``x_check``), network.npz, int8
    copy when the running bundle has one, and ``training.learned`` in pipeline.json. Returns
    the new model's sha256."""
    root = Path(os.path.realpath(bundle.path))
    for name in bundle.manifest["files"]:
        if name not in (MODEL, MODEL_INT8, NETWORK, PIPELINE):
            shutil.copy2(root / name, out / name)
    pipeline = copy.deepcopy(bundle.pipeline)
    pipeline.setdefault("training", {})["learned"] = learned
    (out / PIPELINE).write_text(json.dumps(pipeline, indent=1) + "\n")
    spec = bundle.spec
    n_features = x_check.shape[2]
    export_onnx(module, spec.seq_len, n_features, out / MODEL)
    save_network(module, load_network(bundle.network_path)[1]["arch"], out / NETWORK)
    write_manifest(out, package_versions())
    sample = x_check[: min(len(x_check), 1024)]
    diff = parity(Model(load_bundle(out)), module, sample)
    if not diff <= PARITY_TOLERANCE_DEG:
        raise UserError(f"the candidate's ONNX model and its network disagree by {diff:.3g} "
                        f"deg (tolerance {PARITY_TOLERANCE_DEG}); not deployed")
    extra = {k: v for k, v in bundle.manifest.items()
             if k not in ("files", "schema_version", "versions", "int8")}
    extra["parity"] = {"max_abs_diff_deg": diff, "n_sequences": len(sample),
                       "tolerance_deg": PARITY_TOLERANCE_DEG}
    if bundle.int8_path is not None:
        quantize_int8(out / MODEL, out / MODEL_INT8,
                      bundle.manifest.get("int8", {}).get("scheme") or INT8_SCHEME)
        write_manifest(out, package_versions())
        here = int8_difference(load_bundle(out), sample)
        extra["int8"] = {"file": MODEL_INT8,
                         "scheme": bundle.manifest.get("int8", {}).get("scheme") or INT8_SCHEME,
                         "n_sequences": len(sample),
                         "max_abs_diff_deg": here["max_abs_diff_deg"],
                         "mean_abs_diff_deg": here["mean_abs_diff_deg"], "platforms": [here]}
    manifest = write_manifest(out, package_versions(), extra)
    load_bundle(out)
    return manifest["files"][MODEL]["sha256"]


def window_step(segments, default):
    """Samples between the kept windows (the daemon's prediction step: ``fs / rate_hz``),
    the most common spacing inside the segments; ``default`` when there is none."""
    d = np.concatenate([np.diff(s.end) for s in segments if s.n_windows > 1] or [np.zeros(0)])
    d = d[d > 0]
    if not len(d):
        return int(default)
    values, counts = np.unique(d, return_counts=True)
    return int(values[np.argmax(counts)])


#: Learned bundles kept in the device directory (the newest; ``current`` and the one before
#: it are never removed: the daemon's rollback goes back to that one).
KEEP_LEARNED = 5


def prune_learned(device_dir, keep=(), n=KEEP_LEARNED):
    """Remove all but the newest ``n`` learned bundles (``learned-*``) of ``device_dir``,
    never one named in ``keep`` (link targets ``bundles/NAME``)."""
    base = Path(device_dir) / BUNDLES
    spared = {Path(k).name for k in keep if k}
    found = sorted((p for p in base.glob("learned-*") if p.is_dir()),
                   key=lambda p: p.stat().st_mtime)
    for p in found[:-n] if n else found:
        if p.name not in spared:
            shutil.rmtree(p, ignore_errors=True)
            log.info("removed the old learned bundle %s (the newest %d are kept)", p.name, n)


def learn(config_path, once=False, every=None, device_dir=None):
    """``trr-edge learn``: rounds until SIGTERM (or one with ``once``). Returns 0."""
    stopping = []

    def on_term(signum, _frame):
        stopping.append(signum)
        log.info("SIGTERM: stopping after this step")

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        learner = Learner(config_path, every=every, device_dir=device_dir,
                          stop=lambda: bool(stopping))
        log.info("learning from %s for %s (a round every %.0f s of new labelled signal, "
                 "hold-out %.0f s, margin %g deg)", learner.keep_dir, learner.link,
                 learner.every, learner.learn.holdout_s, learner.learn.margin_deg)
        learner.run(once=once)
    except Stopped:
        log.info("stopped")
    except OSError as exc:  # the keep or device directory cannot be written: one line
        raise UserError(f"trr-edge learn: {exc.strerror or exc}"
                        + (f": {exc.filename}" if exc.filename else "")
                        + "; make the keep and device directories writable for the "
                        "learner's user") from exc
    finally:
        signal.signal(signal.SIGTERM, old)
    return 0
