"""Every listener beyond loopback is named when it opens (edge/endpoints/exposure.py).

The real libraries: the MindRove SDK's Wi-Fi board (started against 127.0.0.1: it streams
nothing, and binds its UDP port all the same) and its playback board; an LSL outlet opened as
the daemon's observer (``--also lsl:NAME``) and an LSL inlet on it, in this process and, with a
liblsl configuration file, in a fresh process (liblsl reads its configuration once). What the
warnings name is checked against this process's sockets as psutil lists them.
"""

import logging
import subprocess
import sys
import textwrap
import uuid

import numpy as np
import pytest

from edge.endpoints.exposure import Opened, bound_sockets, describe, lsl_config
from edge.sources.mindrove import MindroveSource
from edge.sources.recording_file import write_playback_file


def unique(prefix):
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def warnings_of(caplog, logger):
    return [r.getMessage() for r in caplog.records
            if r.levelno == logging.WARNING and r.name == logger]


def test_opened_names_only_new_sockets_beyond_loopback():
    import socket

    watch = Opened()
    with socket.socket() as lo, socket.socket() as anyaddr, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        lo.bind(("127.0.0.1", 0))
        lo.listen()
        anyaddr.bind(("0.0.0.0", 0))
        anyaddr.listen()
        udp.bind(("0.0.0.0", 0))
        got = watch.exposed()
        assert sorted(got) == sorted([describe("TCP", "0.0.0.0", anyaddr.getsockname()[1]),
                                      describe("UDP", "0.0.0.0", udp.getsockname()[1])])
    assert Opened().exposed() == []  # nothing new


def test_the_armband_board_names_udp_4210(caplog):
    src = MindroveSource(ip_address="127.0.0.1", timeout_s=1)
    with caplog.at_level(logging.WARNING, logger="edge.sources.mindrove"):
        src.start()
        try:
            assert ("UDP", "0.0.0.0", 4210) in bound_sockets()  # what the SDK really opened
        finally:
            src.stop()
        src.start()  # a reconnect: not said twice
        src.stop()
    said = warnings_of(caplog, "edge.sources.mindrove")
    assert len(said) == 1, said
    assert "UDP 0.0.0.0:4210" in said[0] and "every network address" in said[0]
    assert "ip_address 127.0.0.1" in said[0] and "IPAddressAllow=" in said[0]
    assert "UDP 0.0.0.0:4210" in src.exposed


def test_the_playback_board_opens_nothing_and_says_nothing(tmp_path, caplog):
    path = tmp_path / "s.csv"
    write_playback_file(np.zeros((8, 100)), path)
    src = MindroveSource(playback_file=str(path))
    with caplog.at_level(logging.WARNING, logger="edge.sources.mindrove"):
        with src:
            pass
    assert src.exposed == [] and warnings_of(caplog, "edge.sources.mindrove") == []


lsl = pytest.importorskip("mne_lsl.lsl")


def emg_outlet(name):
    info = lsl.StreamInfo(name, "EMG", 8, 500.0, "float32", name)
    info.set_channel_units("microvolts")
    return lsl.StreamOutlet(info)


def test_the_lsl_observer_and_inlet_name_their_exposure(caplog, tiny_bundle):
    from edge.bundle import load_bundle
    from edge.config import load_config
    from edge.endpoints.build import open_observer
    from edge.sources.lsl import LslSource

    bundle = load_bundle(tiny_bundle / "bundle")
    name = unique("exposure")
    outlet = open_observer(f"lsl:{name}", bundle, load_config(None, {"rate_hz": 10}))
    with caplog.at_level(logging.WARNING):
        outlet.open()
        try:
            mine = bound_sockets()
            said = [m for m in warnings_of(caplog, "edge.sinks.lsl") if "listens" in m]
            assert len(said) == 1 and f"LSL outlet {name!r} listens beyond this machine" in said[0]
            assert outlet.exposed and all(s in said[0] for s in outlet.exposed)
            for s in outlet.exposed:  # each one named is a socket this process really has
                proto, _, where = s.partition(" ")
                host, _, port = where.rpartition(":")
                assert (proto, host.strip("[]"), int(port)) in mine
            assert any(s.startswith("TCP 0.0.0.0:") for s in outlet.exposed)
            assert "IPAddressAllow=" in said[0] and "ResolveScope = machine" in said[0]
            # an inlet on an EMG stream sent from here
            emg_name = unique("exposure-emg")
            emg = emg_outlet(emg_name)
            src = LslSource(emg_name, resolve_s=5.0)
            src.expect(500.0, 8)
            src.start()
            try:
                inlet_said = warnings_of(caplog, "edge.sources.lsl")
            finally:
                src.stop()
                del emg
        finally:
            outlet.close()
    if lsl_config()[1].get("multicast.ResolveScope") == "machine":  # a machine set up so
        assert inlet_said == []
    else:
        assert len(inlet_said) == 1 and f"LSL inlet {emg_name!r}" in inlet_said[0]
        assert "from any host" in inlet_said[0] and "ResolveScope = machine" in inlet_said[0]


SCRIPT = """
import logging, sys
logging.basicConfig(level=logging.WARNING, format="%(name)s|%(message)s", stream=sys.stdout)
from edge.sinks.lsl import LslOutlet
from edge.sources.lsl import LslSource
from edge.endpoints.exposure import bound_sockets
import mne_lsl.lsl as lsl
out = LslOutlet(sys.argv[1], [f"J{k}" for k in range(3)], 10.0)
out.open()
print("SOCKETS", sorted(bound_sockets()))
info = lsl.StreamInfo(sys.argv[1] + "-emg", "EMG", 8, 500.0, "float32", sys.argv[1])
info.set_channel_units("microvolts")
emg = lsl.StreamOutlet(info)
src = LslSource(sys.argv[1] + "-emg", resolve_s=5.0)
src.expect(500.0, 8)
src.start()
src.stop()
out.close()
print("DONE")
"""


def test_a_liblsl_configuration_restricts_what_it_can_and_the_warning_says_the_rest(tmp_path):
    """What docs/deploy-pi.md says of lsl_api.cfg, checked on liblsl itself: discovery moves to
    127.0.0.1 and the IPv6 sockets go; the data and time ports stay on every address."""
    cfg = tmp_path / "lsl_api.cfg"
    cfg.write_text(textwrap.dedent("""\
        [ports]
        IPv6 = disable
        [multicast]
        ResolveScope = machine
        ListenAddress = 127.0.0.1
        [lab]
        KnownPeers = {127.0.0.1}
        """))
    import os

    env = dict(os.environ, LSLAPICFG=str(cfg))
    run = subprocess.run([sys.executable, "-c", SCRIPT, unique("cfg")], capture_output=True,
                         text=True, env=env, timeout=120)
    assert "DONE" in run.stdout, run.stdout + run.stderr
    said = [line for line in run.stdout.splitlines() if line.startswith("edge.")]
    outlet = [line for line in said if line.startswith("edge.sinks.lsl|") and "listens" in line]
    assert len(outlet) == 1 and str(cfg) in outlet[0]
    named = outlet[0].split(" on ", 1)[1].split(": anyone", 1)[0].split(", ")
    assert named and all(n.startswith(("TCP 0.0.0.0:", "UDP 0.0.0.0:")) for n in named)
    assert not any("[::]" in n or n.endswith(":16571") for n in named)  # discovery: loopback
    assert "('UDP', '127.0.0.1', 16571)" in run.stdout.split("SOCKETS", 1)[1]
    assert not [line for line in said if line.startswith("edge.sources.lsl|")]  # scope machine
