"""The MindRove armband through its SDK: the Wi-Fi board, or the SDK's playback board.

The playback board streams a file written by ``DataFilter.write_file`` with
the armband's row layout at the armband's rate, so ``playback:FILE`` runs
exactly the code path of the real armband (and is how the tests exercise it).

Rows of the Wi-Fi board: EMG 0–7 (µV), battery 18, accelerometer 20–22,
gyroscope 23–25, package number 26, timestamp 27, marker 28.  A jump in the
package number means lost packets: they are counted and reported as a gap.
After each chunk, ``last_packages`` and ``last_timestamps`` hold that chunk's package numbers
and SDK time stamps (one per sample), for callers that keep them (``trr-export record``).

Each poll of the SDK is a few foreign calls (a fraction of a millisecond of CPU when the
caches are cold, as they are after a sleep). A reader that says how many samples it can
use next (:attr:`MindroveSource.wanted`: the daemon sets it to the samples until its next
window) is polled only as often as that needs: every read drains the SDK's buffer, so what it holds
later is what arrived since, at the armband's rate; when that is too few the source sleeps
until the missing samples can have arrived (they cannot arrive before their time), then
polls every ``poll_ms`` as before (the first read, with nothing known yet, asks the SDK
how many samples it holds). The latency stays within one poll period; at 10 Hz a window
costs two or three polls instead of twenty, and a poll is one read of the SDK's buffer.

Exposure: while the armband streams, the SDK listens on UDP port 4210 on every address,
whatever ``ip_address`` says, and takes the packets anyone sends there. The first start of
the Wi-Fi board logs one warning naming the sockets it opened beyond loopback
(:class:`edge.endpoints.exposure.Opened`) and how to restrict them (``IPAddressAllow=`` in the
service unit; ``docs/deploy-pi.md``, "Network ports"). The playback board opens none.

The endpoint kinds ``mindrove`` (the Wi-Fi armband, no argument) and ``playback:FILE.csv``
(the SDK's playback board) (:data:`KINDS`) share the config section ``mindrove``.
"""

import logging
import os
import time
from dataclasses import dataclass

import numpy as np

from edge.endpoints.contract import Source, SourceError
from edge.endpoints.exposure import Opened
from edge.endpoints.kind import Kind, section_of
from edge.errors import UserError
from edge.schema import PERIOD_S, Range

log = logging.getLogger(__name__)

#: Where a missing playback file comes from (said when it does not exist).
WRITE_ONE = "write one with 'trr-edge record-playback --input REC.fif --out OUT.csv'"


def _sdk():
    try:
        from mindrove.board_shim import BoardIds, BoardShim, MindRoveInputParams
    except ImportError as exc:  # pragma: no cover - mindrove is a base dependency
        raise UserError("the mindrove package is missing: pip install mindrove") from exc
    return BoardIds, BoardShim, MindRoveInputParams


