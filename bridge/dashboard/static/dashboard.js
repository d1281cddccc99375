// risknet dashboard: plain canvas, no libraries, served by `risknet dashboard`.
// Live mode: frames come over /ws; the page acknowledges each frame once drawn and
// the server sends the newest step only then. Data mode: /api/frame?step=K on demand.
"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const S = {
  mode: null, runs: [], run: null, network: null, frame: null, pending: null,
  measure: params.get("measure") || "field", top: Number(params.get("top") || 10),
  paused: false, view: null, follow: false, agent: null, pair: null, series: null,
  frames: 0, ws: null, alerts: [], seekWanted: null, seekBusy: false, error: null,
};
// for tests and the benchmark: [performance.now(), step, agents] of the latest draws
window.__risknet = { draws: [], state: S };

// -- colours: safe (green) to danger (red) in the measure's own direction ----------
function riskShare(v, levels) {
  if (v === null || v === undefined || !levels) return null;
  let { safe, danger, log } = levels;
  let t;
  if (log) {
    if (v <= 0) return 0;
    const lo = Math.log(Math.max(safe, 1e-12)), hi = Math.log(Math.max(danger, 1e-12));
    t = (Math.log(v) - lo) / (hi - lo);
  } else {
    t = (v - safe) / (danger - safe);
  }
  return Math.min(1, Math.max(0, t));
}
function colour(v, levels, alpha = 1) {
  const t = riskShare(v, levels);
  if (t === null) return `rgba(170,176,182,${alpha})`;
  return `hsla(${Math.round(120 * (1 - t))},85%,${45 + 5 * t}%,${alpha})`;
}
function fmt(v) {
  if (v === null || v === undefined) return "-";
  const a = Math.abs(v);
  if (a >= 1000) return Math.round(v).toLocaleString("en");
  return a >= 10 ? v.toFixed(1) : v.toPrecision(3);
}

// -- the view: world metres to canvas pixels (y up) --------------------------------
const map = $("map"), ctx = map.getContext("2d");
function resize() {
  const r = map.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
  map.width = Math.max(1, Math.round(r.width * dpr));
  map.height = Math.max(1, Math.round(r.height * dpr));
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  redraw();
}
function size() { const r = map.getBoundingClientRect(); return [r.width, r.height]; }
function toScreen(x, y) {
  const [w, h] = size(), v = S.view;
  return [(x - v.cx) * v.scale + w / 2, h / 2 - (y - v.cy) * v.scale];
}
function toWorld(px, py) {
  const [w, h] = size(), v = S.view;
  return [(px - w / 2) / v.scale + v.cx, (h / 2 - py) / v.scale + v.cy];
}
function fit() {
  let b = S.network && S.network.bounds;
  const a = S.frame && S.frame.agents;
  if (!b && a && a.x.length) {
    b = [Math.min(...a.x) - 20, Math.min(...a.y) - 20, Math.max(...a.x) + 20, Math.max(...a.y) + 20];
  }
  if (!b) b = [-50, -50, 50, 50];
  const [w, h] = size();
  const scale = 0.95 * Math.min(w / Math.max(b[2] - b[0], 1), h / Math.max(b[3] - b[1], 1));
  S.view = { cx: (b[0] + b[2]) / 2, cy: (b[1] + b[3]) / 2, scale, auto: !S.frame };
  redraw();
}
function initialView() {
  // A long road fitted whole makes every car a dot: start on the riskiest pair, 250 m wide.
  const b = S.network && S.network.bounds, f = S.frame;
  if (!b || !f || !f.agents.id.length || Math.max(b[2] - b[0], b[3] - b[1]) < 400) { fit(); return; }
  const a = f.agents, p = f.top[0];
  const cx = p ? (a.x[p.a] + a.x[p.b]) / 2 : a.x[0], cy = p ? (a.y[p.a] + a.y[p.b]) / 2 : a.y[0];
  S.view = { cx, cy, scale: size()[0] / 250 };
  redraw();
}
function zoom(factor, px, py) {
  if (!S.view) return;
  const [w, h] = size();
  px = px === undefined ? w / 2 : px; py = py === undefined ? h / 2 : py;
  const [wx, wy] = toWorld(px, py);
  S.view.scale *= factor;
  const [nx, ny] = toWorld(px, py);
  S.view.cx += wx - nx; S.view.cy += wy - ny;
  redraw();
}

