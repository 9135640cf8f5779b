// TRR Edge live view: reads /history.json once (the traces' last 30 s), then /events
// (Server-Sent Events, one JSON snapshot per message) and draws the hand(s), the joint traces
// and the device's health; a recording session (mode "record") draws the camera's image with
// the hand's landmarks, the session's counters and the joints' coverage instead of the
// model's loop. Read-only: nothing is sent back.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const TRACE_LEN = 300;      // messages kept for the joint traces (30 s at 10 Hz)
const SYSTEM_LEN = 600;     // messages kept for the temperature / frequency curves
const COLOURS = ["#5aa9ff", "#ff8a4c", "#2fb36b", "#c77dff", "#e0a526", "#4dd0e1"];
const DEFAULT_TRACES = ["Index_PIP", "Middle_PIP", "Thumb_MCP"];

// A simple hand model: finger bases on the palm (x, y), axis direction (degrees from
// straight up, clockwise), segment lengths from the palm out; the thumb starts low on the side.
const FINGERS = [
  { name: "Thumb", base: [-40, -14], dir: -55, len: [36, 30, 26] },
  { name: "Index", base: [-30, -70], dir: -9, len: [46, 28, 22] },
  { name: "Middle", base: [-10, -74], dir: -2, len: [50, 32, 24] },
  { name: "Ring", base: [10, -72], dir: 5, len: [47, 30, 22] },
  { name: "Pinky", base: [28, -64], dir: 13, len: [38, 23, 19] },
];
const OBLIQUE = 0.45;  // a three-quarter view: flexion also shows as a sideways curl
// MediaPipe's hand connections (landmark pairs), for the bones drawn over the camera image
const HAND_CONNECTIONS = [[0, 1], [1, 2], [2, 3], [3, 4], [0, 5], [5, 6], [6, 7], [7, 8],
  [5, 9], [9, 10], [10, 11], [11, 12], [9, 13], [13, 14], [14, 15], [15, 16], [13, 17],
  [0, 17], [17, 18], [18, 19], [19, 20]];
const LOW_COVERAGE = 0.5;   // a joint below this share of its range is highlighted

const el = (id) => document.getElementById(id);
let joints = [];
let history = [];   // [{t, angles}]
let system = [];    // [{t, temp, freq, throttling}]
let messages = 0;
let firstPredictions = null;
let frameShown = null;      // the tag of the camera image shown
let frameLoading = false;

function make(tag, attrs, parent) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

// 2D forward kinematics: flexion = 180 - interior angle at each joint; each finger is a chain
// in its own plane, projected onto the page: along the finger's axis by the cosine of the
// summed flexion (a fist folds the fingers back over the palm), across it by OBLIQUE times
// its sine (a three-quarter view, so a curl stays visible).
function fingerPoints(finger, interior) {
  const pts = [finger.base.slice()];
  const a = (finger.dir * Math.PI) / 180;
  const ux = Math.sin(a), uy = -Math.cos(a);
  let flex = 0, [x, y] = finger.base;
  for (let i = 0; i < 3; i++) {
    flex += (180 - interior[i]) * Math.PI / 180;
    const along = finger.len[i] * Math.cos(flex);
    const across = OBLIQUE * finger.len[i] * Math.sin(flex);
    x += ux * along - uy * across; y += uy * along + ux * across;
    pts.push([x, y]);
  }
  return pts;
}

function flexColour(interior) {
  const f = Math.max(0, Math.min(1, (180 - interior) / 110));
  return `hsl(${140 - 140 * f}, 70%, 55%)`;
}

function drawHand(svg, angles, present, none = "no angles yet") {
  svg.textContent = "";
  if (!angles) {
    make("text", { x: -60, y: -60, fill: "#8a94a3" }, svg).textContent = none;
    svg.setAttribute("data-angles", "");
    svg.setAttribute("data-present-angles", "");
    return;
  }
  make("path", { class: "palm", d: "M-40,-76 L40,-68 L44,14 Q0,34 -44,14 Z" }, svg);
  FINGERS.forEach((finger, k) => {
    const interior = angles.slice(3 * k, 3 * k + 3);
    const pts = fingerPoints(finger, interior);
    make("polyline", { class: "bone", points: pts.map((p) => p.join(",")).join(" ") }, svg);
    pts.slice(0, 3).forEach((p, i) => {
      make("circle", { class: "joint", cx: p[0], cy: p[1], r: 5.5, fill: flexColour(interior[i]),
        "data-joint": joints[3 * k + i] || "", "data-angle": interior[i].toFixed(1) }, svg);
    });
  });
  svg.setAttribute("data-angles", angles.map((a) => a.toFixed(1)).join(","));
  drawPresent(svg, present);
}

