"""Write a recording in the SDK's file format with the Wi-Fi armband's row layout."""

import time

import numpy as np

from edge.errors import UserError
from edge.sources.replay import read_emg


def write_playback_file(recording, out, start_time=None):
    """Write ``recording`` (a .fif path or an ``(8, n)`` EMG array) for the playback board.

    Rows as the armband: EMG 0–7 (µV), package number 26 (wrapping at 256), timestamp 27
    (unix seconds at 500 Hz), the rest zero.

    Returns
    -------
    n_samples : int
    """
    from mindrove.board_shim import BoardIds, BoardShim
    from mindrove.data_filter import DataFilter

    if isinstance(recording, np.ndarray):
        emg, fs = recording, 500.0
    else:
        emg, fs = read_emg(recording)
    bid = BoardIds.MINDROVE_WIFI_BOARD
    if fs != BoardShim.get_sampling_rate(bid):
        raise UserError(f"the armband streams at {BoardShim.get_sampling_rate(bid)} Hz, the "
                        f"recording is at {fs:g} Hz")
    rows = BoardShim.get_emg_channels(bid)
    if emg.shape[0] != len(rows):
        raise UserError(f"the armband has {len(rows)} EMG channels, the recording {emg.shape[0]}")
    n = emg.shape[1]
    data = np.zeros((BoardShim.get_num_rows(bid), n))
    data[rows] = emg
    data[BoardShim.get_package_num_channel(bid)] = np.arange(n) % 256
    t0 = time.time() if start_time is None else start_time
    data[BoardShim.get_timestamp_channel(bid)] = t0 + np.arange(n) / fs
    DataFilter.write_file(np.ascontiguousarray(data), str(out), "w")
    return n