class MindroveSource(Source):
    """EMG from the MindRove SDK.

    Parameters
    ----------
    playback_file : str, optional
        Stream this SDK file through ``PLAYBACK_FILE_BOARD`` (master board: the
        Wi-Fi armband) instead of the armband.
    ip_address, ip_port : optional
        Board parameters of the Wi-Fi armband (the SDK's defaults when None).
    timeout_s : float
        Connection timeout given to the SDK.
    buffer_samples : int
        Size of the SDK's ring buffer (its default reserves ~257 MB).
    package_modulo : int
        The package-number counter wraps at this value.
    poll_ms : float
        Period of the polls of the SDK's buffer (adds at most this to the latency).
    """

    name = "mindrove"
    #: The daemon sets :attr:`wanted` before each read (the contract's capability).
    takes_wanted = True
    #: Samples the reader can use next (a hint, None: unknown); see the module docstring.
    wanted = None
    #: The longest sleep of one read with a hint (the daemon's stall check runs between reads).
    MAX_WAIT_S = 0.1

    def __init__(self, playback_file=None, ip_address=None, ip_port=None, timeout_s=5.0,
                 buffer_samples=5000, package_modulo=256, poll_ms=5.0):
        super().__init__()
        ids, shim, _ = _sdk()
        self.board_id = int(ids.MINDROVE_WIFI_BOARD)
        self.playback_file = playback_file
        if playback_file is not None:
            if not os.path.isfile(playback_file):
                raise UserError(f"playback file {playback_file} does not exist; {WRITE_ONE}")
            self.name = "playback"
            self.no_data_hint = (f"the SDK's playback board delivered nothing from "
                                 f"{playback_file}; check that it is a file written by "
                                 "'trr-edge record-playback'")
        self.ip_address, self.ip_port = ip_address, ip_port
        if playback_file is None:
            where = f" at {ip_address}" if ip_address else ""
            self.no_data_hint = (f"no armband answered{where}: check that it is switched on "
                                 "and charged and that this device is on the armband's Wi-Fi "
                                 "network; retrying")
        self.timeout_s = timeout_s
        self.buffer_samples = int(buffer_samples)
        self.package_modulo = int(package_modulo)
        self.poll_s = poll_ms / 1000.0
        self.fs = float(shim.get_sampling_rate(self.board_id))
        self.emg_rows = list(shim.get_emg_channels(self.board_id))
        self.package_row = int(shim.get_package_num_channel(self.board_id))
        self.timestamp_row = int(shim.get_timestamp_channel(self.board_id))
        self.last_packages = self.last_timestamps = None
        self.n_channels = len(self.emg_rows)
        self._empty = np.zeros((self.n_channels, 0))
        self._board = None
        self._last_package = None
        self._t_drained = None  # monotonic time of the last read (it drains the buffer)
        self.exposed = None  # the sockets the board opened beyond loopback (see start())
        self._exposure_named = False

    def start(self):
        ids, shim, params_cls = _sdk()
        shim.disable_board_logger()
        params = params_cls()
        if self.playback_file is not None:
            params.file = str(self.playback_file)
            params.master_board = self.board_id
            board_id = int(ids.PLAYBACK_FILE_BOARD)
        else:
            board_id = self.board_id
            if self.ip_address:
                params.ip_address = self.ip_address
            if self.ip_port:
                params.ip_port = int(self.ip_port)
            params.timeout = int(self.timeout_s)

        board = shim(board_id, params)
        watch = None if self._exposure_named else Opened()  # the first start is named
        try:
            board.prepare_session()
            board.start_stream(self.buffer_samples)
        except Exception as exc:  # MindRoveError; the session must not leak
            try:
                board.release_session()
            except Exception:  # noqa: BLE001 - nothing more to release
                pass
            raise SourceError(f"cannot start the {self.name} board: {exc}") from exc
        self._board = board
        self._last_package = None
        self._t_drained = None
        self.finished = False
        log.info("%s board streaming (%g Hz, %d EMG channels)", self.name, self.fs,
                 self.n_channels)
        if watch is not None:
            self._name_exposure(watch.exposed())

    def _name_exposure(self, exposed):
        """One warning (the first start only) for what the SDK listens on beyond loopback."""
        self.exposed = exposed
        if self._exposure_named:
            return
        if exposed is None:  # not listed here: what the SDK is known to do with the armband
            if self.playback_file is not None:
                return
            exposed = ["UDP 0.0.0.0:4210 (the SDK's port)"]
        if not exposed:
            return
        self._exposure_named = True
        asked = f" (ip_address {self.ip_address})" if self.ip_address else ""
        log.warning("%s: the MindRove SDK listens on %s, every network address, for the "
                    "armband's packets whatever ip_address says%s: anyone on the network can "
                    "send it samples. Restrict it to the armband's network with "
                    "IPAddressAllow= in the service unit, e.g. the armband's subnet only "
                    "(docs/deploy-pi.md, 'Network ports')", self.name, ", ".join(exposed),
                    asked)

    def stop(self):
        board, self._board = self._board, None
        if board is None:
            return
        for call in (board.stop_stream, board.release_session):
            try:
                call()
            except Exception as exc:  # noqa: BLE001 - stopping must always finish
                log.debug("%s: %s", call.__name__, exc)

    def _wait_s(self):
        """Seconds to sleep before the next poll (see the module docstring)."""
        if not self.wanted:
            return self.poll_s
        if self._t_drained is None:
            held = int(self._board.get_board_data_count())
        else:  # drained at the last read: what arrived since, at the armband's rate
            held = (time.monotonic() - self._t_drained) * self.fs
        missing = self.wanted - held
        if missing <= 0:
            return 0.0
        return min(max(self.poll_s, missing / self.fs), self.MAX_WAIT_S)

    def read(self):
        if self._board is None:
            raise SourceError(f"the {self.name} board is not started")
        # without a hint a fixed poll period, data or not: the SDK's buffer fills a sample
        # every 2 ms, and polling faster only costs CPU (each poll is a few foreign calls)
        try:
            wait = self._wait_s()
        except Exception as exc:
            raise SourceError(f"{self.name} board read failed: {exc}") from exc
        if wait:
            time.sleep(wait)
        try:
            data = self._board.get_board_data()
        except Exception as exc:
            self._t_drained = None
            raise SourceError(f"{self.name} board read failed: {exc}") from exc
        self._t_drained = time.monotonic()
        if data.shape[1] == 0:
            return self._empty
        self._check_packages(data[self.package_row])
        self.last_packages = data[self.package_row].copy()
        self.last_timestamps = data[self.timestamp_row].copy()
        return np.ascontiguousarray(data[self.emg_rows])

    def _check_packages(self, pkg):
        pkg = pkg.astype(np.int64)
        prev = self._last_package
        steps = np.empty(len(pkg), dtype=np.int64)  # from the previous chunk's last package
        steps[0] = pkg[0] - (pkg[0] - 1 if prev is None else prev)
        np.subtract(pkg[1:], pkg[:-1], out=steps[1:])
        np.remainder(steps, self.package_modulo, out=steps)
        # a step of k > 0 is k - 1 lost packages; 0 is a repeated package, none lost
        lost = int(steps.sum()) - int(np.count_nonzero(steps))
        if lost:
            self.dropped += lost
            self._gap = True
            log.warning("%s: %d packet(s) lost (package numbers jumped)", self.name, lost)
        self._last_package = int(pkg[-1])


