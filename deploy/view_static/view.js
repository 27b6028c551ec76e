// setloc view: the map, every vehicle's current domain, the truth, mode, HPL, alarms, satellites.
// Frames come from /events (server-sent events, the newest per vehicle); the page draws on the next
// animation frame and reports what it drew to POST /stats every 2 s.
"use strict";

const canvas = document.getElementById("map");
const ctx = canvas.getContext("2d");
const statusEl = document.getElementById("status");
const rateEl = document.getElementById("rate");
const select = document.getElementById("vehicle");
const page = Math.random().toString(36).slice(2, 10);

let maps = [];            // [{roads: [[[e, n], ...], ...], buildings: [...]}]
let frames = {};          // vehicle -> newest frame
let dirty = true;
let drawnSeq = {};        // vehicle -> seq last drawn
let latencies = [];       // ms from the pose's arrival at setloc view to its draw here
let drawTimes = [];       // when a new frame was drawn (ms)
let draws = [];           // [vehicle, data time, drawn at (wall ms)] of the last frames: checkable
let source = null;

function loadMap() {
  fetch("/map.json").then(r => r.json()).then(m => {
    maps = m.maps || [];
    dirty = true;
    if (!maps.length) setTimeout(loadMap, 2000);
  }).catch(() => setTimeout(loadMap, 2000));
}

function connect() {
  if (source) source.close();
  const v = select.value;
  source = new EventSource("/events" + (v ? "?vehicle=" + encodeURIComponent(v) : ""));
  source.onmessage = ev => {
    const f = JSON.parse(ev.data);
    frames[f.vehicle] = f;
    if (![...select.options].some(o => o.value === f.vehicle)) {
      const o = document.createElement("option");
      o.value = o.textContent = f.vehicle;
      select.appendChild(o);
    }
    dirty = true;
  };
}

select.onchange = () => { frames = {}; drawnSeq = {}; connect(); dirty = true; };

function shown() {
  const v = select.value;
  return Object.values(frames).filter(f => !v || f.vehicle === v);
}

// the world window: around the one vehicle shown (its domain, ≥ 120 m), else the whole map
function view() {
  let lo = [Infinity, Infinity], hi = [-Infinity, -Infinity];
  const grow = (e, n) => { lo = [Math.min(lo[0], e), Math.min(lo[1], n)]; hi = [Math.max(hi[0], e), Math.max(hi[1], n)]; };
  const fs = shown();
  if (fs.length === 1) {  // one vehicle shown: follow it
    for (const b of fs[0].boxes) { grow(b[0], b[2]); grow(b[1], b[3]); }
    if (fs[0].truth) grow(fs[0].truth[0], fs[0].truth[1]);
    const c = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2], half = Math.max(60, (hi[0] - lo[0]) * 0.8, (hi[1] - lo[1]) * 0.8);
    return [[c[0] - half, c[1] - half], [c[0] + half, c[1] + half]];
  }
  for (const m of maps) for (const ring of m.roads) for (const p of ring) grow(p[0], p[1]);
  for (const f of fs) for (const b of f.boxes) { grow(b[0], b[2]); grow(b[1], b[3]); }
  if (!isFinite(lo[0])) return [[-100, -100], [100, 100]];
  return [[lo[0] - 10, lo[1] - 10], [hi[0] + 10, hi[1] + 10]];
}

