"""The MindRove source through the SDK's real playback board (the armband's code path)."""

import time

import numpy as np
import pytest
from mindrove.board_shim import BoardIds, BoardShim
from mindrove.data_filter import DataFilter

from edge.endpoints.build import open_source
from edge.errors import UserError
from edge.sources.mindrove import MindroveSource
from edge.sources.recording_file import write_playback_file


def drain(src, seconds):
    parts, end = [], time.monotonic() + seconds
    gaps = 0
    while time.monotonic() < end:
        chunk = src.read()
        gaps += src.take_gap()
        if chunk.shape[1]:
            parts.append(chunk)
    return np.concatenate(parts, axis=1), gaps


def test_playback_streams_the_file_with_the_armband_layout(tmp_path):
    emg = np.random.default_rng(0).normal(0, 50, (8, 600))
    path = tmp_path / "s.csv"
    write_playback_file(emg, path)
    src = open_source(f"playback:{path}")
    assert isinstance(src, MindroveSource) and src.fs == 500 and src.n_channels == 8
    with src:
        got, gaps = drain(src, 1.6)
    assert got.shape == (8, 600) and gaps == 0 and src.dropped == 0
    np.testing.assert_allclose(got, emg, atol=1e-5)  # the file keeps 6 decimals


def test_package_number_jumps_are_counted_as_lost_samples(tmp_path):
    bid = BoardIds.MINDROVE_WIFI_BOARD
    n = 600
    data = np.zeros((BoardShim.get_num_rows(bid), n))
    data[:8] = np.random.default_rng(1).normal(0, 50, (8, n))
    pkg = np.arange(n)
    pkg[300:] += 20  # 20 packets lost over Wi-Fi
    data[BoardShim.get_package_num_channel(bid)] = pkg % 256
    path = tmp_path / "lossy.csv"
    DataFilter.write_file(data, str(path), "w")
    src = MindroveSource(playback_file=str(path))
    with src:
        got, gaps = drain(src, 1.6)
    assert got.shape[1] == n
    assert src.dropped == 20 and gaps == 1


def test_missing_playback_file_is_a_clear_error(tmp_path):
    with pytest.raises(UserError, match="does not exist.*record-playback"):
        open_source(f"playback:{tmp_path / 'nope.csv'}")
    with pytest.raises(UserError, match="playback needs a file"):
        open_source("playback")
