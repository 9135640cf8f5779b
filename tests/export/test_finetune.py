"""Calibration (export.train.finetune): a run fine-tuned on a person's recordings starts from
its weights and standardisation, learns from the new data, is deterministic for a seed, and
an init of another shape is refused in one line before any training."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from testkit import user_error

from edge.errors import UserError
from export.cli import main as export_main
from export.recordings import write_recording
from export.synth import make_recording
from export.train import (
    CALIBRATION,
    TrainConfig,
    check_init,
    finetune,
    init_info,
    load_trained,
    save_run,
    train_model,
)

ROOT = Path(__file__).resolve().parents[2]  # the subprocess runs this checkout's code


def _part(rec):
    return rec.emg, rec.angles, rec.bad_mask()


@pytest.fixture(scope="module")
def init():
    torch.set_num_threads(1)
    rec = make_recording(seed=0, subject=1, minutes=0.5)
    return train_model("trr", [_part(rec)], TrainConfig(epochs=2, seed=0))


@pytest.fixture(scope="module")
def person():
    return [_part(make_recording(seed=0, subject=2, minutes=0.5))]


def _weights(net):
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


def _largest_change(a, b):
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def test_it_starts_from_the_init_and_learns_from_the_new_data(init, person):
    before = _weights(init.net)
    still = finetune(init, person, TrainConfig(epochs=1, lr=0.0, seed=0))
    # nothing learnt: the init's weights are the best (epoch 0), returned unchanged
    assert still.history["best_epoch"] == 0
    assert _largest_change(_weights(still.net), before) == 0.0
    assert still.history["initial_val_loss"][0] == pytest.approx(still.history["best_val_loss"])
    moved = finetune(init, person, TrainConfig(epochs=3, lr=1e-3, seed=0))
    assert moved.history["best_epoch"] >= 1
    assert moved.history["best_val_loss"] < moved.history["initial_val_loss"][0]
    assert _largest_change(_weights(moved.net), before) > 1e-4
    # the init itself is left as it was, and the outputs keep the init's standardisation
    assert _largest_change(_weights(init.net), before) == 0.0
    np.testing.assert_array_equal(moved.y_mean, init.y_mean)
    np.testing.assert_array_equal(moved.y_std, init.y_std)
    # the person's own re-centred state, the union of the joint limits
    assert moved.maker.recentre and moved.maker.state is not init.maker.state
    assert (moved.lower <= init.lower).all() and (moved.upper >= init.upper).all()


def test_head_only_trains_the_layers_after_the_grus(init, person):
    before = _weights(init.net)
    head = finetune(init, person, TrainConfig(epochs=2, lr=1e-3, seed=0), layers="head")
    after = _weights(head.net)
    changed = {k for k in after if not torch.equal(after[k], before[k])}
    assert changed and all(k.startswith(("dense_mid.", "out.")) for k in changed)
    assert all(p.requires_grad for p in head.net.parameters())  # an ordinary network again


def test_it_is_deterministic_for_a_seed(init, person):
    cfg = TrainConfig(epochs=2, lr=1e-3, seed=3)
    a, b = finetune(init, person, cfg), finetune(init, person, cfg)
    assert _largest_change(_weights(a.net), _weights(b.net)) == 0.0
    assert a.history["val_loss"] == b.history["val_loss"]


def test_a_run_directory_is_an_init_as_the_model_itself(init, person, tmp_path):
    save_run(init, tmp_path / "pop", ["Subject_01"], TrainConfig(epochs=2))
    loaded = load_trained(tmp_path / "pop")
    x = init.x_val[:50]
    np.testing.assert_allclose(loaded.predict_sequences(x), init.predict_sequences(x),
                               atol=1e-5)
    cfg = TrainConfig(epochs=2, lr=1e-3, seed=0)
    from_dir, from_model = finetune(tmp_path / "pop", person, cfg), finetune(init, person, cfg)
    np.testing.assert_allclose(from_dir.history["val_loss"], from_model.history["val_loss"],
                               rtol=1e-5)


@pytest.mark.parametrize(("change", "words"), [
    ({"n_channels": 6}, "was trained on 8 EMG channels; these recordings have 6"),
    ({"joint_names": tuple(f"j{i}" for i in range(10))},
     "predicts 15 joints; these recordings have 10"),
    ({"bands": "simplified"}, "uses the paper bands, not simplified"),
    ({"kind": "mlp-cmts"}, "is a trr model, not mlp-cmts"),
    ({"fs": 2000.0}, "was trained at 500 Hz; these recordings are at 2000 Hz"),
    ({"recentre": False}, "was trained with --recentre off: a calibration re-centres"),
])
def test_an_init_of_another_shape_is_refused_in_one_line(init, change, words):
    info = init_info(init)
    if "recentre" in change:  # not an argument: what the init is
        info, change = {**info, **change}, {}
    with pytest.raises(UserError, match=words) as exc:
        check_init(info, **change, name="--init runs/pop")
    assert "\n" not in str(exc.value) and "--init runs/pop" in str(exc.value)


@pytest.mark.parametrize("kind", ["mlp-tdf", "crnn-raw"])
def test_kinds_without_covariance_features_cannot_be_fine_tuned(init, kind):
    with pytest.raises(UserError, match="cannot be fine-tuned"):
        check_init({**init_info(init), "kind": kind})


def test_recordings_of_another_armband_are_refused_before_training(init):
    rec = make_recording(seed=0, subject=2, minutes=0.5)
    six = [(rec.emg[:6], rec.angles, rec.bad_mask())]
    with pytest.raises(UserError, match="8 EMG channels; these recordings have 6"):
        finetune(init, six, TrainConfig(epochs=1))


# --- trr-export train --init


@pytest.fixture(scope="module")
def runs(init, tmp_path_factory):
    """A data directory of one new person, the population run ``pop`` (8 channels, 15
    joints, trr) and runs of another shape: 6 channels, 10 joints."""
    d = tmp_path_factory.mktemp("calibrate")
    write_recording(make_recording(seed=0, subject=2, minutes=0.5), d / "me" / "Subject_02.fif")
    cfg = TrainConfig(epochs=1, seed=0)
    save_run(init, d / "pop", ["Subject_01"], cfg)
    rec = make_recording(seed=0, subject=1, minutes=0.5)
    six = train_model("trr", [(rec.emg[:6], rec.angles)], cfg)
    save_run(six, d / "six", ["Subject_01"], cfg)
    ten = train_model("trr", [(rec.emg, rec.angles[:10])], cfg,
                      joint_names=tuple(f"joint_{i:02d}" for i in range(10)))
    save_run(ten, d / "ten", ["Subject_01"], cfg)
    return d


def _train(runs, which, out, *extra):
    return ["train", "--data", str(runs / "me"), "--init", str(runs / which), "--out",
            str(out), *extra]


@pytest.mark.parametrize(("which", "extra", "words"), [
    ("six", (), ["--init", "six was trained on 6 EMG channels; these recordings have 8",
                 "calibrate a run of the same armband"]),
    ("ten", (), ["predicts 10 joints; these recordings have 15"]),
    ("pop", ("--bands", "simplified"), ["uses the paper bands, not simplified"]),
    ("pop", ("--model", "mlp-cmts"), ["is a trr model, not mlp-cmts", "leave out --model"]),
    ("pop", ("--recentre", "off"), ["leave out --recentre off"]),
    ("pop", ("--augment", "rotate"), ["leave out --augment"]),
    ("missing", (), ["--init", "missing: no such directory"]),
    ("me", (), ["is not a training run", "run.json"]),
])
def test_train_init_that_does_not_fit_is_one_line(runs, tmp_path, capsys, which, extra, words):
    user_error(export_main, capsys, _train(runs, which, tmp_path / "r", *extra), *words)
    assert not (tmp_path / "r" / "run.json").exists()


def test_train_init_into_its_own_directory_is_refused_and_keeps_the_init(runs, capsys):
    user_error(export_main, capsys, _train(runs, "pop", runs / "pop", "--force"),
               "would replace the run it starts from", "another --out")
    assert (runs / "pop" / "run.json").is_file() and (runs / "pop" / "checkpoint.pt").is_file()


def test_train_init_takes_the_inits_per_subject_z_score(runs, tmp_path, capsys):
    """An init trained with --zscore per-subject: calibrating it needs no --zscore (it was
    refused whatever was given); a --zscore other than the init's is still refused."""
    import shutil

    pop = tmp_path / "pop-ps"
    shutil.copytree(runs / "pop", pop)
    doc = json.loads((pop / "run.json").read_text())
    doc["zscore"] = "per-subject"
    (pop / "run.json").write_text(json.dumps(doc))
    args = ["train", "--data", str(runs / "me"), "--init", str(pop), "--out",
            str(tmp_path / "r"), "--epochs", "1"]
    assert export_main(args) == 0
    assert json.loads((tmp_path / "r" / "run.json").read_text())["zscore"] == "per-subject"
    capsys.readouterr()
    user_error(export_main, capsys, ["train", "--data", str(runs / "me"), "--init",
                                     str(runs / "pop"), "--out", str(tmp_path / "r2"),
                                     "--zscore", "per-subject"],
               "--zscore pooled; leave out --zscore")


