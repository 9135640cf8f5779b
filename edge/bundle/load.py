"""The verified bundle: :func:`load_bundle` and :class:`Bundle`.

:func:`load_bundle` (``trr-edge check``, ``run`` and ``replay`` alike) accepts a bundle only
if both its bytes (the manifest and every file it lists) and its meaning (pipeline.json and
the models' structure) are sound; :class:`Bundle` is what the device then uses: the feature
spec and fitted state, the joints, the model files and the int8 deltas.
"""

import math
from dataclasses import dataclass, field
from pathlib import Path

from edge.bundle.files import parse_json
from edge.bundle.manifest import _verify, int8_deltas
from edge.bundle.onnx_wire import _model_infos
from edge.bundle.schema import MANIFEST, MODEL, MODEL_INT8, NETWORK, PIPELINE, BundleError
from edge.bundle.spec import Joints, validate_pipeline
from edge.features import FeatureSpec, FeatureState


@dataclass
class Bundle:
    """A verified bundle, ready for the device."""

    path: Path
    spec: FeatureSpec
    state: FeatureState
    joints: Joints
    model_path: Path
    pipeline: dict
    manifest: dict
    int8_path: Path = field(default=None)
    #: The int8 model's differences from the float one, per platform (:func:`int8_deltas`).
    int8_deltas: tuple = ()
    #: ``network.npz`` when the manifest lists it (the learner's weights), else None.
    network_path: Path = field(default=None)

    @property
    def n_joints(self):
        return len(self.joints.names)

    def int8_delta(self, machine):
        """The recorded :class:`Int8Delta` of ``machine`` (``platform.machine()``), or None."""
        for d in self.int8_deltas:
            if d.machine == machine:
                return d
        return None

    def model_file(self, quantized=False):
        if quantized:
            if self.int8_path is None:
                raise BundleError(
                    f"bundle {self.path} has no quantised model; rebuild it with "
                    "'trr-export bundle --run RUN --int8' or run the float model"
                )
            return self.int8_path
        return self.model_path

    def check_source(self, fs, n_channels):
        """Refuse a source whose sampling rate or channel count differs from the training data."""
        if int(n_channels) != self.spec.n_channels:
            raise BundleError(
                f"bundle {self.path} expects {self.spec.n_channels} EMG channels, the source "
                f"gives {n_channels}; use the armband and channel set the model was trained on"
            )
        if not math.isclose(float(fs), self.spec.fs, rel_tol=1e-6):
            raise BundleError(
                f"bundle {self.path} expects {self.spec.fs:g} Hz, the source gives {fs:g} Hz; "
                "set the source's sampling rate or retrain at this rate"
            )

    @property
    def population(self):
        """The people a population model was trained on (``training.population.people``), or
        None for a personal model."""
        pop = self.pipeline.get("training", {}).get("population")
        return None if pop is None else list(pop["people"])

    def summary(self):
        tr = self.pipeline.get("training", {})
        who = (f"a population of {len(self.population)} people "
               f"({', '.join(self.population)})" if self.population else
               ', '.join(tr.get('subjects', [])) or '?')
        q = " + int8" if self.int8_path else ""
        if self.int8_path and self.int8_deltas:
            q += f" ({'; '.join(d.describe() for d in self.int8_deltas)})"
        return (
            f"bundle {self.path}: schema {self.pipeline['schema_version']}, model "
            f"{self.pipeline.get('model', {}).get('kind', '?')}{q}, "
            f"{self.spec.n_channels} ch @ {self.spec.fs:g} Hz, "
            f"{self.spec.n_bands} band(s), window {self.spec.window}, hop {self.spec.hop}, "
            f"{self.spec.seq_len} windows -> {self.n_joints} joints; "
            f"trained on {who} "
            f"(val loss {tr.get('best_val_loss', float('nan')):.4f})"
        )



def load_bundle(path):
    """Load and verify a bundle: its bytes (manifest) and its meaning (pipeline, models).

    Raises
    ------
    BundleError
        Missing, linked or outside files, a hash mismatch, an unknown schema version, or a
        pipeline spec or model that the device cannot run (the message names the key).
    """
    path = Path(path)
    root, manifest, blobs = _verify(path)
    where = path / PIPELINE
    pipeline = parse_json(blobs[PIPELINE], "pipeline spec", where)
    models = _model_infos(path, manifest, blobs)
    spec, state, joints = validate_pipeline(pipeline, where, models)
    int8 = root / MODEL_INT8 if MODEL_INT8 in manifest["files"] else None
    deltas = int8_deltas(manifest, path / MANIFEST)
    network = root / NETWORK if NETWORK in manifest["files"] else None
    return Bundle(path=path, spec=spec, state=state, joints=joints, model_path=root / MODEL,
                  pipeline=pipeline, manifest=manifest, int8_path=int8, int8_deltas=deltas,
                  network_path=network)

