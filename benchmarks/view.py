"""What a viewer costs the processing loop (the live view, edge/view): measured, not asserted.

``python -m benchmarks.view --bundle B --out DIR [--seconds 20] [--rate 50] [--repeat 1]
[--force]`` runs the daemon in this process on the live synthetic source (paced in real time)
at ``--rate`` predictions/s, three ways, in turn (``--repeat`` rounds, the cases interleaved):

- ``none``: no view;
- ``reader``: the view on, one browser-like client in another process reading ``/events``
  (10 snapshots/s);
- ``stalled``: the view on, one client that sends its request and never reads (its socket's
  receive buffer is 4 KiB, so the server's writes block until the send timeout drops it).

Per case: ``Pipeline.push`` time of the pushes that made a prediction (p50/p99/mean, ms; the
timer wraps the running pipeline's ``push``), the daemon's own per-prediction ``total_ms``
(its telemetry figure, chunk arrival to hand write; p50/p99), predictions, the process's CPU
use over the run (%, this process = loop + view server; the reader runs elsewhere), and the
view's counters (messages sent, clients dropped). Writes ``results.json`` and ``report.md``
in ``--out``; an existing one is kept unless ``--force``.
"""

import json
import logging
import os
import platform
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import psutil

from edge.bundle import load_bundle
from edge.cliutil import ArgumentParser, main_for, output_dir, positive_float, rate_hz
from edge.config import load_config
from edge.daemon import Daemon
from edge.model import Model
from edge.sources.synthetic import SyntheticSource

PROG = "python -m benchmarks.view"
CASES = ("none", "reader", "stalled")
FILES = ("results.json", "report.md")

READER = r"""
import socket, sys, time
s = socket.create_connection(("127.0.0.1", int(sys.argv[1])), timeout=2)
s.sendall(b"GET /events HTTP/1.0\r\n\r\n")
end, n = time.monotonic() + float(sys.argv[2]), 0
while time.monotonic() < end:
    try:
        b = s.recv(65536)
    except TimeoutError:
        continue
    if not b:
        break
    n += b.count(b"\ndata: ") + b.startswith(b"data: ")
print(n)
"""


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(values):
    v = np.asarray(values, float)
    if not v.size:
        return {"p50": None, "p99": None, "mean": None, "n": 0}
    p50, p99 = np.percentile(v, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "mean": float(v.mean()), "n": int(v.size)}


def run_case(bundle, model, case, seconds, rate):
    """One run of the daemon with ``case``'s viewer; its figures."""
    port = free_port()
    cfg = load_config(None, {"rate_hz": rate,
                             "view": None if case == "none" else f"127.0.0.1:{port}"})
    cfg.monitor.summary_every_s = 0
    d = Daemon(cfg, bundle, model, source=SyntheticSource(seed=3))
    pushes = []
    inner = d.pipeline.push

    def timed(chunk, arrival=None):
        t0 = time.perf_counter()
        made = inner(chunk, arrival)
        if made:
            pushes.append(1000.0 * (time.perf_counter() - t0))
        return made

    d.pipeline.push = timed  # the running pipeline's push, timed where the loop calls it
    reader = stalled = None
    if case == "reader":
        reader = subprocess.Popen([sys.executable, "-c", READER, str(port), str(seconds)],
                                  stdout=subprocess.PIPE, text=True)
    elif case == "stalled":
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", port))
        stalled.sendall(b"GET /events HTTP/1.0\r\n\r\n")
    proc = psutil.Process(os.getpid())
    c0, t0 = proc.cpu_times(), time.monotonic()
    d.run(seconds)
    c1, wall = proc.cpu_times(), time.monotonic() - t0
    read = None
    if reader is not None:
        out, _ = reader.communicate(timeout=30)
        read = int(out.strip() or 0)
    if stalled is not None:
        stalled.close()
    cpu = 100.0 * ((c1.user + c1.system) - (c0.user + c0.system)) / wall
    total = d.monitor.total_ms.values()
    return {"case": case, "predictions": int(d.monitor.predictions),
            "push_ms": _pct(pushes), "total_ms": _pct(total), "cpu_percent": cpu,
            "wall_s": wall, "overruns": int(d.monitor.overruns),
            "view_messages_sent": None if d.view is None else d.view.messages_sent,
            "view_clients_dropped": None if d.view is None else d.view.clients_dropped,
            "reader_messages": read}