function draw() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  const [lo, hi] = view();
  const s = Math.min(w / (hi[0] - lo[0]), h / (hi[1] - lo[1]));
  const ox = (w - s * (hi[0] - lo[0])) / 2, oy = (h - s * (hi[1] - lo[1])) / 2;
  const X = e => ox + (e - lo[0]) * s, Y = n => h - oy - (n - lo[1]) * s;
  ctx.fillStyle = "#fafafa"; ctx.fillRect(0, 0, w, h);
  const rings = (list, fill) => {
    ctx.fillStyle = fill;
    ctx.beginPath();
    for (const ring of list) ring.forEach((p, i) => (i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
    ctx.fill("evenodd");
  };
  for (const m of maps) { rings(m.roads, "#c8c8c8"); rings(m.buildings, "rgba(205,170,125,0.8)"); }
  const boxes = (list, fill, stroke) => {
    for (const b of list) {
      const x = X(b[0]), y = Y(b[3]), bw = Math.max(1, (b[1] - b[0]) * s), bh = Math.max(1, (b[3] - b[2]) * s);
      if (fill) { ctx.fillStyle = fill; ctx.fillRect(x, y, bw, bh); }
      if (stroke) { ctx.strokeStyle = stroke; ctx.lineWidth = 1.5; ctx.strokeRect(x, y, bw, bh); }
    }
  };
  const now = Date.now();
  let nBoxes = 0;
  for (const f of shown()) {
    boxes(f.cpf || [], null, "#2ca02c");
    boxes(f.robust || [], null, "#9b59b6");
    boxes(f.boxes, "#2060ff", null);
    nBoxes += f.boxes.length;
    if (f.point) { ctx.fillStyle = "#000"; ctx.beginPath(); ctx.arc(X(f.point[0]), Y(f.point[1]), 4, 0, 7); ctx.fill(); }
    if (f.truth) {
      ctx.strokeStyle = "#e00000"; ctx.lineWidth = 3;
      const x = X(f.truth[0]), y = Y(f.truth[1]);
      ctx.beginPath(); ctx.moveTo(x - 7, y - 7); ctx.lineTo(x + 7, y + 7); ctx.moveTo(x + 7, y - 7); ctx.lineTo(x - 7, y + 7); ctx.stroke();
    }
    ctx.fillStyle = "#111"; ctx.font = "13px system-ui";
    if (f.point) ctx.fillText(f.vehicle, X(f.point[0]) + 8, Y(f.point[1]) - 8);
    if (drawnSeq[f.vehicle] !== f.seq) {
      drawnSeq[f.vehicle] = f.seq;
      latencies.push(now - f.arrival_ms);
      drawTimes.push(now);
      draws.push([f.vehicle, f.t, now]);
    }
  }
  status(nBoxes);
}

function status(nBoxes) {
  const fs = shown();
  if (!fs.length) return;
  statusEl.innerHTML = fs.map(f => {
    const hpl = f.hpl == null ? "–" : f.hpl.toFixed(1) + " m";
    const avail = f.available == null ? "" : (f.available ? " · available" : " · NOT available");
    const alarms = f.alarms.length ? f.alarms.join(", ") : "none";
    return `${f.vehicle}: <span class="mode-${f.mode}">${f.mode}</span> · HPL ${hpl}${avail} · alarms ${alarms}` +
      ` · ${f.prns.length} satellites ${f.prns.join(" ")} · t ${f.t.toFixed(1)} s · ${f.n_boxes} boxes`;
  }).join(" | ");
  const recent = drawTimes.filter(t => t > Date.now() - 5000);
  const p99 = pct(latencies.slice(-400), 99);
  rateEl.textContent = `  ·  ${(recent.length / 5).toFixed(1)} frames/s drawn · pose → draw p99 ` +
    `${p99 == null ? "–" : p99.toFixed(0)} ms · ${nBoxes} boxes on screen`;
}

function loop() {
  if (dirty) { dirty = false; draw(); }
  requestAnimationFrame(loop);
}

function pct(a, p) {
  if (!a.length) return null;
  const s = [...a].sort((x, y) => x - y);
  return s[Math.min(s.length - 1, Math.floor(p / 100 * s.length))];
}

setInterval(() => {
  const recent = drawTimes.filter(t => t > Date.now() - 5000);
  const lat = latencies.slice(-2000);
  const report = {
    page, frames_drawn: drawTimes.length, fps: recent.length / 5, latency_ms_p50: pct(lat, 50),
    latency_ms_p99: pct(lat, 99), latency_n: lat.length, vehicles: Object.keys(frames).length,
    status: statusEl.textContent, draws: draws.slice(-400),
  };
  drawTimes = drawTimes.filter(t => t > Date.now() - 10000);
  draws = draws.slice(-400);
  fetch("/stats", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(report) })
    .catch(() => {});
}, 2000);

window.addEventListener("resize", () => { dirty = true; });
loadMap();
connect();
requestAnimationFrame(loop);
