"""benchmarks/view.py: the three cases run, their figures are written, results are kept."""

import json

from benchmarks.view import CASES, main


def test_view_benchmark_writes_the_three_cases(tiny_bundle, tmp_path, capsys):
    out = tmp_path / "bench"
    args = ["--bundle", str(tiny_bundle / "bundle"), "--out", str(out), "--seconds", "2",
            "--rate", "50"]
    assert main(args) == 0
    res = json.loads((out / "results.json").read_text())
    assert [r["case"] for r in res["runs"]] == list(CASES)
    for r in res["runs"]:
        # one timing per push that predicted; a busy machine may bunch two steps in one chunk
        assert r["predictions"] > 0 and 0 < r["push_ms"]["n"] <= r["predictions"]
        assert r["push_ms"]["p99"] >= r["push_ms"]["p50"] > 0 and r["cpu_percent"] > 0
    none, reader, stalled = res["runs"]
    assert none["view_messages_sent"] is None and reader["view_messages_sent"] > 0
    assert reader["reader_messages"] > 0
    assert "| stalled |" in (out / "report.md").read_text()
    capsys.readouterr()
    assert main(args) == 1  # an existing result is not replaced without --force
    assert "--force" in capsys.readouterr().err
