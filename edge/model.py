"""The frozen model in ONNX Runtime, set up for a small board.

One intra-op thread, sequential execution, all graph optimisations and no
spinning: a GRU of this size is latency-bound, and spinning threads only heat
the Pi (and starve a real-time process of its core).  ``benchmarks.floor`` times the
alternatives (optimisation levels, two threads with and without spinning, parallel
execution, denormals as zero, a fixed batch of one, the int8 model): on the x86 it was
first run on, none beat these settings by more than the run-to-run noise but two spinning
threads, which keep a second core busy.

One sequence at a time (the device's case) runs through an I/O binding to buffers
allocated once: the input is copied into memory ONNX Runtime reads in place and the angles
land in a preallocated array, so a prediction allocates nothing but its returned copy.

The int8 model's angles depend on the CPU's integer kernels (ONNX Runtime picks them by
instruction set), so its difference from the float model is a property of a platform:
:func:`runtime_platform` names the one this process runs on, as the bundle's ``int8``
metadata records it (``docs/bundle.md``).
"""

import platform

import numpy as np

from edge.bundle import INPUT_NAME, OUTPUT_NAME, BundleError


def session_options(threads=1):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    opts.log_severity_level = 3
    return opts


#: CPU features that decide which integer kernels ONNX Runtime runs (x86: VPMADDUBSW on
#: AVX2/AVX-512, VPDPBUSD with VNNI, AMX; Arm: SDOT/UDOT with asimddp, SMMLA with i8mm).
INT8_ISA = ("avx2", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "amx_int8",
            "asimd", "asimddp", "i8mm", "sve", "sve2")