def test_train_init_refuses_resume(runs, tmp_path, capsys):
    user_error(export_main, capsys, ["train", "--resume", str(runs / "pop"), "--init",
                                     str(runs / "pop")], "--resume", "--init", "give one")


def test_the_command_line_error_has_no_traceback(runs, tmp_path):
    done = subprocess.run([sys.executable, "-m", "export.cli", *_train(runs, "six",
                                                                         tmp_path / "r")],
                          capture_output=True, text=True, cwd=str(ROOT))
    assert done.returncode != 0
    errors = [line for line in done.stderr.splitlines() if "error" in line.lower()]
    assert len(errors) == 1 and "6 EMG channels" in errors[0], done.stderr
    assert "Traceback" not in done.stderr


def test_train_init_writes_a_run_that_bundles_and_predicts(runs, tmp_path, capsys):
    out = tmp_path / "mine"
    assert export_main(_train(runs, "pop", out, "--epochs", "2", "--seed", "1")) == 0
    printed = capsys.readouterr().out
    assert "calibrating" in printed and "epoch   0/2" in printed
    run = json.loads((out / "run.json").read_text())
    training = run["training"]
    assert training["init"]["run"] == str((runs / "pop").resolve())
    assert training["init"]["people"] == ["Subject_01"]
    assert training["status"] == "finished" and training["config"]["epochs"] == 2
    assert training["config"]["lr"] == CALIBRATION.lr  # the calibration schedule's
    pop = json.loads((runs / "pop" / "run.json").read_text())
    assert run["y_mean"] == pop["y_mean"] and run["y_std"] == pop["y_std"]
    assert export_main(["bundle", "--run", str(out), "--out", str(tmp_path / "b")]) == 0
    assert export_main(["predict", "--bundle", str(tmp_path / "b"), "--input",
                        str(runs / "me" / "Subject_02.fif"), "--out",
                        str(tmp_path / "p.npz")]) == 0
    with np.load(tmp_path / "p.npz") as p:
        assert p["angles"].shape[1] == 15 and np.isfinite(p["angles"]).all()


