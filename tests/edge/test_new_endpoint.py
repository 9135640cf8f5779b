"""A new endpoint kind is one new module: registered by an entry point, it is accepted by the
config file, ``check``, ``run`` and ``--help`` with no file of the project touched.

The module below is a complete plug-in: a source ``noise[:SEED]`` (white noise at 500 Hz, 8
channels, paced; config section ``noise`` with a ranged key) and a hand ``file:PATH`` (one
JSON line per target). It lives in a temporary directory with the package metadata that
declares its entry point; the project's tree is checked to be unchanged by the test.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PLUGIN = '''
"""An endpoint plug-in: the source noise[:SEED] and the hand file:PATH."""

import json
import time
from dataclasses import dataclass

import numpy as np

from edge.endpoints.contract import BaseSink, Source
from edge.endpoints.kind import Kind, section_of
from edge.errors import UserError
from edge.schema import Range


@dataclass
class NoiseConfig:
    amplitude_uv: float = 30.0


class NoiseSource(Source):
    name = "noise"

    def __init__(self, seed, amplitude_uv):
        super().__init__()
        self.rng, self.amplitude = np.random.default_rng(seed), amplitude_uv
        self.sent = 0

    def start(self):
        self.t0 = time.monotonic() - self.sent / self.fs

    def read(self):
        time.sleep(0.01)
        due = int((time.monotonic() - self.t0) * self.fs) - self.sent
        self.sent += max(due, 0)
        return self.amplitude * self.rng.standard_normal((self.n_channels, max(due, 0)))


class NoiseKind(Kind):
    name, form, roles = "noise", "noise[:SEED]", ("source",)
    summary = "white noise (a plug-in)"
    section, settings = "noise", NoiseConfig
    ranges = {"amplitude_uv": Range(0, lo_open=True)}

    def parse(self, text, arg, sep, role):
        if sep and not arg.isdigit():
            raise UserError(f"source {text!r}: the seed must be a whole number: noise:3")
        return int(arg) if sep else 0

    def shape(self, endpoint):
        return 500.0, 8

    def open(self, endpoint, config, bundle, role):
        return NoiseSource(endpoint.arg, section_of(config, self).amplitude_uv)


class FileSink(BaseSink):
    name = "file"

    def __init__(self, path):
        self.path = path

    def open(self):
        self.f = open(self.path, "a")

    def write(self, t, angles):
        self.f.write(json.dumps({"t": int(t), "angles": [float(a) for a in angles]}) + "\\n")
        self.f.flush()

    def safe_pose(self):
        self.f.write(json.dumps({"event": "safe_pose"}) + "\\n")

    def close(self):
        self.safe_pose()
        self.f.close()


class FileKind(Kind):
    name, form, roles = "file", "file:PATH", ("hand",)
    summary = "one JSON line per target in a file (a plug-in)"

    def parse(self, text, arg, sep, role):
        if not arg:
            raise UserError("hand file needs a path: --hand file:/tmp/angles.jsonl")
        return arg

    def open(self, endpoint, config, bundle, role):
        return FileSink(endpoint.arg)


KINDS = (NoiseKind(), FileKind())
'''


@pytest.fixture(scope="module")
def plugin(tmp_path_factory):
    """The plug-in module and its metadata on a directory for PYTHONPATH."""
    site = tmp_path_factory.mktemp("site")
    (site / "trr_noise.py").write_text(textwrap.dedent(PLUGIN))
    info = site / "trr_noise-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: trr-noise\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[trr_edge.endpoints]\nnoise = trr_noise:KINDS\n")
    return site


def edge(*args, site=None, timeout=120):
    env = dict(os.environ)
    if site is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-m", "edge.cli", *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def tree_state():
    out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=ROOT,
                         capture_output=True, text=True)
    return out.stdout if out.returncode == 0 else None


def test_a_new_kind_in_one_module_is_accepted_everywhere(plugin, tiny_bundle, tmp_path):
    before = tree_state()
    assert before is not None, "the test needs the project's git checkout to compare with"
    bundle = tiny_bundle / "bundle"
    angles = tmp_path / "angles.jsonl"
    cfg = tmp_path / "config.yaml"
    cfg.write_text(f"source: noise:3\nhand: file:{angles}\nnoise:\n  amplitude_uv: 40\n")

    # --help lists the new kinds beside the built-in ones
    helped = edge("run", "--help", site=plugin)
    assert helped.returncode == 0, helped.stderr
    assert "noise[:SEED] (source): white noise" in helped.stdout
    assert "file:PATH (hand): one JSON line" in helped.stdout
    assert "synthetic (source)" in helped.stdout

    # check accepts the config with the new section, and refuses what the kind refuses
    ok = edge("check", "--bundle", bundle, "--config", cfg, site=plugin)
    assert ok.returncode == 0, ok.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("source: noise\nnoise:\n  amplitude_uv: -1\n")
    refused = edge("check", "--config", bad, site=plugin)
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert "config key 'noise.amplitude_uv' must be > 0" in refused.stderr
    bad.write_text("source: noise:abc\n")
    refused = edge("check", "--config", bad, site=plugin)
    assert refused.returncode == 1
    assert "the seed must be a whole number: noise:3" in refused.stderr
    bad.write_text("source: synthetic\nnoise:\n  amplitude: 1\n")
    refused = edge("check", "--config", bad, site=plugin)
    assert "unknown config key 'noise.amplitude'; valid keys in noise: amplitude_uv" in \
        refused.stderr

    # run streams the new source through the model into the new hand
    ran = edge("run", "--bundle", bundle, "--config", cfg, "--duration", "3", site=plugin)
    assert ran.returncode == 0, ran.stderr
    rows = [json.loads(line) for line in angles.read_text().splitlines()]
    assert rows[-1] == {"event": "safe_pose"}  # the daemon's shutdown reached the new hand
    rows = [r for r in rows if "angles" in r]
    assert len(rows) >= 5, ran.stderr  # 10 Hz after the 1.2 s warm-up
    assert all(len(r["angles"]) == 15 for r in rows)
    assert [r["t"] for r in rows] == sorted(r["t"] for r in rows)

    # without the plug-in installed the same config is refused: the kinds came from it alone
    gone = edge("check", "--config", cfg)
    assert gone.returncode == 1 and "unknown config key 'noise'" in gone.stderr
    assert tree_state() == before  # no file of the project was touched


BROKEN = '''
from dataclasses import dataclass

from edge.endpoints.kind import Kind


@dataclass
class Taken:
    smoothing: str = "none"


class GuardThief(Kind):
    name, form, roles = "thief", "thief", ("source",)
    summary = "a plug-in whose config section takes the daemon's 'guard'"
    section, settings = "guard", Taken


class NoSettings(Kind):
    name, form, roles = "bare", "bare", ("hand",)
    section = "bare"


KINDS = (GuardThief(), NoSettings())
'''


def test_a_plugin_that_would_break_the_config_is_left_out_with_a_warning(tmp_path, tiny_bundle):
    site = tmp_path / "site"
    site.mkdir()
    (site / "trr_broken.py").write_text(BROKEN)
    (site / "trr_unloadable.py").write_text("raise ImportError('a missing library')\n")
    info = site / "trr_broken-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: trr-broken\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[trr_edge.endpoints]\nbroken = trr_broken:KINDS\ngone = trr_unloadable:KINDS\n")
    cfg = tmp_path / "config.yaml"
    cfg.write_text("guard:\n  max_speed_dps: 200\n")
    out = edge("check", "--bundle", tiny_bundle / "bundle", "--config", cfg, site=site)
    assert out.returncode == 0, out.stderr  # the daemon's own guard section still works
    assert "Traceback" not in out.stderr
    assert "kind 'thief' is left out: its config section 'guard' is a name already in use" \
        in out.stderr
    assert "kind 'bare' is left out: its config section needs a name and a dataclass" \
        in out.stderr
    assert "endpoint plug-in gone (trr_unloadable:KINDS) failed to load (ImportError: a " \
        "missing library); it is left out" in out.stderr
    cfg.write_text("source: thief\n")
    out = edge("check", "--config", cfg, site=site)
    assert out.returncode == 1 and "unknown source 'thief'" in out.stderr
