// hdrcap's web page: polls /ui/state.json and, when a new bracket is written, re-reads the preview,
// the catalog page, the map, the curve and the drift series. Every value from the daemon (camera
// names, catalog text) is set with textContent, never parsed as markup.
"use strict";

const POLL_MS = 2000;
const PAGE_ROWS = 20;
const CHANNEL_COLOURS = ["#ea4335", "#34a853", "#4285f4"];
let lastBracket = null;     // last_bracket.n of the previous poll
let pageStack = [];         // "before" ids of the pages above the one shown ([] = newest page)
let pageBefore = null;      // the page shown (null = newest)
let nextBefore = null;      // the "before" of the next older page
let drawn = null;           // the last map, curve and drift documents, redrawn when the window resizes

function $(id) { return document.getElementById(id); }

function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined && text !== null) e.textContent = String(text);
  if (cls) e.className = cls;
  return e;
}

function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }

function fmt(x, digits = 3) {
  if (x === null || x === undefined || Number.isNaN(x)) return "–";
  return Number(x).toPrecision(digits);
}

function pct(x) { return x === null || x === undefined ? "–" : (100 * x).toFixed(2) + " %"; }

function seconds(t) {
  if (t === null || t === undefined) return "–";
  return t >= 1 ? t.toFixed(t >= 10 ? 0 : 1) : "1/" + Math.round(1 / t);
}

function bytes(n) {
  if (n === null || n === undefined) return "–";
  for (const [u, s] of [["TB", 1e12], ["GB", 1e9], ["MB", 1e6], ["kB", 1e3]]) if (n >= s) return (n / s).toFixed(1) + " " + u;
  return n + " B";
}

async function getJSON(path) {
  const r = await fetch(path, {credentials: "same-origin", cache: "no-store"});
  if (r.status === 401) { window.location.assign("/ui/login"); throw new Error("unauthorized"); }
  if (!r.ok) throw new Error(path + ": HTTP " + r.status);
  return r.json();
}

function setKV(list, pairs) {
  clear(list);
  for (const [k, v] of pairs) { list.appendChild(el("dt", k)); list.appendChild(el("dd", v)); }
}

function renderState(s) {
  const cam = s.camera;
  $("camera").textContent = [cam.make, cam.model, cam.serial].filter(Boolean).join(" ");
  const h = $("health");
  h.textContent = s.health.ok ? "healthy" : "unhealthy";
  h.className = "badge " + (s.health.ok ? "ok" : "bad");
  $("health-reason").textContent = s.health.reason;
  const cs = $("camera-state");
  cs.textContent = cam.connected ? "connected" : "re-opening" + (s.state_reason ? ": " + s.state_reason : "");
  cs.className = cam.connected ? "up" : "down";
  $("state").textContent = s.state + (s.state_reason ? " — " + s.state_reason : "");
  $("rate").textContent = fmt(s.rates.brackets_per_min) + " brackets/min";
  $("queues").textContent = Object.entries(s.queues).map(([q, n]) => q + " " + n).join(", ") +
    " (of " + s.queue_size + ", " + s.on_full + ")";
  $("disk").textContent = s.disk ? bytes(s.disk.free_bytes) + " (floor " + bytes(s.disk.floor_bytes) + ")" +
    (s.disk.paused ? " — capture paused" : "") : "not checked yet";
  const r = s.retention;
  $("retention").textContent = (r.max_age_days > 0 ? "keep " + r.max_age_days + " days" : "keep forever") +
    ", free ≥ " + r.min_free_gb + " GB / " + r.min_free_percent + " %; pruned " + r.pruned_brackets +
    " brackets (" + bytes(r.pruned_bytes) + ")";
  setKV($("counters"), Object.entries(s.counters).map(([k, v]) => [k.replace("_", " "), v]));
  const stages = $("stages");
  clear(stages);
  for (const [name, st] of Object.entries(s.stages)) {
    const tr = el("tr");
    for (const v of [name, fmt(st.last_s) + " s", fmt(st.mean_s) + " s", st.count]) tr.appendChild(el("td", v));
    stages.appendChild(tr);
  }
  const fails = $("failures");
  clear(fails);
  for (const f of s.last_failures) {
    fails.appendChild(el("li", "#" + f.id + " " + f.captured_at.slice(0, 19) + " " + f.status + ": " +
      (f.reason || "") + (f.error ? " (" + f.error + ")" : "")));
  }
  if (!s.last_failures.length) fails.appendChild(el("li", "none", "muted"));
  const warns = $("warnings");
  clear(warns);
  for (const w of s.warnings) warns.appendChild(el("li", w));
  if (!s.warnings.length) warns.appendChild(el("li", "none", "muted"));
  $("updated").textContent = "updated " + new Date().toISOString().slice(0, 19).replace("T", " ") + " UTC";
}

function renderPreview(b) {
  const img = $("preview");
  img.src = "/latest.jpg?n=" + encodeURIComponent(b.n);
  img.hidden = false;
  $("preview-caption").textContent = "bracket " + b.n + " · " + b.captured_at.slice(0, 19).replace("T", " ") +
    " UTC · " + b.exposures_s.length + " exposures · clipped " + pct(b.clipped_share);
}

