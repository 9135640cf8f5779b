"""The benchmark's report: speed-ups, the Markdown table beside the paper's, and the plots."""

import csv
import logging
from pathlib import Path

log = logging.getLogger(__name__)

# The paper's Table "Average angle inference time with a RaspberryPi 5 on 500 samples from
# our dataset" (time per sample, mean ± std in ms; feature extraction excludes the initial
# band-pass filter; TRR and the MLP in TensorFlow, vemg2pose in PyTorch).
PAPER_PI5 = {
    "trr": {"feature_ms": {"mean": 42.0, "std": 14.0}, "inference_ms": {"mean": 105.0,
                                                                         "std": 23.0}},
    "trr-simplified": {"feature_ms": {"mean": 1.5, "std": 0.5},
                       "inference_ms": {"mean": 107.0, "std": 24.0}},
    "mlp-tdf": {"feature_ms": {"mean": 0.7, "std": 0.2}, "inference_ms": {"mean": 89.0,
                                                                          "std": 21.0}},
    "vemg2pose": {"feature_ms": None, "inference_ms": {"mean": 919.0, "std": 42.0}},
}
TITLES = {"trr": "TRR (3 bands)", "trr-simplified": "TRR simplified (1 band)",
          "mlp-tdf": "MLP on TDF", "crnn-raw": "CRNN on raw EMG",
          "crnn-envelope": "CRNN on the envelope", "vemg2pose": "vemg2pose-style"}
NO_SENSOR = "no CPU temperature sensor on this machine: no temperature curve is drawn"


def speedups(ours, authors):
    """Ratios authors' loop / ours of the mean (and median) time per sample.

    Parameters
    ----------
    ours, authors : dict
        Summaries with ``feature_ms`` and ``inference_ms`` (``mean``, ``p50``).

    Returns
    -------
    dict
        ``features`` (mean feature time), ``total`` (mean feature + inference time) and
        ``features_p50`` (median feature time).
    """
    f_o, f_a = ours["feature_ms"], authors["feature_ms"]
    i_o, i_a = ours["inference_ms"], authors["inference_ms"]
    return {
        "features": f_a["mean"] / f_o["mean"],
        "total": (f_a["mean"] + i_a["mean"]) / (f_o["mean"] + i_o["mean"]),
        "features_p50": f_a["p50"] / f_o["p50"],
    }


def ms(v, unit=True):
    """A millisecond figure with a precision that suits its size."""
    if v is None:
        return "–"
    text = f"{v:.3f}" if v < 1 else f"{v:.2f}" if v < 10 else f"{v:.1f}" if v < 100 else \
        f"{v:.0f}"
    return text + (" ms" if unit else "")


def pm(s):
    """``mean ± std ms`` of a summary (or of the paper's figures)."""
    if not s or s.get("mean") is None:
        return "–"
    return f"{ms(s['mean'], False)} ± {ms(s['std'], False)} ms"


