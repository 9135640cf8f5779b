"""benchmarks/measure.py: the tools both benchmark commands share."""

import cProfile
import csv
import os

import numpy as np

from benchmarks.measure import (
    have_module,
    hop_chunks,
    profile_top,
    status_mb,
    summarize,
    write_csv,
)


def test_summarize_of_nothing_and_of_values():
    assert summarize([]) == {"mean": None, "std": None, "p50": None, "p99": None, "max": None,
                             "n": 0}
    s = summarize([1.0, 2.0, 3.0, 4.0])
    assert s["mean"] == 2.5 and s["p50"] == 2.5 and s["max"] == 4.0 and s["n"] == 4
    assert s["p99"] == np.percentile([1.0, 2.0, 3.0, 4.0], 99)


def test_hop_chunks_cycle_through_whole_hops():
    emg = np.arange(2 * 7, dtype=float).reshape(2, 7)  # three whole hops of 2, one sample over
    chunks = hop_chunks(emg, 2)
    got = [next(chunks) for _ in range(4)]
    assert [c.shape for c in got] == [(2, 2)] * 4
    np.testing.assert_array_equal(got[3], emg[:, 0:2])  # back to the start, the rest unused
    np.testing.assert_array_equal(got[2], emg[:, 4:6])


def test_status_mb_reads_this_process_and_none_for_a_missing_one():
    rss = status_mb(os.getpid(), "VmRSS")
    assert rss is not None and rss > 0
    assert status_mb(os.getpid(), "NoSuchLine") is None
    assert status_mb(2**22 + 1, "VmRSS") is None  # beyond any pid


def test_have_module_without_importing():
    assert have_module("json") and not have_module("no_such_module_here")
    assert not have_module("no_such_package.sub")


def test_profile_top_per_step():
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(4):
        sorted(range(1000), key=lambda v: -v)
    prof.disable()
    summary, text = profile_top(prof, 4)
    assert summary["steps"] == 4 and summary["top"] and "function calls" in text
    shares = [r["share"] for r in summary["top"]]
    assert shares == sorted(shares, reverse=True) and 0 < sum(shares) <= 1.0 + 1e-9


def test_write_csv_rounds_floats_and_leaves_none_empty(tmp_path):
    path = tmp_path / "rows.csv"
    write_csv(path, [{"a": 1.234567, "b": None, "c": "x"}])
    with open(path, newline="") as f:
        assert list(csv.DictReader(f)) == [{"a": "1.2346", "b": "", "c": "x"}]
    write_csv(tmp_path / "none.csv", [])
    assert not (tmp_path / "none.csv").exists()