// -- drawing --------------------------------------------------------------------------
function path(shape, close) {
  ctx.beginPath();
  for (let k = 0; k < shape.length; k += 2) {
    const [x, y] = toScreen(shape[k], shape[k + 1]);
    if (k === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
  }
  if (close) ctx.closePath();
}
function drawNetwork() {
  const net = S.network;
  if (!net) return;
  ctx.fillStyle = "#4a4d50";
  for (const j of net.junctions) { path(j.shape, true); ctx.fill(); }
  ctx.lineCap = "butt";
  // each lane twice: full width in a light grey, then 1.5 px narrower in the road's
  // grey, so that the boundaries between lanes show at any zoom
  for (const pass of [0, 1]) {
    for (const lane of net.lanes) {
      if (lane.function === "walkingarea") {
        if (pass) { ctx.fillStyle = "#7a7d80"; path(lane.shape, true); ctx.fill(); }
        continue;
      }
      if (lane.function === "internal" && !pass) continue;
      const full = Math.max(1, lane.width * S.view.scale);
      ctx.lineWidth = pass ? Math.max(1, full - 1.5) : full;
      ctx.strokeStyle = !pass ? "#9a9da0" : lane.sidewalk ? "#7a7d80"
        : lane.function === "crossing" ? "#d0d0d0" : "#4a4d50";
      path(lane.shape, false); ctx.stroke();
    }
  }
}
function drawAgents(f) {
  const a = f.agents, scale = S.view.scale;
  for (let i = 0; i < a.id.length; i++) {
    const [px, py] = toScreen(a.x[i], a.y[i]);
    const l = Math.max(a.length[i] * scale, 3), w = Math.max(a.width[i] * scale, 2);
    ctx.save();
    ctx.translate(px, py);
    ctx.rotate(-a.heading[i]);
    ctx.fillStyle = colour(a.value[i], f.levels);
    ctx.fillRect(-l / 2, -w / 2, l, w);
    ctx.strokeStyle = a.id[i] === S.agent ? "#ffffff" : "rgba(0,0,0,.7)";
    ctx.lineWidth = a.id[i] === S.agent ? 2 : 0.8;
    ctx.strokeRect(-l / 2, -w / 2, l, w);
    ctx.fillStyle = "rgba(0,0,0,.8)"; // the front
    ctx.fillRect(l / 2 - Math.min(l * 0.15, 4), -w / 2, Math.min(l * 0.15, 4), w);
    ctx.restore();
  }
}
function drawPairs(f) {
  const a = f.agents;
  f.top.forEach((p, rank) => {
    const [x1, y1] = toScreen(a.x[p.a], a.y[p.a]), [x2, y2] = toScreen(a.x[p.b], a.y[p.b]);
    const chosen = S.pair && S.pair[0] === p.ego && S.pair[1] === p.other;
    ctx.strokeStyle = chosen ? "#8ab4f8" : colour(p.value, f.levels, 0.95);
    ctx.lineWidth = chosen ? 4 : Math.max(1.5, 4 - rank * 0.3);
    ctx.beginPath(); ctx.moveTo(x1, y1); ctx.lineTo(x2, y2); ctx.stroke();
  });
}
function redraw() {
  const [w, h] = size();
  ctx.clearRect(0, 0, w, h);
  if (!S.view) return;
  drawNetwork();
  if (S.frame) { drawPairs(S.frame); drawAgents(S.frame); }
}
function render() {
  const f = S.pending;
  if (!f) return;
  S.pending = null;
  S.frame = f;
  if (!S.view || S.view.auto) initialView(); // a view fitted before any frame: once more
  if (S.follow && S.agent) {
    const i = f.agents.id.indexOf(S.agent);
    if (i >= 0) { S.view.cx = f.agents.x[i]; S.view.cy = f.agents.y[i]; }
  }
  redraw();
  S.frames += 1;
  S.error = null;
  const d = window.__risknet.draws;
  d.push([performance.now(), f.step, f.agents.id.length]);
  if (d.length > 5000) d.splice(0, d.length - 5000);
  updateStatus(f);
  updatePanels(f);
  if (S.mode === "live" && S.ws && S.ws.readyState === 1) S.ws.send(JSON.stringify({ type: "ack", step: f.step }));
}
function schedule() {
  // rAF draws at the display's pace; the timer covers a page whose frames are not painted
  requestAnimationFrame(render);
  setTimeout(render, 100);
}

// -- status, lists, legend ------------------------------------------------------------
function updateStatus(f) {
  const st = $("status");
  st.dataset.run = f.run; st.dataset.step = String(f.step);
  st.dataset.agents = String(f.agents.id.length); st.dataset.pairs = String(f.pairs);
  st.dataset.frames = String(S.frames); st.dataset.time = String(f.time);
  st.textContent = `run ${f.run} · step ${f.step} · t ${fmt(f.time)} s · ${f.agents.id.length} agents · ${f.pairs} pairs · ${f.top.length} drawn`;
}
function updatePanels(f) {
  const sel = $("measure");
  if (sel.options.length !== f.measures.length) {
    sel.replaceChildren();
    for (const m of f.measures) sel.add(new Option(m, m, false, m === S.measure));
  }
  const dir = f.higher_is_riskier ? "higher is riskier" : "lower is riskier";
  // Text nodes, never HTML: the measure comes from the URL (?measure=) and the unit from
  // the table's metadata, which anyone publishing on Zenoh writes.
  const line = (text, cls) => {
    const div = document.createElement("div");
    div.textContent = text;
    if (cls) div.className = cls;
    return div;
  };
  $("legend").replaceChildren(
    line(`${f.measure} [${f.unit}] · ${dir}`), line("", "bar"),
    line(`${fmt(f.levels.safe)} → ${fmt(f.levels.danger)}${f.levels.log ? " (log)" : ""}`),
  );
  const list = $("pairs");
  list.replaceChildren();
  for (const p of f.top) {
    const li = document.createElement("li");
    li.textContent = `${p.ego} → ${p.other}: ${fmt(p.value)}`;
    if (S.pair && S.pair[0] === p.ego && S.pair[1] === p.other) li.className = "chosen";
    li.onclick = () => choosePair(p.ego, p.other);
    list.appendChild(li);
  }
}
function showRuns(runs) {
  S.runs = runs;
  const list = $("runs");
  list.replaceChildren();
  for (const r of runs) {
    const li = document.createElement("li");
    const state = S.mode === "data" || r.final ? r.status : r.alive === false ? "gone" : r.alive ? "alive" : "?";
    li.textContent = `${r.run_id} (${state}${r.agents != null ? `, ${r.agents} agents` : ""})`;
    li.className = (r.run_id === S.run ? "chosen " : "") + (r.alive === false || r.final ? "gone" : "");
    li.onclick = () => chooseRun(r.run_id);
    list.appendChild(li);
  }
  if (!S.run && runs.length) {
    const pick = runs.find((r) => r.alive) || runs[0];
    chooseRun(pick.run_id);
  } else if (S.run && runs.length && !runs.some((r) => r.run_id === S.run)) {
    message(`run ${S.run} is not publishing here (yet); runs seen: ${runs.length}`);
  }
}
function message(text, ok) { const m = $("message"); m.textContent = text || ""; m.className = ok ? "ok" : ""; }
function showAlerts(alerts) {
  for (const a of alerts) S.alerts.unshift(a);
  S.alerts.length = Math.min(S.alerts.length, 50);
  const list = $("alerts");
  list.replaceChildren();
  for (const a of S.alerts) {
    const li = document.createElement("li");
    li.className = a.event;
    const value = a.event === "raised" ? a.value : a.peak;
    li.textContent = `${fmt(a.time)} s ${a.event} ${a.rule}: ${a.ego_id} / ${a.other_id} (${fmt(value)})`;
    li.onclick = () => choosePair(a.ego_id, a.other_id);
    list.appendChild(li);
  }
}

// -- choosing: a run, a pair, an agent --------------------------------------------------
async function loadNetwork(run) {
  for (let attempt = 0; attempt < 30 && S.run === run; attempt++) {
    const r = await fetch(`/api/network?run=${encodeURIComponent(run)}`);
    if (r.ok) { S.network = await r.json(); initialView(); return; }
    const body = await r.json().catch(() => ({}));
    message(`no road for ${run}: ${body.error || r.status}`);
    if (S.mode === "data") return;
    await new Promise((done) => setTimeout(done, 2000)); // the run may not be up yet: retry
  }
}
function chooseRun(run) {
  if (S.run === run) return;
  S.run = run; S.network = null; S.frame = null; S.pair = null; S.series = null; S.alerts = [];
  showAlerts([]);
  loadNetwork(run);
  watch();
  showRuns(S.runs);
}
function watch() {
  S.error = null; // a new setting: the server says again if it is refused
  if (S.mode === "live" && S.ws && S.ws.readyState === 1) {
    S.ws.send(JSON.stringify({ type: "watch", run: S.run, measure: S.measure, top: S.top, paused: S.paused }));
  } else if (S.mode === "data") seek(Number($("slider").value));
}
function choosePair(ego, other) {
  S.pair = [ego, other]; S.series = null;
  $("pair-title").textContent = `pair ${ego} → ${other}`;
  loadPair();
  redraw();
}
async function loadPair() {
  if (!S.pair || !S.run) return;
  const [ego, other] = S.pair;
  let url = `/api/pair?run=${encodeURIComponent(S.run)}&ego=${encodeURIComponent(ego)}&other=${encodeURIComponent(other)}`;
  if (S.mode === "data" && S.frame) url += `&step=${S.frame.step}`;
  const r = await fetch(url);
  if (r.ok) { S.series = await r.json(); drawPlot(); }
}
function hitTest(px, py) {
  const f = S.frame;
  if (!f || !S.view) return;
  const [wx, wy] = toWorld(px, py), a = f.agents;
  for (let i = 0; i < a.id.length; i++) {
    const dx = wx - a.x[i], dy = wy - a.y[i], c = Math.cos(a.heading[i]), s = Math.sin(a.heading[i]);
    const lon = dx * c + dy * s, lat = -dx * s + dy * c;
    const pad = 3 / S.view.scale;
    if (Math.abs(lon) <= a.length[i] / 2 + pad && Math.abs(lat) <= a.width[i] / 2 + pad) {
      S.agent = a.id[i]; $("followed").textContent = a.id[i]; redraw(); return;
    }
  }
  for (const p of f.top) { // a pair line within 4 px
    const [x1, y1] = toScreen(a.x[p.a], a.y[p.a]), [x2, y2] = toScreen(a.x[p.b], a.y[p.b]);
    const len2 = (x2 - x1) ** 2 + (y2 - y1) ** 2 || 1;
    const t = Math.max(0, Math.min(1, ((px - x1) * (x2 - x1) + (py - y1) * (y2 - y1)) / len2));
    if (Math.hypot(px - x1 - t * (x2 - x1), py - y1 - t * (y2 - y1)) <= 4) { choosePair(p.ego, p.other); return; }
  }
}

// -- the pair plot: one strip per measure over the last 30 s ----------------------------
function drawPlot() {
  const c = $("plot"), g = c.getContext("2d"), s = S.series;
  g.clearRect(0, 0, c.width, c.height);
  if (!s || !s.time.length) { g.fillStyle = "#9aa0a6"; g.fillText("no values for this pair yet", 10, 20); return; }
  const wanted = [S.measure, "field", "ttc_2d", "ttc", "thw", "distance"];
  const names = [...new Set(wanted)].filter((n) => s.series[n] && s.series[n].some((v) => v !== null)).slice(0, 4);
  const t1 = s.time[s.time.length - 1], t0 = t1 - 30, strip = c.height / Math.max(names.length, 1);
  names.forEach((name, k) => {
    const vals = s.series[name], top = k * strip, finite = vals.filter((v) => v !== null);
    const lo = Math.min(...finite), hi = Math.max(...finite), span = hi - lo || 1;
    g.strokeStyle = "#3c4043"; g.strokeRect(0.5, top + 0.5, c.width - 1, strip - 1);
    g.strokeStyle = "#8ab4f8"; g.lineWidth = 1.5; g.beginPath();
    let started = false;
    vals.forEach((v, i) => {
      if (v === null) { started = false; return; }
      const x = ((s.time[i] - t0) / 30) * (c.width - 4) + 2, y = top + strip - 4 - ((v - lo) / span) * (strip - 18);
      if (started) g.lineTo(x, y); else { g.moveTo(x, y); started = true; }
    });
    g.stroke();
    g.fillStyle = "#e8eaed";
    g.fillText(`${name}: ${fmt(finite[finite.length - 1])} (${fmt(lo)}..${fmt(hi)})`, 6, top + 12);
  });
}

// -- live: the websocket; data: the slider ----------------------------------------------
function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  S.ws = ws;
  ws.onopen = () => watch();
  ws.onmessage = (e) => {
    const m = JSON.parse(e.data);
    if (m.type === "runs") {
      // the server's error for this page's setting stays shown until a frame is drawn
      if (m.connection) message(S.error || m.connection.message, !S.error && m.connection.reached);
      showRuns(m.runs); // after: a run that is not there says so over the connection line
    } else if (m.type === "frame") {
      if (m.run === S.run) { S.pending = m; schedule(); }
      else ws.send(JSON.stringify({ type: "ack", step: m.step }));
    } else if (m.type === "alerts") showAlerts(m.alerts);
    else if (m.type === "error") { S.error = m.error; message(m.error); } // e.g. ?measure=ego_id
  };
  ws.onclose = (e) => {
    // the server's reason when it ended this page (it could not send to it), else it has gone
    message(e.reason || "the dashboard server has gone; reload the page when it is back");
  };
}
async function seek(step) {
  S.seekWanted = step;
  if (S.seekBusy) return; // one request at a time; the newest wanted step wins
  S.seekBusy = true;
  try {
    while (S.seekWanted !== null) {
      const k = S.seekWanted; S.seekWanted = null;
      const r = await fetch(`/api/frame?run=${encodeURIComponent(S.run)}&step=${k}&measure=${encodeURIComponent(S.measure)}&top=${S.top}`);
      if (!r.ok) { message(`step ${k}: ${(await r.json()).error}`); continue; }
      S.pending = await r.json();
      render();
      $("slider-label").textContent = `step ${S.frame.step} · ${fmt(S.frame.time)} s`;
      if (S.pair) loadPair();
    }
  } finally { S.seekBusy = false; }
}