function link(href, text) { const a = el("a", text); a.href = href; return a; }

function renderBrackets(page) {
  const body = $("bracket-rows");
  clear(body);
  for (const r of page.rows) {
    const tr = el("tr");
    tr.appendChild(el("td", r.id));
    tr.appendChild(el("td", r.captured_at.slice(0, 19).replace("T", " ")));
    tr.appendChild(el("td", r.status + (r.reason ? ": " + r.reason : "") + (r.pruned_at ? " (pruned)" : ""),
      "status-" + r.status));
    tr.appendChild(el("td", (r.true_s || r.nominal_s || []).map(seconds).join(" ")));
    tr.appendChild(el("td", pct(r.clipped_share)));
    tr.appendChild(el("td", fmt(r.consistency_rms, 2)));
    const files = el("td");
    if (r.has_preview) files.appendChild(link("/ui/file/" + r.id + "/preview", "preview"));
    if (r.has_preview && r.has_map) files.appendChild(document.createTextNode(" · "));
    if (r.has_map) files.appendChild(link("/ui/file/" + r.id + "/map", "map"));
    tr.appendChild(files);
    body.appendChild(tr);
  }
  if (!page.rows.length) { const tr = el("tr"); tr.appendChild(el("td", "no brackets yet", "muted")); body.appendChild(tr); }
  nextBefore = page.next_before;
  $("older").disabled = nextBefore === null;
  $("newer").disabled = pageBefore === null;
  $("page-label").textContent = pageBefore === null ? "newest" : "older than #" + pageBefore;
}

async function loadBrackets() {
  const q = "/ui/brackets.json?limit=" + PAGE_ROWS + (pageBefore === null ? "" : "&before=" + pageBefore);
  renderBrackets(await getJSON(q));
}

function canvasFrame(c) {
  // Draw in CSS pixels at the screen's resolution: the canvas keeps the aspect of its width/height attributes.
  if (!c.dataset.aspect) c.dataset.aspect = String(c.height / c.width);
  const dpr = window.devicePixelRatio || 1, w = c.clientWidth || 600, h = Math.round(w * Number(c.dataset.aspect));
  c.width = Math.round(w * dpr); c.height = Math.round(h * dpr);
  const ctx = c.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  ctx.font = "13px system-ui, sans-serif";
  ctx.fillStyle = "#9aa0a6";
  ctx.strokeStyle = "#3c4043";
  return {ctx, l: 44, r: w - 28, t: 10, b: h - 26};
}

function axes(f, xs, ys, xfmt, yfmt) {
  const {ctx, l, r, t, b} = f;
  ctx.beginPath(); ctx.moveTo(l, t); ctx.lineTo(l, b); ctx.lineTo(r, b); ctx.stroke();
  ctx.textAlign = "center";
  for (const [v, x] of xs) ctx.fillText(xfmt(v), x, b + 16);
  ctx.textAlign = "right";
  for (const [v, y] of ys) ctx.fillText(yfmt(v), l - 4, y + 4);
}

function ticks(lo, hi, n) {
  const step = Math.max((hi - lo) / n, 1e-9), p = Math.pow(10, Math.floor(Math.log10(step)));
  const s = [1, 2, 5, 10].map(m => m * p).find(m => m >= step);
  const out = [];
  for (let v = Math.ceil(lo / s) * s; v <= hi + 1e-9; v += s) out.push(Number(v.toFixed(6)));
  return out;
}

function drawHistogram(m) {
  const c = $("histogram"), f = canvasFrame(c), h = m.histogram;
  if (!h || !h.counts.length) { f.ctx.fillText("no map merged yet", f.l + 10, f.t + 20); return; }
  const n = h.counts.length, peak = Math.max(...h.counts), w = (f.r - f.l) / n;
  f.ctx.fillStyle = "#f4b400";
  h.counts.forEach((k, i) => {
    const y = f.b - (f.b - f.t) * k / peak;
    f.ctx.fillRect(f.l + i * w + 1, y, Math.max(w - 2, 1), f.b - y);
  });
  const lo = h.start_stops, hi = lo + n * h.bin_stops, x = v => f.l + (v - lo) / (hi - lo) * (f.r - f.l);
  f.ctx.fillStyle = "#9aa0a6";
  axes(f, ticks(lo, hi, 8).map(v => [v, x(v)]), [[0, f.b], [peak, f.t]], v => v + " EV", v => v);
}

function renderMap(m) {
  drawHistogram(m);
  const h = m.histogram;
  $("clipped").textContent = h ? "stops relative to the median; clipped high " + pct(h.clipped_high) +
    ", clipped low " + pct(h.clipped_low) + "; 1–99 % range " + fmt(h.dynamic_range_stops) + " stops" : "no map yet";
  const p = m.plan;
  const mode = p.mode === "auto" ? "auto-bracketing (≤ " + p.auto_max_ev_step + " EV apart, " + p.auto_min_frames +
    "–" + p.auto_max_frames + " frames)" : "fixed: " + p.frames + " frames " + p.ev_step + " EV apart";
  const frames = p.exposures_s ? p.exposures_s.map((t, i) => seconds(p.nominal_s[i]) + " → " + fmt(t) + " s" +
    (p.offsets && p.offsets[i] ? " (shift " + p.offsets[i].join(",") + ")" : "")).join("; ") : "no bracket yet";
  $("plan").textContent = mode + ". Bracket " + (m.n === null ? "–" : m.n) + ", nominal → true: " + frames;
}