def test_an_interrupted_calibration_resumes_to_the_uninterrupted_weights(runs, tmp_path, capsys,
                                                                          monkeypatch):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert export_main(_train(runs, "pop", whole, "--epochs", "3")) == 0
    real = torch.optim.lr_scheduler.ReduceLROnPlateau.step
    calls = [0]

    def step(self, *a, **k):  # Ctrl-C in the second epoch: the first one is kept
        calls[0] += 1
        if calls[0] == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(torch.optim.lr_scheduler.ReduceLROnPlateau, "step", step)
    assert export_main(_train(runs, "pop", cut, "--epochs", "3")) == 130
    assert json.loads((cut / "run.json").read_text())["training"]["status"] == "interrupted"
    monkeypatch.setattr(torch.optim.lr_scheduler.ReduceLROnPlateau, "step", real)
    capsys.readouterr()
    assert export_main(["train", "--resume", str(cut)]) == 0
    assert "resuming" in capsys.readouterr().out
    a = torch.load(whole / "checkpoint.pt", weights_only=True)
    b = torch.load(cut / "checkpoint.pt", weights_only=True)
    assert _largest_change(a, b) == 0.0
    assert json.loads((cut / "run.json").read_text())["training"]["init"]["people"] == [
        "Subject_01"]


def test_an_interrupted_calibration_refuses_to_resume_from_an_init_trained_again(
        runs, tmp_path, capsys, monkeypatch):
    """The init's checkpoint is fingerprinted in training.init: trained again (or replaced)
    after the calibration began, resuming would mix two inits' standardisation and limits;
    it is one line instead."""
    import shutil

    pop, cut = tmp_path / "pop", tmp_path / "cut"
    shutil.copytree(runs / "pop", pop)
    real = torch.optim.lr_scheduler.ReduceLROnPlateau.step
    calls = [0]

    def step(self, *a, **k):  # Ctrl-C in the second epoch
        calls[0] += 1
        if calls[0] == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(torch.optim.lr_scheduler.ReduceLROnPlateau, "step", step)
    assert export_main(["train", "--data", str(runs / "me"), "--init", str(pop), "--out",
                        str(cut), "--epochs", "3"]) == 130
    monkeypatch.setattr(torch.optim.lr_scheduler.ReduceLROnPlateau, "step", real)
    record = json.loads((cut / "run.json").read_text())["training"]["init"]
    assert record["run"] == str(pop.resolve()) and len(record["checkpoint_sha256"]) == 64
    weights = torch.load(pop / "checkpoint.pt", weights_only=True)
    torch.save({k: v + 0.01 for k, v in weights.items()}, pop / "checkpoint.pt")
    capsys.readouterr()
    user_error(export_main, capsys, ["train", "--resume", str(cut)],
               "was trained again since the calibration began", "--force")


@pytest.mark.parametrize("seed", [1, 6])
def test_the_fewest_sequences_train_whatever_the_seed(seed):
    """20 labelled sequences (the minimum) with the seeds whose validation block falls in the
    middle: its margins used to leave no training sequence (a ZeroDivisionError); the block
    is then the last sequences."""
    from export.synth import make_recording  # the one recording this test needs

    rec = make_recording(seed=2, minutes=0.1)
    n = 600 + 19 * 50  # a sequence spans 600 samples, one every 50: exactly 20
    trained = train_model("trr-simplified", [(rec.emg[:, :n], rec.angles[:, :n])],
                          TrainConfig(epochs=1, seed=seed))
    assert trained.history["n_train"] > 0 and trained.history["n_val"] == 2
