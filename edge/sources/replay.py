"""Replay a recording (FIF or the SDK's CSV) as a source, paced or as fast as possible.

The endpoint kind ``replay:REC.fif`` (:data:`KINDS`): an existing recording (EMG-FK ``.fif``,
emg2pose ``.hdf5``, an SDK ``.csv``); config section ``replay`` (``realtime``, ``chunk``). Its
stream shape is read when it opens.
"""

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.endpoints.contract import Source
from edge.endpoints.kind import Kind, section_of
from edge.errors import UserError
from edge.recordings import check_recording_path, read_recording
from edge.schema import Range

EMG_ROWS = slice(0, 8)


RECORDING_SUFFIXES = (".fif", ".h5", ".hdf5")  # read_recording: EMG-FK FIF or emg2pose HDF5
SDK_SUFFIXES = (".csv", ".tsv", ".txt")


def read_emg(path):
    """EMG ``(n_channels, n_times)`` in µV and fs of a recording (EMG-FK ``.fif``, emg2pose
    ``.h5``/``.hdf5``, read by content) or an SDK ``.csv`` file."""
    path = check_recording_path(path)
    if path.suffix.lower() in RECORDING_SUFFIXES:
        rec = read_recording(path)
        return rec.emg, rec.fs
    if path.suffix.lower() in SDK_SUFFIXES:
        data = read_sdk_file(path)
        return data[EMG_ROWS], 500.0
    raise UserError(f"cannot replay {path}: use a .fif or emg2pose .hdf5 recording or an SDK "
                    ".csv file")


def read_sdk_file(path):
    """Rows x samples of a file written by the SDK's ``DataFilter.write_file``."""
    from mindrove.data_filter import DataFilter

    try:
        data = np.asarray(DataFilter.read_file(str(path)))
    except Exception as exc:  # the SDK raises its own error type
        raise UserError(f"{path} is not an SDK data file (tab-separated numbers): {exc}") from exc
    if data.ndim != 2:
        raise UserError(f"{path} is not an SDK data file (expected rows of samples)")
    if data.shape[0] < 29:
        raise UserError(f"{path} has {data.shape[0]} rows; an armband file has 39 "
                        "(write one with 'trr-edge record-playback')")
    return data


class ReplaySource(Source):
    """A recording as a source.

    Parameters
    ----------
    path : str or Path
    realtime : bool
        Pace delivery at the sampling rate (default) or deliver as fast as possible.
    chunk : int
        Samples per chunk (the armband delivers small packets).
    """

    name = "replay"

    def __init__(self, path, realtime=True, chunk=25, clock=time.monotonic):
        super().__init__()
        self.path = Path(path)
        self.emg, self.fs = read_emg(self.path)
        self.n_channels = self.emg.shape[0]
        self.realtime = bool(realtime)
        self.paced = self.realtime
        self.chunk = int(chunk)
        self.clock = clock
        self.pos = 0

    def start(self):
        self._t0 = self.clock() - self.pos / self.fs

    def read(self):
        n_times = self.emg.shape[1]
        if self.pos >= n_times:
            self.finished = True
            if self.realtime:
                time.sleep(self.chunk / self.fs)
            return self._empty
        if self.realtime:
            due = int((self.clock() - self._t0) * self.fs)
            if due - self.pos < self.chunk:
                time.sleep(self.chunk / self.fs / 4)
                return self._empty
            end = min(due, n_times)
        else:
            end = min(self.pos + self.chunk, n_times)
        out = self.emg[:, self.pos : end]
        self.pos = end
        return out


REPLAY_SUFFIXES = RECORDING_SUFFIXES + SDK_SUFFIXES  # what read_emg reads


@dataclass
class ReplayConfig:
    realtime: bool = True
    chunk: int = 25


class ReplayKind(Kind):
    name, form = "replay", "replay:REC.fif"
    roles = ("source",)
    summary = "a recording (.fif, emg2pose .hdf5, SDK .csv), paced at its rate"
    section, settings = "replay", ReplayConfig
    ranges = {"chunk": Range(1, hi=1_000_000)}

    def parse(self, text, arg, sep, role):
        if not arg:
            raise UserError("replay needs a recording: --source replay:REC.fif")
        if not os.path.isfile(arg):
            raise UserError(f"recording {arg} does not exist; give an existing .fif recording "
                            "or SDK .csv file: --source replay:REC.fif")
        if os.path.splitext(arg)[1].lower() not in REPLAY_SUFFIXES:
            raise UserError(f"cannot replay {arg}: use a .fif or emg2pose .hdf5 recording or an "
                            "SDK .csv file")
        return arg

    def open(self, endpoint, config, bundle, role):
        r = section_of(config, self)
        return ReplaySource(endpoint.arg, realtime=r.realtime, chunk=r.chunk)


KINDS = (ReplayKind(),)
