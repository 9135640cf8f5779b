from pathlib import Path

import pytest

from edge.cli import main as edge_main
from edge.config import load_config
from edge.errors import UserError

EXAMPLE = Path(__file__).resolve().parents[2] / "systemd" / "config.example.yaml"


def write(tmp_path, text):
    p = tmp_path / "config.yaml"
    p.write_text(text)
    return p


def test_defaults_and_overrides():
    cfg = load_config(None, {"rate_hz": 50, "hand": "stdout", "bundle": None})
    assert cfg.rate_hz == 50.0 and cfg.hand == "stdout" and cfg.source == "synthetic"
    assert cfg.bundle is None and cfg.guard.safe_after_ms == 250.0


def test_example_config_is_valid():
    cfg = load_config(EXAMPLE)
    assert cfg.bundle == "/var/lib/trr-edge/current"
    assert cfg.source == "mindrove"


def test_file_values(tmp_path):
    cfg = load_config(write(tmp_path, "rate_hz: 20\nguard:\n  smoothing: one_euro\n"
                                      "  max_speed_dps: 200\nmindrove:\n  ip_port: 4210\n"))
    assert cfg.rate_hz == 20.0 and cfg.guard.smoothing == "one_euro"
    assert cfg.guard.max_speed_dps == 200.0 and cfg.mindrove.ip_port == 4210


@pytest.mark.parametrize("text,msg", [
    ("rate: 10\n", "unknown config key 'rate'; valid keys: bundle, source"),
    ("guard:\n  max_sped_dps: 3\n", "unknown config key 'guard.max_sped_dps'; valid keys in "
                                    "guard: smoothing"),
    ("rate_hz: fast\n", "config key 'rate_hz' must be a number, got 'fast' (str)"),
    ("mindrove:\n  ip_port: '4210'\n", "'mindrove.ip_port' must be an integer or null"),
    ("replay:\n  realtime: 1\n", "'replay.realtime' must be true or false"),
    ("guard: 3\n", "'guard' must be a mapping"),
    ("guard:\n  smoothing: kalman\n", "'guard.smoothing' must be one of none, one_euro"),
    ("source: [1\n", "not valid YAML"),
    ("rate_hz: -1\n", "config key 'rate_hz' must be > 0, got -1.0"),
])
def test_bad_config_names_key_and_type(tmp_path, text, msg):
    with pytest.raises(UserError, match=None) as ei:
        load_config(write(tmp_path, text))
    assert msg in str(ei.value)


def test_missing_file():
    with pytest.raises(UserError, match="does not exist"):
        load_config("/nonexistent/config.yaml")


def test_check_validates_config(tmp_path, capsys, tiny_bundle):
    good = write(tmp_path, f"bundle: {tiny_bundle / 'bundle'}\nrate_hz: 50\n")
    assert edge_main(["check", "--config", str(good)]) == 0
    out = capsys.readouterr().out
    assert "config" in out and "ok" in out and "verified" in out
    bad = tmp_path / "bad.yaml"
    bad.write_text("hand: stdout\nrate_hz: 12.5\n")
    assert edge_main(["check", "--config", str(bad), "--bundle",
                      str(tiny_bundle / "bundle")]) == 1
    assert "rate 12.5 Hz is not available" in capsys.readouterr().err
    typo = tmp_path / "typo.yaml"
    typo.write_text("hnad: stdout\n")
    assert edge_main(["check", "--config", str(typo)]) == 1
    assert "unknown config key 'hnad'" in capsys.readouterr().err


def test_run_with_bad_flags_exits_cleanly(capsys, tmp_path):
    assert edge_main(["run", "--bundle", str(tmp_path / "nope"), "--duration", "1"]) == 1
    assert "not a directory" in capsys.readouterr().err
    assert edge_main(["run", "--source", "bogus", "--duration", "1", "--bundle",
                      str(tmp_path)]) == 1


@pytest.mark.parametrize("text,msg", [
    ("rate_hz: " + "9" * 400 + "\n", "'rate_hz' must be a finite number"),  # float() overflows
    ("rate_hz: 1.0e+999\n", "'rate_hz' must be a finite number, got inf"),
    ("guard:\n  max_speed_dps: -.inf\n", "'guard.max_speed_dps' must be a finite number"),
    ("rate_hz: true\n", "'rate_hz' must be a number, got True (bool)"),
    ("0\n", "'the top level' must be a mapping of keys, got int"),
    ("rate_hz: 10\n---\nrate_hz: 20\n", "more than one YAML document"),
    ("guard:\n  smoothing: none\n  smoothing: one_euro\n", "'smoothing' appears twice"),
    ("{[1, 2]: 3}\n", "a list or mapping is used as a key"),
])
def test_numbers_and_file_structure(tmp_path, text, msg):
    with pytest.raises(UserError) as ei:
        load_config(write(tmp_path, text))
    assert msg in str(ei.value)


def test_flag_overrides_are_held_to_the_same_rules():
    with pytest.raises(UserError, match="'rate_hz' must be a finite number, got nan"):
        load_config(None, {"rate_hz": float("nan")})
    with pytest.raises(UserError, match="'duration_s' must be > 0"):
        load_config(None, {"duration_s": -1.0})


def test_empty_file_is_the_defaults_and_a_device_is_not_read(tmp_path):
    assert load_config(write(tmp_path, "")).rate_hz == 10.0
    with pytest.raises(UserError, match="not a regular file"):
        load_config("/dev/zero")  # would never end if it were read


def test_the_old_key_quantized_is_read_as_int8_with_one_warning(tmp_path, caplog):
    path = tmp_path / "old.yaml"
    path.write_text("quantized: true\n")
    with caplog.at_level("WARNING", logger="edge.config"):
        cfg = load_config(path)
    assert cfg.int8 is True
    said = [r.getMessage() for r in caplog.records if "deprecated" in r.getMessage()]
    assert said == [f"config {path}: config key 'quantized' is deprecated; write 'int8: true'"]
    caplog.clear()
    path.write_text("int8: true\n")
    with caplog.at_level("WARNING", logger="edge.config"):
        assert load_config(path).int8 is True
    assert not [r for r in caplog.records if "deprecated" in r.getMessage()]
    path.write_text("int8: true\nquantized: false\n")
    with pytest.raises(UserError, match="'quantized' and 'int8' are the same key; keep 'int8'"):
        load_config(path)