function drawCurve(cv) {
  const c = $("curve"), f = canvasFrame(c);
  if (!cv.log2_inverse) { f.ctx.fillText("no curve yet (recovered from the first bracket)", f.l + 10, f.t + 20); return; }
  const all = cv.log2_inverse.flat(), lo = Math.min(...all), hi = Math.max(...all);
  const x = z => f.l + z / 255 * (f.r - f.l), y = v => f.b - (v - lo) / (hi - lo || 1) * (f.b - f.t);
  cv.log2_inverse.forEach((ch, i) => {
    f.ctx.strokeStyle = CHANNEL_COLOURS[i]; f.ctx.beginPath();
    ch.forEach((v, z) => z ? f.ctx.lineTo(x(z), y(v)) : f.ctx.moveTo(x(z), y(v)));
    f.ctx.stroke();
  });
  f.ctx.strokeStyle = "#3c4043";
  axes(f, [0, 64, 128, 192, 255].map(z => [z, x(z)]), ticks(lo, hi, 5).map(v => [v, y(v)]), v => v, v => v);
}

function drawDrift(d) {
  const c = $("drift"), f = canvasFrame(c), pts = d.points;
  if (!pts.length) {
    f.ctx.fillText(d.checking ? "no calibration check yet" : "drift check off (no stored curve)", f.l + 10, f.t + 20);
    return;
  }
  const ts = pts.map(p => Date.parse(p[0])), vs = pts.map(p => p[1]);
  const t0 = Math.min(...ts), t1 = Math.max(...ts), hi = Math.max(...vs, d.threshold_stops) * 1.1;
  const x = t => f.l + (t1 > t0 ? (t - t0) / (t1 - t0) : 0.5) * (f.r - f.l), y = v => f.b - v / hi * (f.b - f.t);
  f.ctx.strokeStyle = "#fbbc04"; f.ctx.setLineDash([4, 4]); f.ctx.beginPath();
  f.ctx.moveTo(f.l, y(d.threshold_stops)); f.ctx.lineTo(f.r, y(d.threshold_stops)); f.ctx.stroke();
  f.ctx.setLineDash([]);
  f.ctx.fillStyle = "#8ab4f8";
  pts.forEach((p, i) => f.ctx.fillRect(x(ts[i]) - 2, y(vs[i]) - 2, 4, 4));
  f.ctx.fillStyle = "#9aa0a6"; f.ctx.strokeStyle = "#3c4043";
  const hm = t => new Date(t).toISOString().slice(11, 16);
  axes(f, [[t0, x(t0)], [t1, x(t1)]], ticks(0, hi, 4).map(v => [v, y(v)]), hm, v => v);
}

async function refreshBracketViews(state) {
  if (state.last_bracket) renderPreview(state.last_bracket);
  const [m, cv, d] = await Promise.all([getJSON("/ui/map.json"), getJSON("/ui/curve.json"), getJSON("/ui/drift.json")]);
  drawn = [m, cv, d];
  renderMap(m);
  drawCurve(cv);
  const from = {store: "the calibration store", recover: "recovered from this run's first bracket",
                recovered: "recovered from this run's first bracket", linear: "linear (no curve)"};
  $("curve-caption").textContent = "log2 relative exposure per code (red, green, blue); " +
    (from[cv.source] || cv.source) + (cv.curve_id !== null ? " #" + cv.curve_id : "");
  drawDrift(d);
  $("drift-caption").textContent = "each bracket's RMS disagreement with the curve (stops); dashed: drift threshold " +
    d.threshold_stops + " (on the systematic part)";
  if (pageBefore === null) await loadBrackets();
}

async function poll() {
  try {
    if (!document.hidden) {
      const s = await getJSON("/ui/state.json");
      renderState(s);
      const n = s.last_bracket ? s.last_bracket.n : null;
      if (n !== lastBracket || lastBracket === null && !$("bracket-rows").firstChild) {
        lastBracket = n;
        await refreshBracketViews(s);
      }
    }
  } catch (e) {
    $("updated").textContent = "cannot reach the daemon (" + e.message + "); retrying";
  }
  setTimeout(poll, POLL_MS);
}

document.addEventListener("DOMContentLoaded", () => {
  $("older").addEventListener("click", () => {
    if (nextBefore === null) return;
    pageStack.push(pageBefore); pageBefore = nextBefore; loadBrackets();
  });
  $("newer").addEventListener("click", () => {
    pageBefore = pageStack.length ? pageStack.pop() : null; loadBrackets();
  });
  window.addEventListener("resize", () => {
    if (drawn) { drawHistogram(drawn[0]); drawCurve(drawn[1]); drawDrift(drawn[2]); }
  });
  poll();
});