@dataclass
class MindroveConfig:
    ip_address: str | None = None
    ip_port: int | None = None
    timeout_s: float = 3.0
    buffer_samples: int = 5000
    package_modulo: int = 256
    poll_ms: float = 5.0


class _BoardKind(Kind):
    roles = ("source",)
    section, settings = "mindrove", MindroveConfig
    ranges = {"ip_port": Range(1, hi=65535), "timeout_s": PERIOD_S,
              "buffer_samples": Range(1, hi=10_000_000),
              "package_modulo": Range(1, hi=2 ** 32),
              "poll_ms": Range(0, lo_open=True, hi=1000)}

    def shape(self, endpoint):
        return 500.0, 8  # the armband's Wi-Fi board, live or its playback board

    def open(self, endpoint, config, bundle, role):
        m = section_of(config, self)
        return MindroveSource(playback_file=endpoint.arg, ip_address=m.ip_address,
                              ip_port=m.ip_port, timeout_s=m.timeout_s,
                              buffer_samples=m.buffer_samples,
                              package_modulo=m.package_modulo, poll_ms=m.poll_ms)


class ArmbandKind(_BoardKind):
    name = form = "mindrove"
    summary = "the MindRove armband over Wi-Fi (config section mindrove)"

    def parse(self, text, arg, sep, role):
        if sep:
            raise UserError(f"source {text!r}: mindrove takes no argument; write 'mindrove' "
                            "(a file is streamed with playback:FILE.csv)")
        return None


class PlaybackKind(_BoardKind):
    name, form = "playback", "playback:FILE.csv"
    summary = "an SDK file streamed by the SDK's playback board, as the armband streams"

    def parse(self, text, arg, sep, role):
        if not arg:
            raise UserError("playback needs a file: --source playback:FILE.csv")
        if not os.path.isfile(arg):
            raise UserError(f"playback file {arg} does not exist; {WRITE_ONE}")
        return arg


KINDS = (ArmbandKind(), PlaybackKind())
