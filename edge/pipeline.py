"""The one processing path: chunks in, guarded angles out.

``run``, ``replay``, the benchmarks and the tests all push samples through a
:class:`Pipeline`: streaming features → sequence of the last ``seq_len``
windows → ONNX Runtime → guard → sink, timing each stage.

With an adaptation (:mod:`edge.adapt`: ``adapt_s`` > 0) the features switch to the session's
own geometry at one window; before that window is appended, the cached vectors of the
windows the coming sequences hold are replaced by their recomputation in the new geometry,
so no sequence mixes two geometries and no prediction is lost at the switch. Windows the
artifact gate refuses (``potato_sigma`` > 0) are skipped like NaN windows and counted in
``Monitor.artifact_windows``. With both off, the angles are those of a pipeline without
them, bit for bit.

The guard runs on one clock, the pipeline's ``guard_clock``: the monotonic clock where samples
arrive in real time (the daemon on a paced source: speed limits and the safe pose in wall
time), the sample clock (window end / fs) in an offline replay. :meth:`Pipeline.hold_safe` is
the only way the rest of the program tells the guard that the hand went to its safe pose, so
no caller can hand it a time from another clock. With ``stale_s`` set, a prediction whose
newest sample is older than that when its chunk is pushed (a backlog after the process was
frozen, a catch-up burst) updates the windows and sequences but is neither computed nor sent,
and one whose chunk arrived more than that long ago by the time the model has answered (the
process frozen while it computed) is not sent: both are counted in
``Monitor.stale_predictions``. What no process can rule out is being frozen between that last
look at the clock and the write itself; the one target then sent late is the one the hand was
about to get, a speed-limited step from the last it had.
"""

import logging
import time

import numpy as np

from edge.adapt import Adaptation
from edge.errors import UserError
from edge.features import MIN_LIVE_STEP, SequenceBuffer, StreamingFeatures

log = logging.getLogger(__name__)


def step_for_rate(spec, rate_hz):
    """Samples between predictions for an output rate: a whole number of samples that the
    step rule allows for a live rate (:meth:`~edge.features.spec.FeatureSpec.allows_step`
    with ``minimum`` :data:`~edge.features.spec.MIN_LIVE_STEP`: it divides the hop and is
    at least 10 samples).

    At 500 Hz with a hop of 50: 10 Hz (every 50 samples), 20 Hz (25) or 50 Hz (10).
    """
    step = spec.fs / float(rate_hz)
    if abs(step - round(step)) > 1e-9 or not spec.allows_step(int(round(step)), MIN_LIVE_STEP):
        rates = ", ".join(f"{spec.fs / d:g}" for d in spec.allowed_steps(MIN_LIVE_STEP))
        raise UserError(f"rate {rate_hz:g} Hz is not available: a prediction every "
                        f"{step:g} samples must divide the hop ({spec.hop}); use one of "
                        f"{rates} Hz")
    return int(round(step))


def adapt_options(cfg):
    """The :class:`Pipeline` keyword arguments of a config's ``adapt`` and ``potato`` keys."""
    return {"adapt_s": cfg.adapt.seconds, "adapt_rate": cfg.adapt.rate,
            "adapt_rotation": cfg.adapt.rotation, "potato_sigma": cfg.potato.threshold_sigma}


