"""Offline prediction with a bundle: batch features and ONNX Runtime; scores and a plot.

:func:`predict_recording` gives the angles of every sequence of a recording (the numbers
``trr-edge replay`` reproduces).  With adaptation (``adapt_s`` > 0) or the artifact gate
(``potato_sigma`` > 0) it runs the device's streaming path itself
(:class:`edge.pipeline.Pipeline` over the recording in chunks, as ``trr-edge replay`` does:
one implementation), so ``predict --adapt S`` and ``replay --adapt S`` give the same angles;
windows the device skips (bad samples, artifacts) then give no prediction.  When the
recording has recorded angles,
:func:`score_prediction` compares them at each prediction's target sample with the metrics of
the evaluation (:func:`export.metrics.metrics`: MAE in degrees, NMSE = MSE over the variance
of the recorded angle, per joint), leaving out the targets without a valid label
(:meth:`edge.recordings.Recording.bad_mask`: ``BAD_*`` spans and NaN angles).
:func:`plot_prediction` draws predicted against recorded angles over time, the bad spans
shaded.
"""

from dataclasses import dataclass

import numpy as np

from edge.bundle import load_bundle
from edge.config import RANGES, AdaptConfig, StreamConfig
from edge.errors import UserError
from edge.features import batch_features, make_sequences
from edge.model import Model
from edge.pipeline import Pipeline
from edge.recordings import BAD_PREFIX, read_recording
from export.metrics import metrics

PLOT_JOINTS = ("Index_PIP", "Middle_PIP", "Thumb_MCP")


def check_step(spec, step):
    """Raise :class:`UserError` unless ``step`` (or None, the hop) divides the hop (the step
    rule, :meth:`~edge.features.spec.FeatureSpec.allows_step`, with no floor: offline any
    divisor works)."""
    if step is not None and not spec.allows_step(step):
        allowed = ", ".join(str(d) for d in spec.allowed_steps())
        raise UserError(f"--step {step}: a step must divide the bundle's hop ({spec.hop} "
                        f"samples); use one of {allowed}")


def _check_option(key, value, flag):
    rng = RANGES[key]
    if not (np.isfinite(value) and rng.contains(value)):
        raise UserError(f"{flag} {value:g}: must be {rng.describe()} (the config key {key}); "
                        "0 turns it off")


def streaming_angles(bundle, rec, step=None, quantized=False, adapt_s=0.0, adapt_rate=0.0,
                     adapt_rotation=False, potato_sigma=0.0, chunk=500):
    """The device path over a whole recording: ``(t, angles)`` of every prediction the
    daemon's :class:`~edge.pipeline.Pipeline` makes (no guard), with the default stream
    options (saturation, settle) of the daemon's config."""
    stream = StreamConfig()
    ts, raws = [], []
    pipe = Pipeline(bundle, Model(bundle, quantized=quantized), step,
                    saturation=stream.saturation_uv, settle=stream.settle_samples,
                    on_prediction=lambda t, raw, _g: (ts.append(t), raws.append(raw.copy())),
                    adapt_s=adapt_s, adapt_rate=adapt_rate, adapt_rotation=adapt_rotation,
                    potato_sigma=potato_sigma)
    emg = np.asarray(rec.emg, dtype=float)
    for i in range(0, emg.shape[1], chunk):
        pipe.push(emg[:, i : i + chunk])
    angles = np.stack(raws) if raws else np.zeros((0, bundle.n_joints), np.float32)
    return np.asarray(ts, dtype=np.int64), angles