// The pose the hand reports (hands.present), drawn over the commanded one in another colour;
// a finger with a joint the hand does not report (null) is left out.
function drawPresent(svg, present) {
  if (!present) {
    svg.setAttribute("data-present-angles", "");
    return;
  }
  let fingers = 0;
  FINGERS.forEach((finger, k) => {
    const interior = present.slice(3 * k, 3 * k + 3);
    if (interior.length < 3 || interior.some((a) => a === null)) return;
    const pts = fingerPoints(finger, interior);
    make("polyline", { class: "present", "data-finger": finger.name,
      points: pts.map((p) => p.join(",")).join(" ") }, svg);
    fingers += 1;
  });
  svg.setAttribute("data-present-fingers", fingers);
  svg.setAttribute("data-present-angles",
    present.map((a) => (a === null ? "" : a.toFixed(1))).join(","));
}

// What the hand says about itself (the snapshot's "hand"); null: it tells nothing.
function drawHandStatus(s) {
  const line = el("hand-status");
  line.hidden = !("hand" in s);
  const h = s.hand;
  el("present-legend").hidden = !(s.hands && s.hands.present);
  if (!h) {
    line.textContent = "hand: reports nothing about itself (no hand, or protocol 1)";
    line.setAttribute("data-answering", "");
    line.setAttribute("data-state", "");
    return;
  }
  const proto = h.protocol === "dynamixel" ? "Dynamixel" : `protocol ${h.protocol ?? "?"}`;
  const parts = [h.answering === true ? "answering" : h.answering === false ? "NOT ANSWERING"
    : "answers unknown"];
  if (h.connected === false) parts.push("disconnected");
  if (h.state) parts.push(`state ${h.state}`);
  if (h.last_answer_age_s !== null && h.last_answer_age_s !== undefined) {
    parts.push(`last answer ${fmt(h.last_answer_age_s, 2)} s ago`);
  }
  parts.push(`${h.unanswered ?? 0} unanswered, ${h.answer_timeouts ?? 0} timeouts`);
  line.textContent = `hand (${proto}): ${parts.join(", ")}`;
  line.setAttribute("data-answering", String(h.answering));
  line.setAttribute("data-state", h.state ?? "");
}

function setupJoints(names) {
  joints = names;
  const sel = el("trace-joints");
  sel.textContent = "";
  names.forEach((n) => {
    const o = document.createElement("option");
    o.value = n; o.textContent = n; o.selected = DEFAULT_TRACES.includes(n);
    sel.appendChild(o);
  });
  sel.addEventListener("change", drawTraces);
}

// 0..180 degrees onto the traces' height (180: 22 units below the top, so its label fits)
function traceY(v) { return 172 - (v / 180) * 150; }

function drawTraces() {
  const svg = el("traces");
  svg.textContent = "";
  for (const v of [0, 90, 180]) {
    const y = traceY(v);
    make("line", { class: "grid", x1: 0, x2: 600, y1: y, y2: y }, svg);
    make("text", { x: 2, y: y - 3 }, svg).textContent = `${v}°`;
  }
  const chosen = [...el("trace-joints").selectedOptions].map((o) => o.value);
  const legend = el("trace-legend");
  legend.textContent = "";
  chosen.forEach((name, c) => {
    const j = joints.indexOf(name);
    const colour = COLOURS[c % COLOURS.length];
    const off = TRACE_LEN - history.length;  // the newest at the right edge
    const pts = history.map((h, i) => `${((off + i) / (TRACE_LEN - 1)) * 600},${
      traceY(h.angles[j])}`);
    make("polyline", { points: pts.join(" "), stroke: colour, "data-joint": name }, svg);
    const s = document.createElement("span");
    s.style.color = colour; s.textContent = name;
    legend.appendChild(s);
  });
}