class Pipeline:
    """Streaming features, model, guard and sink for one bundle.

    Parameters
    ----------
    bundle : edge.bundle.Bundle
    model : edge.model.Model
    step : int
        Samples between predictions (a divisor of the hop).
    guard : edge.guard.Guard or None
    sink : sink or None
    telemetry : edge.sinks.TelemetryWriter or None
    monitor : edge.monitor.Monitor or None
    saturation : float or None
        |sample| at or above this (µV) counts as saturated.
    settle : int
        Samples after a bad one during which windows are skipped.
    on_prediction : callable, optional
        ``on_prediction(t, raw, guarded)`` after each prediction (replay records here).
    on_window : callable, optional
        ``on_window(end, vector, valid, adapted)`` for every window, before its prediction:
        ``end`` on the monotonic sample count (``base`` + the window's end), ``vector`` as
        appended to the sequence buffer (after the adaptation's switch, in the session's
        geometry; the features' own buffer: copy what is kept), ``adapted`` whether it was
        computed in the session's geometry (the label collector keeps them here).
    clock : callable
        High-resolution clock in seconds.
    adapt_s : float
        Seconds of signal before the switch to the session's geometry; 0: no adaptation.
    adapt_rate : float
        Drift following after the switch (geodesic step per window); 0: off.
    adapt_rotation : bool
        Estimate an electrode rotation at the switch.
    potato_sigma : float
        Artifact threshold (standard deviations of the log distance); 0: no gating.
    guard_clock : callable or None
        The guard's one clock (seconds): ``time.monotonic`` for a live source; None: the
        sample clock (the window's end sample / fs), for offline replays.
    adaptation : edge.adapt.Adaptation, optional
        A session's adaptation carried over from another pipeline
        (:meth:`release_session`, the daemon's reload to a bundle with the same features):
        its switched geometry, statistics, drift following and gate go on; ``adapt_s``,
        ``adapt_rate``, ``adapt_rotation`` and ``potato_sigma`` are then its own. Default: a
        new one (the adaptation starts over).
    stale_s : float or None
        A window that ends more than this many seconds before the newest sample of its chunk
        is stale: no prediction is computed or sent from it. None: off (offline replays push
        whole recordings at once).
    """

    def __init__(self, bundle, model, step=None, guard=None, sink=None, telemetry=None,
                 monitor=None, saturation=None, settle=100, on_prediction=None,
                 clock=time.perf_counter, adapt_s=0.0, adapt_rate=0.0, adapt_rotation=False,
                 potato_sigma=0.0, guard_clock=None, stale_s=None, adaptation=None,
                 on_window=None):
        self.bundle, self.model = bundle, model
        self.spec = bundle.spec
        self.step = self.spec.check_step(step)
        if adaptation is None:
            adaptation = Adaptation(self.spec, bundle.state, self.step, adapt_s, adapt_rate,
                                    adapt_rotation, potato_sigma)
        elif adaptation.step != self.step or any(
                getattr(adaptation.spec, k) != getattr(self.spec, k)
                for k in ("fs", "n_channels", "n_bands", "window", "hop", "seq_len")):
            # the caller compares the features themselves (the daemon: pipeline.json's sha256)
            raise ValueError("a carried adaptation needs the same features and step")
        self.adaptation = adaptation
        self.features = StreamingFeatures(self.spec, bundle.state, step=self.step,
                                          invalid="skip", saturation=saturation, settle=settle,
                                          adaptation=self.adaptation)
        self.sequences = SequenceBuffer(self.spec, step=self.step)
        self.guard, self.sink, self.telemetry, self.monitor = guard, sink, telemetry, monitor
        self.on_prediction = on_prediction
        self.on_window = on_window
        self.clock = clock
        self.guard_clock = guard_clock
        self.stale_s = None if stale_s is None else float(stale_s)
        self.stale_samples = None if stale_s is None else float(stale_s) * self.spec.fs
        self.budget_ms = 1000.0 * self.step / self.spec.fs
        self._seq = np.zeros((self.spec.seq_len, self.spec.n_features), dtype=np.float32)
        self.base = 0  # samples before the last reset, so t stays monotonic
        self.n_predictions = 0
        self.last_prediction_time = None
        self.last_angles = None
        if monitor is not None:
            monitor.adapt_status = self.adapt_state  # the summary line says where it is
            monitor.model_kind = getattr(model, "kind", None)  # and which model runs

    def adapt_state(self):
        """``off``, ``adapting (N s left)`` or ``adapted``."""
        return self.adaptation.status()

    def guard_time(self, sample=None):
        """Now on the guard's clock (``sample``: the sample the prediction ends at, for the
        sample clock; default the newest sample)."""
        if self.guard_clock is not None:
            return self.guard_clock()
        return (self.n_samples if sample is None else sample) / self.spec.fs

    def hold_safe(self):
        """Tell the guard the hand was sent to its safe pose now (on the guard's clock)."""
        if self.guard is not None:
            self.guard.enter_safe_pose(self.guard_time())

    def release_session(self):
        """Hand this session's adaptation to the pipeline that replaces this one (the
        ``adaptation`` argument): the stream ends here for it as at a gap (what it collected
        and its geometry stay; :meth:`edge.adapt.Adaptation.stream_reset`). This pipeline is
        not to be pushed to afterwards."""
        self.reset()
        return self.adaptation

    def reset(self):
        """Start over after a gap, stall or reconnect: filters, windows and motion history."""
        self.base += self.features.n_samples
        self.features.reset()
        self.sequences.reset()
        if self.guard is not None:
            self.guard.reset()

    @property
    def n_samples(self):
        return self.base + self.features.n_samples

    def samples_wanted(self):
        """Samples the next prediction (window) still needs: a source may wait for about
        that many instead of polling (:attr:`edge.sources.mindrove.MindroveSource.wanted`)."""
        return self.features.samples_to_next_window()

    def push(self, chunk, arrival=None):
        """Process a chunk ``(n_channels, n)``; returns the number of predictions it made.

        Parameters
        ----------
        chunk : ndarray
        arrival : float, optional
            ``clock()`` time at which the chunk arrived (default: now).
        """
        arrival = self.clock() if arrival is None else arrival
        t0 = self.clock()
        k = self.features.push(chunk)
        feat_ms = 1000.0 * (self.clock() - t0) / max(k, 1)
        made = 0
        switch = self.features.switch_index
        newest = self.features.n_samples  # the chunk's last sample, for the staleness bound
        for i in range(k):
            end = int(self.features.ends[i])
            if i == switch:
                self.sequences.replace(*self.adaptation.switch_vectors)
            valid = bool(self.features.valid[i])
            self.sequences.append(end, self.features.vectors[i], valid)
            if self.on_window is not None:
                self.on_window(self.base + end, self.features.vectors[i], valid,
                               self.adaptation.adapted and (switch is None or i >= switch))
            if not valid:
                if self.monitor is not None:
                    if self.features.artifact[i]:
                        self.monitor.artifact_windows += 1
                    else:
                        self.monitor.skipped_windows += 1
                continue
            if not self.sequences.ready():
                continue
            if self.stale_samples is not None and newest - end > self.stale_samples:
                # computed from signal older than the bound: the windows keep it, the hand not
                if self.monitor is not None:
                    self.monitor.stale_predictions += 1
                continue
            self.sequences.sequence(self._seq)
            t1 = self.clock()
            raw = self.model.predict_one(self._seq)
            t2 = self.clock()
            inf_ms = 1000.0 * (t2 - t1)
            if self.stale_s is not None and t2 - arrival > self.stale_s:
                # frozen while it computed: the answer is as old as its chunk, the hand not
                if self.monitor is not None:
                    self.monitor.stale_predictions += 1
                continue
            t = self.base + end
            guarded = raw if self.guard is None else \
                self.guard.apply(raw, self.guard_time(t))
            if self.sink is not None:
                self.sink.write(t, guarded)
            total_ms = 1000.0 * (self.clock() - arrival)
            self.n_predictions += 1
            made += 1
            self.last_prediction_time = self.clock()
            self.last_angles = guarded
            if self.monitor is not None:
                self.monitor.record(feat_ms, inf_ms, total_ms, self.budget_ms)
            if self.telemetry is not None:
                # from the switch on the rows say so; before it they are as they always were
                self.telemetry.write(t, raw, guarded, feat_ms, inf_ms, total_ms,
                                     adapt=self.adaptation.status())
            if self.on_prediction is not None:
                self.on_prediction(t, raw, guarded)
        return made