def cpu_isa(cpuinfo="/proc/cpuinfo"):
    """The :data:`INT8_ISA` features listed in ``cpuinfo`` (x86 ``flags``, Arm ``Features``),
    in that order; empty where the file cannot be read."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, sep, value = line.partition(":")
                if sep and key.strip().lower() in ("flags", "features"):
                    have = set(value.split())
                    return [name for name in INT8_ISA if name in have]
    except OSError:
        pass  # no /proc (another OS): the machine name and the versions still say much
    return []


def runtime_platform(cpuinfo="/proc/cpuinfo"):
    """Where an int8 difference is measured: ``{"machine", "onnxruntime", "isa"}``.

    ``machine`` is :func:`platform.machine` (``x86_64``, ``aarch64``), ``onnxruntime`` the
    version of the ONNX Runtime in use, ``isa`` the list of :func:`cpu_isa`.
    """
    import onnxruntime as ort

    return {"machine": platform.machine(), "onnxruntime": ort.__version__,
            "isa": cpu_isa(cpuinfo)}


#: The int8 model runs by default where the bundle records it at most this far from the float
#: model on this platform (max |int8 - float| over every angle, degrees): one position step
#: of a Dynamixel servo (360 / 4096), so no hand can move differently.
INT8_EXACT_DEG = 360.0 / 4096


def choose_int8(bundle, requested=None, here=None):
    """Whether to run the bundle's int8 model, and why (for ``check`` and the daemon's log).

    Parameters
    ----------
    bundle : edge.bundle.Bundle
    requested : bool or None
        The config's ``int8`` (``--int8``: True, ``--float``: False); None (the default):
        int8 where the bundle's recorded difference for this platform (the same machine and
        integer instruction set, :func:`runtime_platform`) is within :data:`INT8_EXACT_DEG`.
    here : dict, optional
        :func:`runtime_platform` (default: this process's).

    Returns
    -------
    use : bool
    reason : str
        E.g. ``"int8 (auto: |int8 - float| max 0.061 deg on aarch64 (asimd asimddp), within
        one servo step)"``.
    """
    if requested is not None:
        return bool(requested), ("int8 (asked for)" if requested else "float (asked for)")
    if bundle.int8_path is None:
        return False, "float (the bundle has no int8 model)"
    here = runtime_platform() if here is None else here
    same = [d for d in bundle.int8_deltas if d.machine == here["machine"]]
    delta = next((d for d in same if tuple(d.isa) == tuple(here["isa"])), None)
    where = f"{here['machine']} ({' '.join(here['isa']) or 'no listed integer features'})"
    if delta is None and same:
        return False, (f"float (auto: the bundle's int8 difference on {here['machine']} was "
                       f"measured with {' '.join(same[0].isa) or 'other CPU features'}, this "
                       f"CPU has {' '.join(here['isa']) or 'none of those'}: other integer "
                       "kernels)")
    if delta is None:
        return False, (f"float (auto: the bundle records no int8 difference on {where}; "
                       "measure it there, docs/bundle.md)")
    if delta.max_abs_diff_deg <= INT8_EXACT_DEG:
        return True, (f"int8 (auto: {delta.describe()}, within one servo step of "
                      f"{INT8_EXACT_DEG:.3f} deg)")
    return False, (f"float (auto: {delta.describe()}, beyond one servo step of "
                   f"{INT8_EXACT_DEG:.3f} deg)")


def int8_difference(bundle, sequences, threads=1):
    """The int8 model's difference from the float model on ``sequences``, on this machine.

    Parameters
    ----------
    bundle : edge.bundle.Bundle
        A bundle with a quantised model.
    sequences : ndarray, shape (n, seq_len, n_features)

    Returns
    -------
    record : dict
        :func:`runtime_platform` and ``n_sequences``, ``mean_abs_diff_deg``,
        ``max_abs_diff_deg`` (mean and max |int8 - float| over every angle), the entry of
        the bundle's ``int8.platforms``.
    """
    f = Model(bundle, threads=threads).predict_batched(sequences)
    q = Model(bundle, quantized=True, threads=threads).predict_batched(sequences)
    diff = np.abs(q.astype(np.float64) - f)
    return {**runtime_platform(), "n_sequences": len(sequences),
            "mean_abs_diff_deg": float(diff.mean()), "max_abs_diff_deg": float(diff.max())}


class Model:
    """An ONNX Runtime session for a bundle's model.

    Parameters
    ----------
    bundle : edge.bundle.Bundle
    quantized : bool
        Use the int8 model of the bundle.
    threads : int
        Intra-op threads (1 on the device).

    Attributes
    ----------
    kind : str
        ``"int8"`` or ``"float"``.
    choice : str
        Why this model runs (:meth:`chosen`'s reason; else the kind).
    """

    def __init__(self, bundle, quantized=False, threads=1):
        import onnxruntime as ort

        self.kind = "int8" if quantized else "float"
        self.choice = self.kind

        path = bundle.model_file(quantized)
        try:
            self.session = ort.InferenceSession(str(path), session_options(threads),
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise BundleError(f"ONNX Runtime cannot load {path}: {exc}") from exc
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if INPUT_NAME not in inputs or OUTPUT_NAME not in outputs:
            raise BundleError(
                f"{path} must have input {INPUT_NAME!r} and output {OUTPUT_NAME!r}, it has "
                f"{sorted(inputs)} -> {sorted(outputs)}"
            )
        shape = inputs[INPUT_NAME].shape
        want = [bundle.spec.seq_len, bundle.spec.n_features]
        if len(shape) != 3 or [s if isinstance(s, int) else None for s in shape[1:]] != want:
            raise BundleError(
                f"{path} takes features of shape {shape}, the pipeline spec makes "
                f"[batch, {want[0]}, {want[1]}]; the bundle is inconsistent, rebuild it"
            )
        out = outputs[OUTPUT_NAME].shape
        if len(out) != 2 or out[1] != bundle.n_joints:
            raise BundleError(f"{path} outputs {out}, the bundle lists {bundle.n_joints} joints")
        self.seq_len, self.n_features = want
        self.n_joints = bundle.n_joints
        self._one = np.zeros((1, *want), dtype=np.float32)
        self._out = np.zeros((1, self.n_joints), dtype=np.float32)
        self._binding = self._bind(ort)

    @classmethod
    def chosen(cls, bundle, requested=None, threads=1):
        """The model :func:`choose_int8` picks for the config's ``int8`` (``requested``), its
        reason in :attr:`choice`."""
        use, reason = choose_int8(bundle, requested)
        model = cls(bundle, quantized=use, threads=threads)
        model.choice = reason
        return model

    def _bind(self, ort):
        """An I/O binding of the one-sequence buffers, or None where this ONNX Runtime has
        none (then :meth:`predict_one` uses ``session.run``)."""
        try:
            binding = self.session.io_binding()
            # the OrtValues wrap the numpy buffers (no copy); they live as long as the model
            self._ort_values = (ort.OrtValue.ortvalue_from_numpy(self._one),
                                ort.OrtValue.ortvalue_from_numpy(self._out))
            binding.bind_ortvalue_input(INPUT_NAME, self._ort_values[0])
            binding.bind_ortvalue_output(OUTPUT_NAME, self._ort_values[1])
            self.session.run_with_iobinding(binding)
        except Exception:  # noqa: BLE001 - any failure: the plain run, as before
            return None
        return binding

    def predict(self, sequences):
        """Angles in degrees for a batch of sequences.

        Parameters
        ----------
        sequences : ndarray, shape (batch, seq_len, n_features)

        Returns
        -------
        angles : ndarray, shape (batch, n_joints), float32
        """
        x = np.ascontiguousarray(sequences, dtype=np.float32)
        return self.session.run([OUTPUT_NAME], {INPUT_NAME: x})[0]

    def predict_one(self, sequence):
        """Angles for one sequence ``(seq_len, n_features)``, a new array ``(n_joints,)``;
        runs on buffers allocated once."""
        self._one[0] = sequence
        if self._binding is not None:
            self.session.run_with_iobinding(self._binding)
            return self._out[0].copy()
        return self.session.run([OUTPUT_NAME], {INPUT_NAME: self._one})[0][0]

    def predict_batched(self, sequences, batch=1024):
        out = np.empty((len(sequences), self.n_joints), dtype=np.float32)
        for i in range(0, len(sequences), batch):
            out[i : i + batch] = self.predict(sequences[i : i + batch])
        return out
