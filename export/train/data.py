"""What a training used of its recordings: the labelled minutes, and the recordings' record
for resuming.

Contract
--------
:func:`labelled_data` counts, for one recording (or the part of it that is trained on), the
minutes recorded and the minutes with a valid label (outside ``BAD_*`` spans, no NaN angle:
:meth:`edge.recordings.Recording.bad_mask`); :meth:`LabelledData.line` is the line
``trr-export train`` prints for it, :func:`total_line` the total, and
:func:`too_little_labelled` the warning below :data:`MIN_LABELLED_MINUTES` (None above).
:func:`fingerprint` is what a run records of each recording (file name, samples, a sha256 of
the samples trained on) and :func:`check_same_data` refuses to resume a run on other data.
Pure numpy; no torch.
"""

import hashlib
from dataclasses import dataclass

import numpy as np

from edge.errors import UserError

#: Labelled minutes below which ``train`` warns.  Two minutes give 1 200 labelled sequences at
#: the 0.1 s hop, so the 10 % validation block that decides early stopping spans 12 s of
#: motion, and the hand has time to go through each joint's range (the joint limits a bundle
#: stores come from the training angles); ``record`` synchronises labels from 2 minutes on.
MIN_LABELLED_MINUTES = 2.0


@dataclass(frozen=True)
class LabelledData:
    """The samples of one recording that were trained on, and how many of them had no valid
    label."""

    name: str
    fs: float
    n_samples: int
    n_left_out: int

    @property
    def minutes_recorded(self):
        return self.n_samples / self.fs / 60

    @property
    def minutes_used(self):
        return (self.n_samples - self.n_left_out) / self.fs / 60

    @property
    def minutes_left_out(self):
        return self.n_left_out / self.fs / 60

    def line(self):
        """E.g. ``Subject_01.fif: 2.0 min recorded, 0.2 min with valid labels used (1.8 min
        without valid labels left out)``."""
        left = (f" ({self.minutes_left_out:.1f} min without valid labels left out)"
                if self.n_left_out else "")
        return (f"{self.name}: {self.minutes_recorded:.1f} min recorded, "
                f"{self.minutes_used:.1f} min with valid labels used{left}")

    def to_dict(self):
        return {"file": self.name, "minutes_recorded": round(self.minutes_recorded, 4),
                "minutes_labelled": round(self.minutes_used, 4)}


def labelled_data(name, bad, fs):
    """:class:`LabelledData` of a recording named ``name`` whose samples without a valid label
    are ``bad`` (boolean mask over the samples trained on) at ``fs`` Hz."""
    bad = np.asarray(bad, bool)
    return LabelledData(str(name), float(fs), int(bad.size), int(bad.sum()))


def total_minutes(items):
    """Labelled minutes used over ``items`` (:class:`LabelledData`)."""
    return sum(d.minutes_used for d in items)


def total_line(items):
    """The total over ``items``: ``total: 2.0 min recorded in 1 recording(s), 0.2 min with
    valid labels used``."""
    recorded = sum(d.minutes_recorded for d in items)
    return (f"total: {recorded:.1f} min recorded in {len(items)} recording(s), "
            f"{total_minutes(items):.1f} min with valid labels used")


def too_little_labelled(items, minimum=MIN_LABELLED_MINUTES):
    """The warning when ``items`` hold fewer than ``minimum`` labelled minutes, else None."""
    used = total_minutes(items)
    if used >= minimum:
        return None
    return (f"only {used:.1f} min with valid labels (at least {minimum:g} min are needed for "
            "a model that holds up): record longer, keep the hand in the camera's view and "
            "light it well, so that fewer spans are annotated BAD_no_hand")


def fingerprint(name, emg, angles, bad):
    """What a run records of a recording it trained on: file name, samples and a sha256 of
    the EMG, angles and mask trained on."""
    digest = hashlib.sha256()
    for a in (emg, angles, bad):
        a = np.ascontiguousarray(a)
        digest.update(f"{a.dtype.str}{a.shape}".encode())
        digest.update(a.tobytes())
    return {"file": str(name), "samples": int(np.shape(emg)[1]), "sha256": digest.hexdigest()}


def check_same_data(recorded, current, run_dir, data_dir):
    """Raise :class:`UserError` unless ``current`` (:func:`fingerprint` of each recording read
    now) is what the run at ``run_dir`` recorded; ``data_dir`` is where they were read."""
    fix = ("resume with the run's own recordings (--data) or train a new run with --out")
    names = [r["file"] for r in recorded]
    if [c["file"] for c in current] != names:
        raise UserError(f"--resume {run_dir}: the run was trained on {', '.join(names)}, "
                        f"{data_dir} gives {', '.join(c['file'] for c in current)}: {fix}")
    for rec, cur in zip(recorded, current, strict=True):
        if rec["samples"] != cur["samples"]:
            raise UserError(f"--resume {run_dir}: {cur['file']} in {data_dir} has "
                            f"{cur['samples']} samples, the run trained on {rec['samples']}: "
                            f"{fix}")
        if rec["sha256"] != cur["sha256"]:
            raise UserError(f"--resume {run_dir}: {cur['file']} in {data_dir} has changed "
                            f"since the run was trained on it (other samples or labels): {fix}")