def _pyplot():
    # optional: the bench extra; without it the plots are skipped and the rest is written
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def temperature_figure(runs, name):
    """CPU temperature (and the benchmark's CPU%) over time of one model's sustained runs.

    Parameters
    ----------
    runs : dict
        ``{"10hz": samples, "max": samples}``, each a list of per-second dicts with
        ``t_s``, ``temp_c`` (None without a sensor) and ``cpu_percent``.
    name : str

    Returns
    -------
    matplotlib.figure.Figure
    """
    plt = _pyplot()
    fig, (ax_t, ax_c) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True,
                                     gridspec_kw={"height_ratios": [2, 1]})
    labels = {"10hz": "10 Hz", "max": "as fast as possible"}
    any_temp = False
    for key, samples in runs.items():
        t = [s["t_s"] for s in samples]
        temps = [s["temp_c"] for s in samples]
        if any(v is not None for v in temps):
            any_temp = True
            ax_t.plot(t, [float("nan") if v is None else v for v in temps], label=labels[key])
        ax_c.plot(t, [s["cpu_percent"] for s in samples], label=labels[key])
    if any_temp:
        ax_t.axhline(80, color="tab:orange", ls="--", lw=1, label="soft throttling (80 °C)")
        ax_t.axhline(85, color="tab:red", ls="--", lw=1, label="hard throttling (85 °C)")
        ax_t.legend(loc="lower right", fontsize=8)
    else:
        ax_t.text(0.5, 0.5, NO_SENSOR.replace(": ", ":\n"), ha="center", va="center",
                  transform=ax_t.transAxes, fontsize=10, wrap=True)
        ax_t.set_yticks([])
    ax_t.set_ylabel("CPU temperature (°C)")
    ax_t.set_title(f"{TITLES.get(name, name)}: sustained runs of our path")
    ax_c.set_ylabel("CPU % (this process)")
    ax_c.set_xlabel("time (s)")
    ax_c.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def temperature_png(runs, name, path):
    plt = _pyplot()
    fig = temperature_figure(runs, name)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def latency_png(daemon, out):
    """Histogram of the daemon's end-to-end latency at each rate, from its latency CSVs."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for key in daemon:
        path = Path(out) / f"daemon_{key}_latency.csv"
        if not path.exists():
            continue
        with open(path) as f:
            v = [float(r["total_ms"]) for r in csv.DictReader(f)]
        if v:
            ax.hist(v, bins=60, alpha=0.6, label=f"{key.replace('hz', ' Hz')} ({len(v)} "
                    "predictions)")
    ax.set_xlabel("hop arrival → sink write (ms)")
    ax.set_ylabel("predictions")
    ax.set_yscale("log")
    ax.set_title("trr-edge run: end-to-end latency")
    ax.legend()
    fig.tight_layout()
    fig.savefig(Path(out) / "daemon_latency.png", dpi=80)
    plt.close(fig)


def _machine_line(m):
    label = m.get("board") or m["cpu"]
    pi = "a Raspberry Pi" if m.get("is_raspberry_pi") else "not a Raspberry Pi"
    return (f"{label} ({m['arch']}, {m['cores']} logical cores, {pi}); {m['os']}; Python "
            f"{m['python']}; onnxruntime {m['onnxruntime']}; load average "
            f"{m['load_average_start'][0]:.2f} at the start, "
            f"{m.get('load_average_end', [float('nan')])[0]:.2f} at the end")


def markdown(r):
    """The report: tables of this run beside the paper's Pi 5 figures."""
    m = r["machine"]
    here = "this machine" if not m.get("is_raspberry_pi") else "this Pi"
    arch = m["arch"]
    cfg = r["config"]
    out = ["# Benchmark report", "",
           f"Run {r['created']}: `{r['command']}`", "",
           f"Machine: {_machine_line(m)}.", "",
           f"Code: commit {(r.get('source') or {}).get('commit') or 'unknown'}"
           + (" with local changes in edge/" if (r.get("source") or {}).get("edge_modified")
              else "") + ".", "",
           f"## Per sample ({cfg['samples']} predictions, one hop of {cfg['hop']} samples each)",
           "",
           f"Feature extraction and inference time per sample, mean ± std; {here} "
           f"({arch}) beside the paper's Raspberry Pi 5. Both of our columns and the "
           "authors' loop run the same ONNX model in the same ONNX Runtime session settings, "
           "interleaved hop by hop on the same recording.", "",
           f"| Model | weights | features, ours ({arch}) | features, authors' loop ({arch}) "
           f"| speed-up, features | inference ({arch}) | speed-up, features + inference "
           "| features, paper (Pi 5) | inference, paper (Pi 5, TensorFlow) |",
           "|---|---|---|---|---|---|---|---|---|"]
    for name, row in r["models"].items():
        a = r["authors_loop"].get(name)
        sp = r["speedup"].get(name)
        paper = r["paper_pi5"].get(name, {})
        sp_f = f"×{sp['features']:.0f}" if sp else "–"
        sp_t = f"×{sp['total']:.1f}" if sp else "–"
        out.append(
            f"| {TITLES.get(name, name)} | {row['weights']} | {pm(row['feature_ms'])} | "
            f"{pm(a['feature_ms']) if a else 'skipped'} | {sp_f} | {pm(row['inference_ms'])} "
            f"| {sp_t} | {pm(paper.get('feature_ms'))} | {pm(paper.get('inference_ms'))} |")
    out += ["", "Percentiles (ms):", "",
            "| Model | path | features p50 | features p99 | inference p50 | inference p99 | "
            "hop → angles p50 | hop → angles p99 | overruns of 100 ms |",
            "|---|---|---|---|---|---|---|---|---|"]
    for name, row in r["models"].items():
        for label, s in (("ours", row), ("authors' loop", r["authors_loop"].get(name))):
            if not s:
                continue
            out.append(f"| {TITLES.get(name, name)} | {label} | {ms(s['feature_ms']['p50'])} | "
                       f"{ms(s['feature_ms']['p99'])} | {ms(s['inference_ms']['p50'])} | "
                       f"{ms(s['inference_ms']['p99'])} | {ms(s['total_ms']['p50'])} | "
                       f"{ms(s['total_ms']['p99'])} | {s['overruns']} |")
    if r["authors_loop"]:
        out += ["", "Where the authors' loop spends its feature time (mean ms per step):", "",
                "| Model | re-filter 750 samples | scale + covariances | tangent vectors | "
                "the same stateless step with our vectorised batch core (no pyriemann) |",
                "|---|---|---|---|---|"]
        for name, a in r["authors_loop"].items():
            b = a["breakdown_ms"]
            second = b.get("covariance", b.get("tdf"))
            vec = r["profile"].get(name, {}).get("stateless_vectorised_ms")
            out.append(f"| {TITLES.get(name, name)} | {ms(b['filter']['mean'])} | "
                       f"{ms(second['mean'])}{'' if 'covariance' in b else ' (TDF)'} | "
                       f"{ms(b['tangent']['mean']) if 'tangent' in b else '–'} | "
                       f"{pm(vec) if vec else '–'} |")
    if r["profile"]:
        out += ["", "## Where our feature time goes (cProfile, own time per step)", ""]
        for name, p in r["profile"].items():
            ours = p["ours"]
            out += [f"**{TITLES.get(name, name)}**, our streaming features: "
                    f"{ms(ours['ms_per_step_profiled'])} per step under the profiler "
                    f"({ours['steps']} steps).", "",
                    "| function | calls/step | own ms/step | share |", "|---|---|---|---|"]
            for t in ours["top"][:10]:
                out.append(f"| `{t['function']}` | {t['calls_per_step']:.0f} | "
                           f"{t['own_ms_per_step']:.4f} | {100 * t['share']:.0f} % |")
            if "authors" in p:
                a = p["authors"]
                out += ["", f"Authors' loop, same model: {ms(a['ms_per_step_profiled'])} per "
                        "step under the profiler; top functions:", "",
                        "| function | calls/step | own ms/step | share |", "|---|---|---|---|"]
                for t in a["top"][:6]:
                    out.append(f"| `{t['function']}` | {t['calls_per_step']:.0f} | "
                               f"{t['own_ms_per_step']:.3f} | {100 * t['share']:.0f} % |")
            out.append("")
    if r["sustained"]:
        out += ["## Sustained runs of our path", "",
                f"{cfg['duration_s']:g} s per run; temperature, frequency, throttling and CPU% "
                "sampled every second (`sustained_<model>_<rate>.csv`, "
                "`temperature_<model>.png`).", "",
                "| Model | rate | predictions/s | features p50 | hop → angles p99 | CPU % "
                "(process) | CPU temperature start → end (max) | frequency | throttled |",
                "|---|---|---|---|---|---|---|---|---|"]
        for name, runs in r["sustained"].items():
            for key, s in runs.items():
                temp = ("not sampled" if not s.get("samples", 1) else
                        "no sensor" if not s["temperature_available"] else
                        f"{s['temp_c_start']:.1f} → {s['temp_c_end']:.1f} ({s['temp_c_max']:.1f})"
                        " °C")
                freq = ("unavailable" if s["freq_mhz_min"] is None else
                        f"{s['freq_mhz_min']:.0f}–{s['freq_mhz_max']:.0f} MHz")
                thr = "; ".join(s["throttled_seen"]) or "unavailable"
                out.append(f"| {TITLES.get(name, name)} | {'10 Hz' if key == '10hz' else 'max'} "
                           f"| {s['predictions_per_s']:.1f} | {ms(s['feature_ms']['p50'])} | "
                           f"{ms(s['total_ms']['p99'])} | {s['cpu_percent_mean']:.1f} | {temp} "
                           f"| {freq} | {thr} |")
        out.append("")
    if r["daemon"]:
        d0 = next(iter(r["daemon"].values()))
        out += ["## The daemon", "",
                f"`{d0['command']}` (and `--rate 50`), the bundle's model "
                f"({cfg['bundle_kind']}); latency is hop arrival (the source's chunk read) → "
                "sink write, from the telemetry; RSS and CPU% sampled with psutil every second "
                "(steady: once predictions flow)."
                + (f" Of that CPU%, synthesising the source's signal in-process costs about "
                   f"{r['daemon_synthetic_source_cpu_percent']:.0f} % (measured separately); "
                   "an armband would not." if r.get("daemon_synthetic_source_cpu_percent")
                   is not None else ""), "",
                "| rate | predictions | predictions/s | latency mean ± std | p50 | p99 | max | "
                "features p50 | inference p50 | peak RSS | CPU % steady | CPU % whole run |",
                "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for key, d in r["daemon"].items():
            t = d["total_ms"]
            out.append(
                f"| {key.replace('hz', ' Hz')} | {d['predictions']} | "
                f"{d['predictions_per_s'] or 0:.1f} | {pm(t)} | {ms(t['p50'])} | "
                f"{ms(t['p99'])} | {ms(t['max'])} | {ms(d['feature_ms']['p50'])} | "
                f"{ms(d['inference_ms']['p50'])} | {d['peak_rss_mb'] or 0:.0f} MB | "
                f"{d['cpu_percent_steady'] or 0:.1f} | {d['cpu_percent_whole_run'] or 0:.1f} |")
        out.append("")
    out += ["## Notes", ""]
    out += [f"- {n}" for n in r["notes"]]
    out += [f"- skipped {k}: {v}" for k, v in r["skipped"].items()]
    out += ["- The paper's feature times exclude the initial band-pass filter; ours and the "
            "authors' loop here include all filtering.",
            "- The authors' loop is a re-implementation (`benchmarks/authors_loop.py` says what "
            "it reproduces and leaves out); its inference column is our ONNX model, not their "
            "TFLite model.", ""]
    return "\n".join(out)