def summarise(runs):
    out = {}
    for case in CASES:
        rs = [r for r in runs if r["case"] == case]
        out[case] = {
            "runs": len(rs),
            "predictions": [r["predictions"] for r in rs],
            "push_ms_p50": float(np.median([r["push_ms"]["p50"] for r in rs])),
            "push_ms_p99": float(np.median([r["push_ms"]["p99"] for r in rs])),
            "total_ms_p50": float(np.median([r["total_ms"]["p50"] for r in rs])),
            "total_ms_p99": float(np.median([r["total_ms"]["p99"] for r in rs])),
            "cpu_percent": float(np.median([r["cpu_percent"] for r in rs])),
            "view_messages_sent": [r["view_messages_sent"] for r in rs],
            "reader_messages": [r["reader_messages"] for r in rs],
        }
    return out


def report(results):
    a = results["args"]
    lines = [f"# Live view: loop cost per prediction ({a['rate']:g} Hz, {a['seconds']:g} s per "
             f"run, {a['repeat']} round(s))", "",
             f"Bundle `{a['bundle']}`; synthetic source in real time; {results['host']}.", "",
             "| viewer | predictions | push p50 ms | push p99 ms | total p50 ms | "
             "total p99 ms | CPU % | view messages |", "|---|---|---|---|---|---|---|---|"]
    for case, s in results["summary"].items():
        lines.append(f"| {case} | {', '.join(map(str, s['predictions']))} | "
                     f"{s['push_ms_p50']:.3f} | {s['push_ms_p99']:.3f} | "
                     f"{s['total_ms_p50']:.3f} | {s['total_ms_p99']:.3f} | "
                     f"{s['cpu_percent']:.1f} | "
                     f"{', '.join('-' if m is None else str(m) for m in s['view_messages_sent'])}"
                     " |")
    lines += ["", "push: `Pipeline.push` of the chunks that made a prediction; total: the "
              "daemon's `total_ms` (chunk arrival to hand write); CPU: this process (loop and "
              "view server; the reading client runs in another process).", ""]
    return "\n".join(lines)


def benchmark(args):
    out = output_dir(args.out, args.force, FILES)
    bundle = load_bundle(args.bundle)
    model = Model(bundle)
    runs = []
    for _ in range(args.repeat):
        for case in CASES:
            r = run_case(bundle, model, case, args.seconds, args.rate)
            print(f"{case:8s} {r['predictions']:5d} predictions  push p50 "
                  f"{r['push_ms']['p50'] or 0:.3f} ms p99 {r['push_ms']['p99'] or 0:.3f} ms  "
                  f"cpu {r['cpu_percent']:.1f} %")
            runs.append(r)
    results = {"args": {"bundle": str(args.bundle), "seconds": args.seconds,
                        "rate": args.rate, "repeat": args.repeat},
               "host": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
                       f"{platform.python_version()}",
               "runs": runs, "summary": summarise(runs)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "report.md").write_text(report(results))
    print(f"written {out / 'results.json'} and {out / 'report.md'}")
    return 0


def build_parser():
    p = ArgumentParser(prog=PROG, description="Loop cost per prediction without a viewer, "
                       "with a reading client and with a stalled one.")
    p.add_argument("--bundle", required=True, help="bundle directory")
    p.add_argument("--out", required=True, help="directory for results.json and report.md")
    p.add_argument("--seconds", type=positive_float, default=20.0, help="seconds per run")
    p.add_argument("--rate", type=rate_hz, default=50.0, help="predictions per second")
    p.add_argument("--repeat", type=int, default=1, help="rounds of the three cases")
    p.add_argument("--force", action="store_true", help="overwrite results in --out")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    p.set_defaults(func=benchmark)
    return p


def main(argv=None):
    logging.getLogger("edge").setLevel(logging.WARNING)
    return main_for(build_parser, PROG, argv)


if __name__ == "__main__":
    threading.current_thread().name = "benchmark"
    sys.exit(main())
