"""``report.md`` of the floor benchmark, written from its ``results.json`` alone.

Owns the report's layout: one section per phase (features and the profile of our step,
inference, the daemon, the compute floor) and the notes; :func:`markdown` reads nothing but
the results dict, so a report can be rewritten from a saved ``results.json``.
"""

from benchmarks.floor.daemon import WATCHED_MODULES
from benchmarks.floor.features import SLEEP_S


def _ms(s, key="p50"):
    return "–" if not s or s.get(key) is None else f"{s[key]:.3f}"


def _pct(v):
    return "–" if v is None else f"{v:.1f} %"


def _mb(v):
    return "–" if v is None else f"{v:.0f} MB"


def _loads(pair):
    return " → ".join(f"{p[0]:.1f}" for p in pair if p)


def _header(res):
    """The title and the line saying where, when and at what load the run was made."""
    m = res["machine"]
    return [
        "# The device path against its compute floor",
        "",
        f"`{res['command']}` on {m['cpu']} ({m['cores']} cores, {m['arch']}), "
        f"{res['created']}; commit {res['source'].get('commit') or '?'}"
        f"{' with edge/ modified' if res['source'].get('edge_modified') else ''}. Load "
        f"average (1 min) at the start {m['load_average_start'][0]:.2f}, at the end "
        f"{m['load_average_end'][0]:.2f}: the machine may be shared, and every figure below "
        "says the load it was measured at.",
        "",
    ]


def _features(res, f):
    """The lines of features: the three conditions per path, the load, the speed-ups."""
    la = f["load_average"]
    lines = [
        "## Features: one 50-sample hop → one window",
        "",
        f"{f['configuration']}. Time of one `push` per window, milliseconds. *Alone*: "
        f"blocks of {res['config']['hops']} hops of one path, {res['config']['rounds']} "
        "rounds; *interleaved*: a step of the authors' loop before each of our hops; "
        f"*after a sleep*: {SLEEP_S * 1000:g} ms of sleep before each hop.",
        "",
        "| path | alone p50 | alone p99 | interleaved p50 | interleaved p99 | after a sleep "
        "p50 |",
        "|---|---|---|---|---|---|",
    ]
    for name in f["alone"]:
        a, i, s = f["alone"][name], f["interleaved"].get(name), f["after_sleep"].get(name)
        lines.append(f"| {f['labels'].get(name, name)} | {_ms(a)} | {_ms(a, 'p99')} | "
                     f"{_ms(i)} | {_ms(i, 'p99')} | {_ms(s)} |")
    lines += ["", f"Load average: alone {la['alone'][0]:.1f}, interleaved "
              f"{la['interleaved'][0]:.1f}, after a sleep {la['after_sleep'][0]:.1f}, end "
              f"{la['end'][0]:.1f}.", ""]
    for line in f.get("speedups", []):
        lines.append(f"- {line}")
    lines.append("")
    return lines


def _profile(res, p):
    """The lines of the profile of our step: the functions with the most own time."""
    lines = [
        "### What remains (cProfile of our step)",
        "",
        f"{p['ms_per_step_profiled']:.3f} ms per step under the profiler (its own "
        "overhead included); own time per step. numpy's compiled calls count in the "
        "Python function that makes them.",
        "",
        "| function | calls/step | own ms/step | share |",
        "|---|---|---|---|",
    ]
    for r in p["top"][:10]:
        lines.append(f"| `{r['function']}` | {r['calls_per_step']:.1f} | "
                     f"{r['own_ms_per_step']:.4f} | {100 * r['share']:.0f} % |")
    lines.append("")
    return lines


def _inference(res, inf):
    """The lines of inference: every variant, the device's model per condition, int8."""
    lines = [
        "## Inference: one (10, F) sequence",
        "",
        f"Alternating blocks of {res['config']['inference_runs']} runs per variant, "
        f"{res['config']['rounds']} rounds; load average "
        f"{_loads(inf['load_average'])}.",
        "",
        "| variant | what | p50 ms | p99 ms |",
        "|---|---|---|---|",
    ]
    for name, v in inf["variants"].items():
        lines.append(f"| {name} | {v['what']} | {_ms(v)} | {_ms(v, 'p99')} |")
    lines += ["", "The device's model under the conditions of the daemon:", "",
              "| condition | p50 ms | p99 ms |", "|---|---|---|"]
    for name, v in inf["conditions"].items():
        lines.append(f"| {name} | {_ms(v)} | {_ms(v, 'p99')} |")
    if inf.get("int8"):
        q = inf["int8"]
        lines += ["", f"int8 against the float model on {q['sequences']} sequences of a "
                  f"synthetic recording: mean |Δ| {q['mean_abs_deg']:.3f}°, p99 "
                  f"{q['p99_abs_deg']:.3f}°, max {q['max_abs_deg']:.3f}°."]
    lines.append("")
    return lines