function drawSystem() {
  const svg = el("system");
  svg.textContent = "";
  const x = (i) => ((SYSTEM_LEN - system.length + i) / (SYSTEM_LEN - 1)) * 600;
  system.forEach((s, i) => {
    if (s.throttling) make("rect", { class: "throttled", x: x(i), y: 0, width: 600 / SYSTEM_LEN + 0.5,
      height: 140 }, svg);
  });
  const temps = system.filter((s) => s.temp !== null);
  const freqs = system.filter((s) => s.freq !== null);
  if (!temps.length && !freqs.length) {
    make("text", { x: 200, y: 70 }, svg).textContent = "temperature and frequency unavailable";
  }
  // temperature 30..90 °C, frequency 0..max seen
  const fmax = Math.max(1, ...freqs.map((s) => s.freq)) * 1.1;
  const tpts = system.map((s, i) => (s.temp === null ? null :
    `${x(i)},${130 - ((s.temp - 30) / 60) * 120}`)).filter(Boolean);
  const fpts = system.map((s, i) => (s.freq === null ? null :
    `${x(i)},${130 - (s.freq / fmax) * 120}`)).filter(Boolean);
  make("polyline", { points: tpts.join(" "), stroke: "var(--temp)", id: "temp-curve" }, svg);
  make("polyline", { points: fpts.join(" "), stroke: "var(--freq)", id: "freq-curve" }, svg);
}

function fmt(v, digits = 2) { return v === null || v === undefined ? "-" : v.toFixed(digits); }

function setCount(id, v) { const n = el(id); n.textContent = v; n.setAttribute("data-value", v); }

function update(s) {
  messages += 1;
  document.body.setAttribute("data-messages", messages);
  document.body.setAttribute("data-mode", s.mode || "");
  if (!joints.length && s.joints) setupJoints(s.joints);
  el("mode").textContent = s.mode === "record" ? "recording session" : "live view";
  const hands = s.hands || {};
  for (const name of ["camera", "model"]) {
    const fig = document.querySelector(`figure[data-hand="${name}"]`);
    fig.hidden = !(name in hands);
    if (name in hands) {
      drawHand(el(`hand-${name}`), hands[name], name === "model" ? hands.present : null,
        s.mode === "record" && s.frames ? "no hand now" : undefined);
    }
  }
  drawHandStatus(s);
  const main = hands.model || hands.camera;
  if (main) {
    history.push({ angles: main });
    if (history.length > TRACE_LEN) history.shift();
  }
  drawTraces();
  const badge = el("stream-state");
  badge.textContent = s.stream; badge.setAttribute("data-state", s.stream);
  if (s.mode === "record") updateRecord(s); else updateRun(s);
}

