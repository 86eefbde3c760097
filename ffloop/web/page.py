"""The live page: HTML, script and style, served as they are (no external assets, no CDN).

Kept as strings in a module rather than package data so that any install of ffloop serves
them. The script draws with canvas and SVG, writes text with ``textContent`` only (nothing
received is parsed as HTML), and learns of news from ``/api/events`` (Server-Sent Events,
re-connected by the browser), fetching an image only when its ``seq`` changed.
"""

from __future__ import annotations

__all__ = ["APP_JS", "FAVICON_SVG", "INDEX_HTML", "STYLE_CSS"]

INDEX_HTML = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>ffloop live</title>
<link rel="icon" href="/favicon.svg" type="image/svg+xml">
<link rel="stylesheet" href="/style.css">
<script src="/app.js" defer></script>
</head>
<body>
<header>
  <h1>ffloop</h1>
  <span id="loop" class="badge unknown">unknown</span>
  <span id="link" class="link down">connecting</span>
</header>
<main>
  <section class="numbers">
    <dl>
      <dt>iteration</dt><dd id="iteration">-</dd>
      <dt>Strehl estimate</dt><dd id="strehl">-</dd>
      <dt>true Strehl (bench)</dt><dd id="true-strehl">-</dd>
      <dt>residual</dt><dd id="residual">-</dd>
      <dt>frame to applied</dt><dd id="latency">-</dd>
      <dt>frames</dt><dd id="frames">-</dd>
      <dt>telemetry</dt><dd id="telemetry">-</dd>
      <dt>gain / leak / stack</dt><dd id="settings">-</dd>
    </dl>
  </section>
  <section class="images">
    <figure>
      <canvas id="frame-canvas" width="1" height="1"></canvas>
      <figcaption>PSF <label><input type="checkbox" id="log-scale" checked> log</label>
        <span id="frame-info" class="info">no frame yet</span></figcaption>
    </figure>
    <figure>
      <canvas id="correction-canvas" width="1" height="1"></canvas>
      <figcaption>correction <span id="correction-info" class="info">none yet</span></figcaption>
    </figure>
    <figure>
      <canvas id="applied-canvas" width="1" height="1"></canvas>
      <figcaption>applied command <span id="applied-info" class="info">none yet</span></figcaption>
    </figure>
  </section>
  <section class="plots">
    <figure>
      <svg id="strehl-plot" viewBox="0 0 480 170" role="img" aria-label="Strehl over time">
        <rect class="frame" x="40" y="10" width="430" height="130"></rect>
        <text class="tick" x="36" y="14" text-anchor="end">1</text>
        <text class="tick" x="36" y="144" text-anchor="end">0</text>
        <text id="strehl-span" class="tick" x="40" y="160"></text>
        <text class="tick" x="470" y="160" text-anchor="end">now</text>
        <polyline id="true-line" class="truth" points=""></polyline>
        <polyline id="strehl-line" class="line" points=""></polyline>
      </svg>
      <figcaption>Strehl estimate (solid) and the bench's true Strehl (dashed)</figcaption>
    </figure>
    <figure>
      <svg id="latency-plot" viewBox="0 0 480 170" role="img" aria-label="latency over time">
        <rect class="frame" x="40" y="10" width="430" height="130"></rect>
        <text id="latency-max" class="tick" x="36" y="14" text-anchor="end"></text>
        <text class="tick" x="36" y="144" text-anchor="end">0</text>
        <text id="latency-span" class="tick" x="40" y="160"></text>
        <text class="tick" x="470" y="160" text-anchor="end">now</text>
        <polyline id="latency-line" class="line" points=""></polyline>
      </svg>
      <figcaption>frame to applied latency, microseconds</figcaption>
    </figure>
  </section>
  <section class="events">
    <h2>last events</h2>
    <ol id="events"></ol>
  </section>
</main>
</body>
</html>
"""

APP_JS = r""""use strict";
// Plot area inside the 480x170 viewBox (matches the <rect class="frame"> of the page).
const PLOT = {x0: 40, y0: 10, w: 430, h: 130};
const NAMES = ["frame", "correction", "applied"];
const STALE_S = 3;
const view = {points: [], capacity: 600, seq: {}, loading: {}, images: {}};

function $(id) { return document.getElementById(id); }
function fmt(v, digits) { return v === null || v === undefined ? "-" : Number(v).toFixed(digits); }

function lut(stops) {
  // 256 RGB entries interpolated between [t, r, g, b] stops.
  const out = new Uint8ClampedArray(256 * 3);
  for (let i = 0; i < 256; i++) {
    const t = i / 255;
    let k = 0;
    while (k < stops.length - 2 && t > stops[k + 1][0]) k++;
    const a = stops[k], b = stops[k + 1];
    const f = (t - a[0]) / (b[0] - a[0]);
    for (let c = 0; c < 3; c++) out[i * 3 + c] = a[c + 1] + f * (b[c + 1] - a[c + 1]);
  }
  return out;
}
const HEAT = lut([[0, 0, 0, 4], [0.3, 87, 16, 110], [0.6, 220, 80, 50], [0.85, 250, 190, 40],
                  [1, 252, 255, 200]]);