def predict_angles(bundle, rec, step=None, quantized=False, adapt_s=0.0, potato_sigma=0.0,
                   adapt_rate=None, adapt_rotation=None):
    """Angles of every sequence of a loaded :class:`~edge.recordings.Recording`.

    Parameters
    ----------
    adapt_s : float
        Seconds of the recording the device adapts on (``trr-edge replay --adapt``); 0: the
        batch path, the bundle's state throughout.
    potato_sigma : float
        Artifact threshold of the device's gate; 0: off.
    adapt_rate, adapt_rotation
        The device's ``adapt.rate`` and ``adapt.rotation`` (used when ``adapt_s`` > 0); None:
        the device's defaults (``edge.config.AdaptConfig``), as ``trr-edge replay`` uses them.

    Returns ``(t, angles)`` as :func:`predict_recording`.
    """
    defaults = AdaptConfig()
    adapt_rate = defaults.rate if adapt_rate is None else adapt_rate
    adapt_rotation = defaults.rotation if adapt_rotation is None else adapt_rotation
    spec = bundle.spec
    check_step(spec, step)
    _check_option("adapt.seconds", adapt_s, "--adapt")
    _check_option("potato.threshold_sigma", potato_sigma, "--potato")
    _check_option("adapt.rate", adapt_rate, "adapt rate")
    if 0 < potato_sigma < 1:
        raise UserError(f"--potato {potato_sigma:g}: a threshold under 1 standard deviation "
                        "refuses most clean windows; use 2.5 to 3, or 0 for no gate")
    bundle.check_source(rec.fs, rec.emg.shape[0])
    if rec.n_times < spec.context:
        raise UserError(f"{rec.name or 'the recording'} is {rec.n_times / rec.fs:.2f} s long "
                        f"({rec.n_times} samples); a prediction needs at least "
                        f"{spec.context / spec.fs:.2f} s ({spec.context} samples, one sequence "
                        "of windows): use a longer recording")
    if adapt_s > 0 or potato_sigma > 0:
        return streaming_angles(bundle, rec, step, quantized, adapt_s, adapt_rate,
                                adapt_rotation, potato_sigma)
    ends, feats = batch_features(spec, bundle.state, rec.emg, step=step)
    t, seqs = make_sequences(spec, ends, feats, step=step)
    angles = Model(bundle, quantized=quantized).predict_batched(seqs.astype(np.float32))
    return t, angles


def predict_recording(bundle_path, recording_path, step=None, quantized=False):
    """Angles of every sequence of a recording.

    Raises
    ------
    UserError
        A step that does not divide the hop, a recording shorter than one sequence, or any
        problem of the bundle or the recording.

    Returns
    -------
    t : ndarray of int, shape (n,)
        Sample index of the last sample of each prediction's newest window.
    angles : ndarray, shape (n, n_joints), degrees
    """
    bundle = load_bundle(bundle_path)
    check_step(bundle.spec, step)
    rec = read_recording(recording_path)
    return predict_angles(bundle, rec, step, quantized)


@dataclass
class Score:
    """Errors of predictions against a recording's angles, over the valid targets."""

    joint_names: tuple
    mae: np.ndarray  # (n_joints,), degrees
    nmse: np.ndarray  # (n_joints,)
    n_scored: int
    n_left_out: int  # predictions whose target has no valid label

    @property
    def mean_mae(self):
        return float(self.mae.mean())

    @property
    def mean_nmse(self):
        return float(self.nmse.mean())

    def summary(self):
        left = (f"; {self.n_left_out} in {BAD_PREFIX}* spans or on NaN angles left out"
                if self.n_left_out else "")
        return (f"MAE {self.mean_mae:.2f} deg  NMSE {self.mean_nmse:.3f}  over "
                f"{self.n_scored} predictions{left}")

    def table(self):
        """Per joint, in joint order: lines of a small fixed-width table."""
        width = max(len("joint"), *(len(n) for n in self.joint_names))
        lines = [f"{'joint':{width}s}  MAE (deg)   NMSE"]
        lines += [f"{n:{width}s}  {m:9.2f}  {e:6.3f}"
                  for n, m, e in zip(self.joint_names, self.mae, self.nmse, strict=True)]
        return lines