// The daemon's loop: predictions, latency, the device's health.
function updateRun(s) {
  if (firstPredictions === null) {
    firstPredictions = s.predictions;
    document.body.setAttribute("data-first-predictions", s.predictions);
  }
  setCount("predictions", s.predictions);
  el("pred-per-s").textContent = fmt(s.pred_per_s, 1);
  setCount("overruns", s.overruns ?? "-");
  el("dropped").textContent = s.dropped ?? "-";
  el("skipped-windows").textContent = s.skipped_windows ?? "-";
  el("artifact-windows").textContent = s.artifact_windows ?? "-";
  el("stalls").textContent = s.stalls === undefined ? "-" : `${s.stalls} / ${s.reconnects}`;
  el("sink-errors").textContent = s.sink_errors ?? "-";
  el("adapt").textContent = s.adapt ?? "-";
  el("learn").textContent = s.learn ? `${s.learn.deployed} deployed, ${s.learn.rejected} ` +
    `rejected, ${s.learn.rolled_back} rolled back` : "-";
  const toWearer = { adapted: "adapted to the wearer", off: "not adapting (adapt.seconds 0)" };
  el("model-kind").textContent = s.population ? `population (${s.population} people): ` +
    (toWearer[s.adapt] ?? "adapting to the wearer") : (s.mode === "run" ? "personal" : "-");
  el("source").textContent = s.source ?? "-";
  el("labels").textContent = s.labels ? s.labels.status.replace(/^labels /, "") :
    (s.mode === "run" ? "off (labels.source)" : "-");
  el("cpu").textContent = s.cpu_percent === undefined ? "-" : `${fmt(s.cpu_percent, 0)} %`;
  for (const stage of ["features", "inference", "total"]) {
    const l = (s.latency || {})[stage] || {};
    el(`lat-${stage}-p50`).textContent = fmt(l.p50);
    el(`lat-${stage}-p99`).textContent = fmt(l.p99);
  }
  el("budget").textContent = s.budget_ms ? `budget ${fmt(s.budget_ms, 0)} ms per prediction` +
    ` at ${fmt(s.rate_hz, 0)} Hz` : "";
  const sys = s.system || {};
  system.push({ temp: sys.temp_c ?? null, freq: sys.freq_mhz ?? null, throttling: !!sys.throttling });
  if (system.length > SYSTEM_LEN) system.shift();
  drawSystem();
  el("temp").textContent = sys.temp_c == null ? "unavailable" : `${fmt(sys.temp_c, 1)} °C`;
  el("freq").textContent = sys.freq_mhz == null ? "unavailable" : `${fmt(sys.freq_mhz, 0)} MHz`;
  el("throttle").textContent = `throttling: ${sys.throttle_text ?? "-"}`;
  el("throttle").className = sys.throttling ? "c-throttle" : "muted";
  const banner = el("banner");
  banner.setAttribute("data-safe", String(!!s.safe_pose));
  banner.setAttribute("data-stale", String(!!s.stale));
  document.body.setAttribute("data-safe", String(!!s.safe_pose));
  banner.textContent = s.safe_pose ? `HAND IN SAFE POSE (stream: ${s.stream})`
    : s.stale ? `STREAM ${String(s.stream).toUpperCase()}: angles are not fresh`
      : "streaming: the hand follows the model";
}

function secs(v) { return v === null || v === undefined ? "-" : `${Math.round(v)} s`; }

// A recording session: no model runs; the camera, the counters and the coverage.
function updateRecord(s) {
  drawFrame(s.frame);
  const after = s.stage && s.stage !== "recording";  // the EMG is complete
  const left = after ? `, ${s.stage}` : s.left_s === null || s.left_s === undefined ? ""
    : `, ${secs(s.left_s)} left`;
  el("rec-time").textContent = s.seconds ? `${secs(s.elapsed_s)} of ${secs(s.seconds)}${left}`
    : secs(s.elapsed_s) + (after ? `, ${s.stage}` : "");
  const share = s.hand_share === null || s.hand_share === undefined ? "-"
    : `${Math.round(100 * s.hand_share)} %`;
  const found = el("hand-found");
  found.textContent = `${s.frames_with_hand} of ${s.frames} frames (${share})`;
  found.setAttribute("data-value", s.frames_with_hand);
  setCount("emg-samples", s.emg_samples);
  setCount("packets-lost", s.packets_lost);
  el("camera-fps").textContent = s.camera_fps === null || s.camera_fps === undefined ? "-"
    : `${fmt(s.camera_fps, 1)} fps`;
  el("rec-source").textContent = s.source ?? "-";
  drawCoverage(s.coverage);
  const banner = el("banner");
  banner.setAttribute("data-safe", String(!!s.safe_pose));
  banner.setAttribute("data-stale", String(!!s.stale));
  document.body.setAttribute("data-safe", String(!!s.safe_pose));
  const time = s.seconds ? `${secs(s.elapsed_s)} of ${secs(s.seconds)}` : secs(s.elapsed_s);
  banner.textContent = after ? `EMG complete (${time}): ${s.stage}`
    : s.stream !== "streaming" ? `NO EMG YET from ${s.source ?? "the source"}`
    : !s.hands || !s.hands.camera ? "NO HAND IN VIEW: show the whole hand to the camera"
      : `recording ${time}: the camera sees the hand`;
}

// The camera image the snapshot names, with its landmarks: the image is fetched when the tag
// changes and the previous one has loaded, and the points drawn are that image's own.
function drawFrame(frame) {
  el("no-frame").hidden = !!frame;
  if (!frame || frame.tag === frameShown || frameLoading) return;
  frameLoading = true;
  const img = el("frame");
  img.onload = () => {
    frameLoading = false;
    frameShown = frame.tag;
    img.hidden = false;
    el("frame-caption").textContent = frame.points ? "hand found" : "no hand in this frame";
    drawLandmarks(frame);
  };
  img.onerror = () => { frameLoading = false; };
  img.src = `/frame.jpg?f=${encodeURIComponent(frame.tag)}`;
}

