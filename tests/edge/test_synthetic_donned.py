"""Synthetic re-donned sessions (edge.synthetic donned=True, trr-export synth --donned)."""

import json

import numpy as np
import pytest

from edge.errors import UserError
from edge.synthetic import SyntheticSubject, synthetic_recording
from export.cli import main as export_main
from export.recordings import list_recordings, read_recording
from export.synth import donned_path, is_donned, split_donned, synthetic_names, write_synthetic


@pytest.mark.parametrize("subject", [1, 2, 3])
def test_same_anatomy_ring_rotated_about_one_electrode(subject):
    first = SyntheticSubject(seed=11, subject=subject)
    again = SyntheticSubject(seed=11, subject=subject, donned=True)
    for name in ("drive", "centre_hz", "range_thumb", "extensor"):
        assert np.array_equal(getattr(first, name), getattr(again, name)), name
    assert first.range_mcp == again.range_mcp and first.amplitude_uv == again.amplitude_uv
    assert first.ring_shift == 0.0 and 0.8 <= abs(again.ring_shift) <= 1.2
    assert np.all((again.contact_change >= 0.7) & (again.contact_change <= 1.4))
    # per electrode, the muscle pattern (gains divided out) of the donned ring is closest to
    # that of the first ring's neighbour in the direction of the rotation
    unit = lambda m: m / np.linalg.norm(m, axis=1, keepdims=True)  # noqa: E731
    a, b = unit(first.mixing), unit(again.mixing)
    step = int(np.sign(again.ring_shift))
    similarity = b @ a.T  # (donned electrode, first electrode)
    assert np.array_equal(similarity.argmax(axis=1), (np.arange(8) + step) % 8)


def test_donned_session_has_new_motion_and_is_chunk_invariant():
    a = synthetic_recording(seed=2, subject=1, minutes=0.1)
    b = synthetic_recording(seed=2, subject=1, minutes=0.1, donned=True)
    assert not np.allclose(a[2], b[2])  # another posture sequence
    whole = SyntheticSubject(seed=2, subject=1, donned=True).generate(3000)
    gen = SyntheticSubject(seed=2, subject=1, donned=True)
    parts = [gen.generate(n) for n in (1, 999, 17, 1983)]
    for i in range(3):
        assert np.array_equal(whole[i], np.concatenate([p[i] for p in parts], axis=1))


def test_first_session_unchanged_by_the_option():
    a = synthetic_recording(seed=2, subject=2, minutes=0.05)
    b = synthetic_recording(seed=2, subject=2, minutes=0.05, donned=False)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_write_synthetic_donned_names_and_selection(tmp_path):
    paths = write_synthetic(tmp_path, subjects=2, minutes=0.05, seed=1, donned=True)
    assert [p.name for p in paths] == synthetic_names(2, donned=True) == [
        "Subject_01.fif", "Subject_01_donned.fif", "Subject_02.fif", "Subject_02_donned.fif"]
    assert read_recording(tmp_path / "Subject_01_donned.fif").name == "Subject_01_donned"
    files = list_recordings(tmp_path)
    assert [f.name for f in split_donned(files)] == ["Subject_01.fif", "Subject_02.fif"]
    named = list_recordings(tmp_path, ["Subject_02_donned"])
    assert split_donned(named, ["Subject_02_donned"]) == named
    assert is_donned(paths[1]) and not is_donned(paths[0])
    assert donned_path(paths[0]) == paths[1]
    with pytest.raises(UserError, match="name them with --subjects"):
        split_donned([paths[1], paths[3]])


def test_synth_cli_donned_and_train_leaves_them_out(tmp_path):
    data = tmp_path / "data"
    assert export_main(["synth", "--out", str(data), "--count", "1", "--minutes", "0.3",
                        "--donned"]) == 0
    assert sorted(p.name for p in data.iterdir()) == ["Subject_01.fif",
                                                      "Subject_01_donned.fif"]
    assert export_main(["train", "--data", str(data), "--epochs", "1", "--bands",
                        "simplified", "--out", str(tmp_path / "run")]) == 0
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["training"]["subjects"] == ["Subject_01"]
    assert export_main(["synth", "--out", str(data), "--count", "1", "--donned"]) == 1


def test_synth_cli_population_writes_people_of_one_population(tmp_path, capsys):
    """``synth --population``: the files hold the population's people (with ``--donned``
    their re-donned sessions too), not the default unrelated anatomies."""
    data = tmp_path / "data"
    assert export_main(["synth", "--out", str(data), "--count", "2", "--minutes", "0.05",
                        "--population", "--donned", "--seed", "3"]) == 0
    assert "of one population" in capsys.readouterr().out
    for name, donned in (("Subject_02", False), ("Subject_02_donned", True)):
        rec = read_recording(data / f"{name}.fif")
        want = synthetic_recording(seed=3, subject=2, minutes=0.05, donned=donned,
                                   population=True)[0]
        np.testing.assert_allclose(rec.emg, want, rtol=1e-6, atol=1e-3)
        other = synthetic_recording(seed=3, subject=2, minutes=0.05, donned=donned)[0]
        assert np.abs(rec.emg - other).max() > 1.0