const DIVERGING = lut([[0, 40, 60, 170], [0.5, 245, 245, 245], [1, 180, 30, 40]]);

function decode(b64) {
  const bin = atob(b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Float32Array(bytes.buffer);
}

function drawImage(name, img) {
  const canvas = $(name + "-canvas");
  const [rows, cols] = img.shape;
  const data = decode(img.data_b64);
  canvas.width = cols;
  canvas.height = rows;
  const ctx = canvas.getContext("2d");
  const out = ctx.createImageData(cols, rows);
  const lo = img.min === null ? 0 : img.min, hi = img.max === null ? 1 : img.max;
  const psf = name === "frame";
  const logScale = $("log-scale").checked;
  const span = hi > lo ? hi - lo : 1;
  const amp = Math.max(Math.abs(lo), Math.abs(hi)) || 1;
  const map = psf ? HEAT : DIVERGING;
  for (let i = 0; i < data.length; i++) {
    const v = data[i];
    const p = i * 4;
    out.data[p + 3] = 255;
    if (!Number.isFinite(v)) { out.data[p] = 255; out.data[p + 1] = 0; out.data[p + 2] = 255; continue; }
    let t;
    if (psf) {
      t = (v - lo) / span;
      if (logScale) t = Math.log10(1 + 999 * Math.max(t, 0)) / 3;
    } else {
      t = 0.5 + 0.5 * v / amp;
    }
    const j = Math.round(Math.min(Math.max(t, 0), 1) * 255) * 3;
    out.data[p] = map[j]; out.data[p + 1] = map[j + 1]; out.data[p + 2] = map[j + 2];
  }
  ctx.putImageData(out, 0, 0);
  const h = img.header;
  const what = h.frame_number !== undefined ? "frame " + h.frame_number
             : h.iteration !== undefined ? "iteration " + h.iteration : "";
  const range = psf ? "max " + fmt(hi, 0) : "\u00b1" + fmt(amp, 2) + " rad";
  const bad = img.non_finite ? ", " + img.non_finite + " non-finite" : "";
  $(name + "-info").textContent = cols + "x" + rows + ", " + what + ", " + range + bad;
}

async function fetchImage(name) {
  view.loading[name] = true;
  try {
    const r = await fetch("/api/" + name, {cache: "no-store"});
    if (!r.ok) return;
    const img = await r.json();
    if (!img.available) return;
    view.images[name] = img;
    drawImage(name, img);
    view.seq[name] = img.seq;
  } catch (err) {
    // The next state message tries again.
  } finally {
    view.loading[name] = false;
  }
}

function line(id, key, now, span, lo, hi) {
  const pts = [];
  for (const p of view.points) {
    const v = p[key];
    if (v === null || v === undefined) continue;
    const x = PLOT.x0 + PLOT.w * (1 - (now - p.t_s) / span);
    const t = (Math.min(Math.max(v, lo), hi) - lo) / (hi - lo);
    pts.push(x.toFixed(1) + "," + (PLOT.y0 + PLOT.h * (1 - t)).toFixed(1));
  }
  $(id).setAttribute("points", pts.join(" "));
  $(id).dataset.count = String(pts.length);
}

function drawPlots(now) {
  const first = view.points.length ? view.points[0].t_s : now - 1;
  const span = Math.max(now - first, 1);
  const label = "-" + span.toFixed(0) + " s";
  $("strehl-span").textContent = label;
  $("latency-span").textContent = label;
  line("strehl-line", "strehl_estimate", now, span, 0, 1);
  line("true-line", "true_strehl", now, span, 0, 1);
  let top = 0;
  for (const p of view.points) if (p.frame_to_applied_us > top) top = p.frame_to_applied_us;
  top = top > 0 ? top * 1.1 : 1;
  $("latency-max").textContent = fmt(top, 0);
  line("latency-line", "frame_to_applied_us", now, span, 0, top);
}

function showNumbers(s) {
  const loop = $("loop");
  loop.textContent = s.loop;
  loop.className = "badge " + s.loop.replace(/[^a-z]/g, "");
  $("iteration").textContent = s.iteration === null ? "-" : String(s.iteration);
  $("strehl").textContent = fmt(s.strehl_estimate, 3);
  $("true-strehl").textContent = fmt(s.true_strehl, 3);
  $("residual").textContent = s.residual_estimate_rad === null ? "-"
    : fmt(s.residual_estimate_rad, 3) + " rad RMS";
  const stages = Object.entries(s.latencies_us).map(([k, v]) => k + " " + fmt(v, 0)).join(", ");
  $("latency").textContent = s.frame_to_applied_us === null ? "-"
    : fmt(s.frame_to_applied_us, 0) + " \u00b5s";
  $("latency").title = stages;
  $("frames").textContent = s.frames_received === null ? "-"
    : s.frames_received + " received, " + s.frames_dropped + " dropped"
      + (s.frames_skipped === null || s.frames_skipped === undefined ? ""
         : ", " + s.frames_skipped + " skipped");
  const c = s.counters;
  let total = 0;
  for (const n of Object.values(c.messages)) total += n;
  $("telemetry").textContent = total + " messages, " + c.missed + " missed, "
    + c.malformed + " malformed";
  $("settings").textContent = [fmt(s.gain, 2), fmt(s.leak, 3),
    s.n_stack === null || s.n_stack === undefined ? "-" : String(s.n_stack)].join(" / ");
  const link = $("link");
  const age = s.last_message_s === null ? null : s.now_s - s.last_message_s;
  if (age === null || age > STALE_S) {
    link.textContent = age === null ? "no telemetry yet" : "no telemetry for " + fmt(age, 0) + " s";
    link.className = "link stale";
  } else {
    link.textContent = "live";
    link.className = "link up";
  }
}

function showEvents(events) {
  const list = $("events");
  list.replaceChildren();
  for (const e of events.slice().reverse()) {
    const item = document.createElement("li");
    const when = new Date(e.t_s * 1000).toLocaleTimeString();
    const fields = Object.entries(e.fields).map(([k, v]) => k + "=" + v).join(" ");
    item.textContent = when + "  " + (e.node ? e.node + ": " : "") + e.event
      + (fields ? "  " + fields : "");
    list.appendChild(item);
  }
}

function onState(s) {
  if (s.reset) view.points = [];
  view.capacity = s.history_capacity;
  for (const p of s.history) view.points.push(p);
  if (view.points.length > view.capacity) view.points.splice(0, view.points.length - view.capacity);
  showNumbers(s);
  drawPlots(s.now_s);
  showEvents(s.events);
  for (const name of NAMES) {
    const info = s.images[name];
    if (info && info.seq !== view.seq[name] && !view.loading[name]) fetchImage(name);
  }
}

function connect() {
  const source = new EventSource("/api/events");
  source.addEventListener("state", (e) => onState(JSON.parse(e.data)));
  source.onerror = () => {
    $("link").textContent = "reconnecting";
    $("link").className = "link down";
  };
}

$("log-scale").addEventListener("change", () => {
  if (view.images.frame) drawImage("frame", view.images.frame);
});
connect();
"""

STYLE_CSS = """
body { margin: 0; font: 14px/1.4 system-ui, sans-serif; background: #14161a; color: #e4e6ea; }
header { display: flex; align-items: center; gap: 1em; padding: 0.6em 1em; background: #1d2026; }
h1 { font-size: 1.2em; margin: 0; }
h2 { font-size: 1em; margin: 0.2em 0; }
main { display: grid; gap: 1em; padding: 1em; grid-template-columns: 1fr; }
.badge { padding: 0.1em 0.6em; border-radius: 0.8em; background: #444; }
.badge.closed { background: #1f7a3a; }
.badge.open { background: #8a6d12; }
.badge.paused { background: #1f5f7a; }
.badge.shutdown { background: #8a1f1f; }
.link { margin-left: auto; color: #9aa; }
.link.up { color: #6c6; }
.link.stale, .link.down { color: #e96; }
dl { display: grid; grid-template-columns: max-content 1fr; gap: 0.2em 1em; margin: 0; }
dt { color: #9aa; }
dd { margin: 0; font-variant-numeric: tabular-nums; }
.images, .plots { display: flex; flex-wrap: wrap; gap: 1em; }
figure { margin: 0; }
canvas { width: 256px; height: auto; image-rendering: pixelated; background: #000;
         display: block; }
figcaption { color: #9aa; font-size: 0.9em; max-width: 480px; }
.info { color: #ccd; }
svg { width: 480px; height: 170px; background: #1d2026; display: block; }
.frame { fill: none; stroke: #444; }
.tick { fill: #9aa; font-size: 11px; }
.line { fill: none; stroke: #6cf; stroke-width: 1.5; }
.truth { fill: none; stroke: #fc6; stroke-width: 1; stroke-dasharray: 4 3; }
ol { margin: 0; padding-left: 1.2em; font-family: ui-monospace, monospace; font-size: 0.9em; }
"""

FAVICON_SVG = """<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 16 16">
<circle cx="8" cy="8" r="7" fill="#14161a"/><circle cx="8" cy="8" r="3" fill="#fc6"/>
</svg>
"""