def check_joints(joint_names, rec):
    """Raise :class:`UserError` unless the recording's angles are in the bundle's joints."""
    if tuple(rec.joint_names) != tuple(joint_names):
        raise UserError(f"{rec.name}: its angles are {', '.join(rec.joint_names)}, the "
                        f"bundle predicts {', '.join(joint_names)}; score it with a bundle "
                        "trained on the same joints")


def score_prediction(rec, t, angles, joint_names):
    """MAE and NMSE of ``angles`` at targets ``t`` against the recording's angles.

    Returns
    -------
    Score or None
        None when no target has a valid label (every one in a ``BAD_*`` span or on a NaN
        angle, e.g. a recording without labels): there is nothing to compare.
    """
    check_joints(joint_names, rec)
    ok = ~rec.bad_mask()[t]
    if not ok.any():
        return None
    m = metrics(np.asarray(angles, float)[ok], rec.angles[:, t[ok]].T)
    return Score(tuple(joint_names), m["mae"], m["nmse"], int(ok.sum()), int((~ok).sum()))


def parse_joints(text, joint_names):
    """Joint names of ``--joints a,b,c``; a :class:`UserError` lists the valid ones."""
    chosen = [j.strip() for j in text.split(",") if j.strip()]
    unknown = [j for j in chosen if j not in joint_names]
    if unknown or not chosen:
        what = f"unknown joint(s) {', '.join(unknown)}" if unknown else "no joint named"
        raise UserError(f"--joints {text!r}: {what}; choose from {', '.join(joint_names)} "
                        "(comma-separated)")
    return chosen


def _bad_spans(mask):
    """``(start, stop)`` sample ranges of the True runs of a mask."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2], strict=True))


def prediction_figure(rec, t, angles, joint_names, joints=PLOT_JOINTS):
    """The matplotlib figure of :func:`plot_prediction` (Agg; the caller closes it)."""
    import matplotlib  # heavy: only a plot needs matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # heavy: after the backend is chosen

    idx = [list(joint_names).index(j) for j in joints]
    seconds = np.arange(rec.n_times) / rec.fs
    bad = rec.bad_mask()
    # the recorded values in bad spans are no labels (often garbage): not drawn, so that
    # they neither mislead nor set the scale
    recorded = np.where(bad, np.nan, rec.angles)
    fig, axes = plt.subplots(len(idx), 1, figsize=(11, 1.2 + 2.0 * len(idx)), sharex=True,
                             squeeze=False)
    for ax, j, name in zip(axes[:, 0], idx, joints, strict=True):
        for k, (a, b) in enumerate(_bad_spans(bad)):
            ax.axvspan(a / rec.fs, b / rec.fs, color="0.85", lw=0,
                       label="no valid label (BAD_*)" if k == 0 else None)
        ax.plot(seconds, recorded[j], color="k", lw=0.8, label="recorded")
        ax.plot(t / rec.fs, angles[:, j], color="tab:red", lw=1.0, label="predicted")
        ax.set_ylabel(f"{name} (deg)")
    axes[0, 0].set_title(f"{rec.name}: predicted and recorded joint angles", loc="left",
                         fontsize=10)
    axes[0, 0].legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=3, fontsize=8,
                      frameon=False)
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def plot_prediction(path, rec, t, angles, joint_names, joints=PLOT_JOINTS):
    """Predicted against recorded angles over time, one panel per joint; PNG at ``path``.

    The samples without a valid label (:meth:`~edge.recordings.Recording.bad_mask`) are
    shaded and their recorded values left out.  matplotlib draws off screen (Agg).
    """
    import matplotlib.pyplot as plt  # heavy: only a plot needs matplotlib

    fig = prediction_figure(rec, t, angles, joint_names, joints)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=100)
    except OSError as exc:
        raise UserError(f"cannot write {path}: {exc.strerror or exc}; choose another --plot"
                        ) from exc
    finally:
        plt.close(fig)
    return path