def _daemon(res, d):
    """The lines of the daemon runs, the sources and the pipeline alone, the imports."""
    lines = [
        "## The daemon",
        "",
        "`trr-edge run --hand none --telemetry FILE` as a subprocess, not adapted "
        "(`--adapt 0`: the artifact gate on, with the bundle's statistics) or adapted "
        f"(`--adapt {d.get('adapt_s', 5):g}`, measured from a second after the switch: the "
        "steady state of the default configuration). CPU % from the first prediction on "
        "(adapted: from then on); RSS: median VmRSS then, "
        "and the peak (VmHWM); latency: telemetry `total_ms`, from the read that "
        "completes a hop to the sink write; first prediction: from the process start, and "
        f"what it takes beyond the {d['context_s']:.1f} s of signal the first sequence "
        "needs.",
        "",
        "| source | rate | adaptation | code | predictions/s | CPU | RSS | peak RSS | "
        "latency p50 | p99 | features p50 | inference p50 | first prediction | overhead | "
        "load |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in d["runs"]:
        lines.append(
            f"| {r['source']} | {r['rate_hz']:g} Hz | {r.get('adaptation', '-')} | "
            f"{r['code']} | {r['predictions'] / r['seconds']:.1f} | {_pct(r['cpu_percent'])} "
            f"| {_mb(r['rss_mb'])} | {_mb(r['peak_rss_mb'])} | {_ms(r['total_ms'])} | "
            f"{_ms(r['total_ms'], 'p99')} | {_ms(r['features_ms'])} | "
            f"{_ms(r['inference_ms'])} | {r['first_prediction_s']:.2f} s | "
            f"{r['first_prediction_overhead_s']:.2f} s | {_loads(r['load_average'])} |")
    if d.get("paced_pipeline"):
        lines += ["", "The pipeline alone, paced as the daemon is (sleep until the next "
                  "step is due, push it: every prediction after a sleep; features, model "
                  "and guard with the default stream and gate options, no source, sink or "
                  "telemetry), in a subprocess per tree:", "",
                  "| rate | adaptation | code | CPU | CPU per prediction |",
                  "|---|---|---|---|---|"]
        lines += [f"| {p['rate_hz']:g} Hz | {p.get('adaptation', '-')} | "
                  f"{p.get('code', 'ours')} | {p['cpu_percent']:.1f} % | "
                  f"{p['ms_per_prediction']:.3f} ms |" for p in d["paced_pipeline"]]
    if d.get("source_alone_cpu_percent"):
        lines += ["", "The sources alone, read in real time: " + ", ".join(
            f"{k} {v:.1f} %" for k, v in d["source_alone_cpu_percent"].items()) + "."]
    lines += ["", "Imported at the first prediction (of the heavy or workstation modules: "
              f"{', '.join(WATCHED_MODULES)}):", "",
              "| source | rate | adaptation | code | modules | RSS then | of those, imported |",
              "|---|---|---|---|---|---|---|"]
    for r in d["runs"]:
        v = r["at_first_prediction"]
        lines.append(f"| {r['source']} | {r['rate_hz']:g} Hz | {r.get('adaptation', '-')} | "
                     f"{r['code']} | {v['modules']} "
                     f"| {_mb(v['rss_mb'])} | {', '.join(v['watched_present']) or 'none'} |")
    lines.append("")
    return lines


def _floor(res, fl):
    """The lines of the compute floor: FLOPs by stage, the rates, the distance."""
    e = fl["estimate"]
    lines = [
        "## The compute floor",
        "",
        f"Single-core matrix product here: {fl['rates']['float64']:.1f} GFLOP/s "
        f"(float64), {fl['rates']['float32']:.1f} GFLOP/s (float32).",
        "",
        "| stage | FLOPs per prediction |",
        "|---|---|",
    ]
    for k, v in fl["features"].items():
        if k != "total":
            lines.append(f"| features: {k} | {v:,} |")
    lines.append(f"| **features** | **{fl['features']['total']:,}** |")
    for k, v in fl["model"].items():
        if k != "total" and v:
            lines.append(f"| model: {k} | {v:,} |")
    lines.append(f"| **model** | **{fl['model']['total']:,}** |")
    lines += [
        "",
        f"Floor: features {e['features_floor_ms'] * 1000:.1f} µs (float64 rate), model "
        f"{e['inference_floor_ms']:.3f} ms (float32 rate), "
        f"{e['floor_ms']:.3f} ms per prediction. Measured here (p50, alone and warm): "
        f"features {_ms({'p50': e['features_measured_ms']})} ms "
        f"(×{e['features_times_floor'] or float('nan'):.0f} the floor), inference "
        f"{_ms({'p50': e['inference_measured_ms']})} ms "
        f"(×{e['inference_times_floor'] or float('nan'):.1f})"
        + (f"; together ×{e['times_floor']:.1f}." if e.get("times_floor") else "."),
        "",
    ]
    return lines


def _notes(res):
    """The lines of the notes: what was skipped and why, what else to know."""
    if not (res["skipped"] or res["notes"]):
        return []
    lines = ["## Notes", ""]
    lines += [f"- skipped: {v}" for v in res["skipped"].values()]
    lines += [f"- {n}" for n in res["notes"]]
    lines.append("")
    return lines


def markdown(res):
    """The report of one run: ``res`` is what ``results.json`` holds."""
    lines = _header(res)
    for key, section in (("features", _features), ("profile", _profile),
                         ("inference", _inference), ("daemon", _daemon), ("floor", _floor)):
        if res.get(key):
            lines += section(res, res[key])
    return "\n".join(lines + _notes(res))