async function start() {
  const info = await (await fetch("/api/info")).json();
  S.mode = info.mode;
  $("mode").textContent = info.mode === "live" ? "live over Zenoh" : "stored run (Parquet)";
  if (info.mode === "data") {
    const run = info.runs[0], slider = $("slider");
    $("timeline").hidden = false;
    slider.min = run.first_step; slider.max = run.last_step;
    slider.value = params.get("step") || run.first_step;
    slider.oninput = () => seek(Number(slider.value));
    $("pause").hidden = true;
    S.runs = info.runs;
    chooseRun(run.run_id);
    showRuns(info.runs);
  } else {
    if (info.connection) message(info.connection.message, info.connection.reached);
    if (params.get("run")) chooseRun(params.get("run")); // asked for before it appears
    connect();
    setInterval(() => { if (S.pair && !S.paused) loadPair(); }, 1000);
  }
  resize();
}

$("measure").onchange = (e) => { S.measure = e.target.value; watch(); };
$("top").onchange = (e) => { S.top = Math.max(0, Number(e.target.value) || 0); watch(); };
$("pause").onclick = (e) => {
  S.paused = !S.paused;
  e.target.textContent = S.paused ? "resume" : "pause";
  e.target.setAttribute("aria-pressed", String(S.paused));
  watch();
};
$("fit").onclick = fit;
$("zoom-in").onclick = () => zoom(1.5);
$("zoom-out").onclick = () => zoom(1 / 1.5);
$("follow").onchange = (e) => { S.follow = e.target.checked; };
map.addEventListener("wheel", (e) => { e.preventDefault(); zoom(Math.exp(-e.deltaY * 0.002), e.offsetX, e.offsetY); }, { passive: false });
let drag = null;
map.addEventListener("mousedown", (e) => { drag = { x: e.offsetX, y: e.offsetY, moved: false }; });
map.addEventListener("mousemove", (e) => {
  if (!drag || !S.view) return;
  const dx = e.offsetX - drag.x, dy = e.offsetY - drag.y;
  if (Math.abs(dx) + Math.abs(dy) > 2) drag.moved = true;
  if (drag.moved) { S.view.cx -= dx / S.view.scale; S.view.cy += dy / S.view.scale; drag.x = e.offsetX; drag.y = e.offsetY; redraw(); }
});
map.addEventListener("mouseup", (e) => { if (drag && !drag.moved) hitTest(e.offsetX, e.offsetY); drag = null; });
window.addEventListener("resize", resize);
start();