function drawLandmarks(frame) {
  const svg = el("landmarks");
  svg.textContent = "";
  const [w, h] = frame.size;
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.setAttribute("preserveAspectRatio", "none");
  svg.setAttribute("data-tag", frame.tag);
  const pts = frame.points || [];
  const xy = pts.map(([x, y]) => [x * w, y * h]);
  const r = Math.max(w, h) / 110;
  for (const [a, b] of HAND_CONNECTIONS) {
    if (!xy[a] || !xy[b]) continue;
    make("line", { class: "lm-bone", x1: xy[a][0], y1: xy[a][1], x2: xy[b][0], y2: xy[b][1],
      "stroke-width": r * 0.7 }, svg);
  }
  xy.forEach(([x, y], i) => {
    make("circle", { class: "lm-point", cx: x, cy: y, r, "stroke-width": r * 0.3,
      "data-landmark": i }, svg);
  });
  svg.setAttribute("data-points", xy.length);
}

// Each joint's share of its expected range seen so far, lowest first; the lowest are named.
function drawCoverage(cov) {
  const box = el("coverage");
  box.textContent = "";
  if (!cov) return;
  const rows = joints.map((name, j) => ({ name, share: cov.share[j], range: cov.range[j] }));
  rows.sort((a, b) => a.share - b.share);
  for (const row of rows) {
    const low = row.share < LOW_COVERAGE;
    const div = document.createElement("div");
    div.className = "cov-row";
    div.setAttribute("data-joint", row.name);
    div.setAttribute("data-share", row.share.toFixed(2));
    div.setAttribute("data-low", String(low));
    div.title = `${row.name}: expected ${row.range[0]}–${row.range[1]}°`;
    const name = document.createElement("span");
    name.className = "cov-name"; name.textContent = row.name;
    const bar = document.createElement("span");
    bar.className = "cov-bar";
    const fill = document.createElement("span");
    fill.className = "cov-fill"; fill.style.width = `${Math.round(100 * row.share)}%`;
    bar.appendChild(fill);
    const pct = document.createElement("span");
    pct.className = "cov-pct"; pct.textContent = `${Math.round(100 * row.share)} %`;
    div.append(name, bar, pct);
    box.appendChild(div);
  }
  const total = el("coverage-total");
  total.textContent = `${Math.round(100 * cov.total)} % of the joints' ranges seen`;
  total.setAttribute("data-value", cov.total.toFixed(3));
  const lowest = rows.filter((r) => r.share < 1).slice(0, 3);
  const hint = el("coverage-hint");
  hint.textContent = lowest.length ? `move more: ${lowest.map((r) =>
    `${r.name} ${Math.round(100 * r.share)} %`).join(", ")}` : "every joint's range seen";
  hint.setAttribute("data-low", String(lowest.some((r) => r.share < LOW_COVERAGE)));
  el("coverage-note").textContent = `share of ${cov.bins} bins of each joint's expected range ` +
    `visited by at least ${cov.min_frames} frames with a hand`;
}

// The traces' last 30 s, kept by the server, so they do not start empty.
async function loadHistory() {
  try {
    const r = await fetch("/history.json", { cache: "no-store" });
    const h = await r.json();
    for (const a of h.angles || []) history.push({ angles: a });
    while (history.length > TRACE_LEN) history.shift();
    document.body.setAttribute("data-history", history.length);
  } catch (e) {
    document.body.setAttribute("data-history", "failed");
  }
}

// EventSource reconnects by itself when a stream ends (the server ends one that has been open
// a while when all stream slots are taken); a refused stream (503) closes it for good, so the
// page opens a new one a little later.
function connect() {
  const es = new EventSource("/events");
  es.onopen = () => { el("link-state").textContent = "view: live"; };
  es.onmessage = (e) => update(JSON.parse(e.data));
  es.onerror = () => {
    el("link-state").textContent = "view: reconnecting";
    if (es.readyState === EventSource.CLOSED) setTimeout(connect, 2000);
  };
}

loadHistory().then(connect);
