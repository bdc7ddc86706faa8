/* leafgrow dashboard: a small single-page app, plain JS, no build step.
 * Pages (hash routes): #/ farm overview, #/plants/<id>, #/scans/<id>, #/alerts, #/signin.
 * The API key is kept in localStorage and sent as "Authorization: Bearer <key>" with every request;
 * images are fetched the same way and shown through object URLs. */
"use strict";

const KEY_STORE = "leafgrow.apiKey";
const API = "/api/v1";
// Same palette as service/web/overlay.py: a leaf keeps its colour in the chart and on the scan image.
const PALETTE = ["#2e8b57", "#e69f00", "#0072b2", "#cc79a7", "#d55e00", "#56b4e9", "#7570b3", "#a6761d",
  "#1b9e77", "#e7298a", "#66a61e", "#5a5a5a"];
const METRICS = {
  length_mm: { label: "Length", unit: "mm" },
  width_mm: { label: "Width", unit: "mm" },
  area_mm2: { label: "Area", unit: "mm²" },
  surface_length_mm: { label: "Surface length", unit: "mm" },
  height: { label: "Plant height", unit: "mm" },
};
const ALERT_KINDS = {
  leaf_shrink: { title: "Leaf got smaller", icon: "↓" },
  height_drop: { title: "Plant height dropped", icon: "↓" },
  leaf_disappeared: { title: "Leaf no longer seen", icon: "?" },
  overdue_scan: { title: "Scan overdue", icon: "⏱" },
  leaf_wilting: { title: "Leaves drooping (wilting?)", icon: "↘" },
};
const FLAG_TEXT = {
  border: "touches the image edge", occluded: "partly hidden", too_few_points: "too few points",
  fit_failed: "could not be measured", curled: "curled", low_inliers: "uneven surface",
  depth_filled: "mostly without depth (shape from the fit)",
  end_filled: "an end without depth (usually short)", drooped: "drooping with its compound leaf",
  ambiguous: "identity unsure (another leaf fits its place better)",
  soft_end: "an end not at a depth edge (where it ends is less sure)",
};
const UNRELIABLE = new Set(["border", "occluded", "too_few_points", "fit_failed", "end_filled", "drooped"]);

/* ---------- small helpers ---------- */

function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") el.className = v;
    else if (k === "style") el.style.cssText = v;
    else if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(el.dataset, v);
    else el.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

const colourOf = (number) => PALETTE[((Math.max(number || 1, 1) - 1) % PALETTE.length)];
const parseDate = (s) => (s ? new Date(s) : null);
const fmtDate = (s) => (s ? parseDate(s).toLocaleDateString(undefined, { day: "numeric", month: "short", year: "numeric" }) : "—");
const fmtDateTime = (s) => (s ? parseDate(s).toLocaleString(undefined, { day: "numeric", month: "short", year: "numeric", hour: "2-digit", minute: "2-digit" }) : "—");
function fmtAgo(s) {
  if (!s) return "never";
  const days = (Date.now() - parseDate(s).getTime()) / 86400000;
  if (days < 0) return "in the future";
  if (days < 1 / 24) return "just now";
  if (days < 1) return `${Math.round(days * 24)} h ago`;
  if (days < 2) return "yesterday";
  if (days < 60) return `${Math.round(days)} days ago`;
  return fmtDate(s);
}
function fmtNum(v, unit, digits) {
  if (v === null || v === undefined || !isFinite(v)) return "—";
  const d = digits !== undefined ? digits : Math.abs(v) >= 100 ? 0 : 1;
  return `${Number(v).toLocaleString(undefined, { minimumFractionDigits: d, maximumFractionDigits: d })}${unit ? " " + unit : ""}`;
}
// Plotly date axes want local "YYYY-MM-DD HH:MM:SS" strings.
function plotDate(s) {
  const d = parseDate(s);
  const p = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`;
}
const flagText = (flags) => (flags || []).map((f) => FLAG_TEXT[f] || f.replace(/_/g, " ")).join(", ");

function statusBadge(scan) {
  const map = { done: ["Measured", ""], failed: ["Failed", "bad"], queued: ["Waiting", "grey"], processing: ["Measuring", "info"] };
  const [text, cls] = map[scan.status] || [scan.status, "grey"];
  return h("span", { class: `badge ${cls}` }, text);
}
function progressBar(scan) {
  const pct = Math.max(0, Math.min(100, scan.progress || 0));
  return h("div", { class: "progress", title: `${scan.stage} ${pct}%` },
    h("div", { class: "bar" }, h("span", { style: `width:${pct}%` })),
    h("span", { class: "small muted" }, `${stageText(scan.stage)} · ${Math.round(pct)}%`));
}
const stageText = (stage) => ({ queued: "waiting", reading: "reading files", detecting: "finding leaves",
  measuring: "measuring", tracking: "matching leaves", alerts: "checking alerts", done: "done" }[stage] || stage || "");

/* ---------- API ---------- */

class ApiError extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}
const getKey = () => localStorage.getItem(KEY_STORE);

async function apiFetch(path, opts = {}) {
  const headers = Object.assign({ Authorization: `Bearer ${getKey()}` }, opts.headers || {});
  const res = await fetch(API + path, Object.assign({}, opts, { headers }));
  if (res.status === 401) {
    localStorage.removeItem(KEY_STORE);
    location.hash = "#/signin?expired=1";
    throw new ApiError(401, "Please sign in again.");
  }
  if (!res.ok) {
    let detail = `${res.status} ${res.statusText}`;
    try { detail = (await res.json()).detail || detail; } catch (e) { /* not JSON */ }
    throw new ApiError(res.status, detail);
  }
  return res;
}
const api = async (path, opts) => (await apiFetch(path, opts)).json();

/* ---------- page lifecycle: timers and object URLs are released when the page changes ---------- */

let page = { timers: [], urls: [], alive: true };
function newPage() {
  page.alive = false;
  page.timers.forEach(clearTimeout);
  page.urls.forEach((u) => URL.revokeObjectURL(u));
  page = { timers: [], urls: [], alive: true };
  return page;
}
function poll(pg, fn, delayFn) {
  const tick = async () => {
    if (!pg.alive) return;
    let delay = 15000;
    try { delay = await fn(); } catch (e) { if (!(e instanceof ApiError && e.status === 401)) console.warn("poll failed:", e.message); }
    if (pg.alive) pg.timers.push(setTimeout(tick, delay || (delayFn ? delayFn() : 15000)));
  };
  return tick();
}

const app = () => document.getElementById("app");
function show(...nodes) { const root = app(); root.replaceChildren(...nodes); }
function errorBox(err) {
  return h("div", { class: "notice bad" }, err instanceof ApiError && err.status === 404 ? "Not found (or not part of this farm)." : `Something went wrong: ${err.message}`);
}

/* ---------- sign in ---------- */

function renderSignIn(params) {
  document.getElementById("nav").hidden = true;
  const msg = h("p", { class: "error", hidden: !params.get("expired") }, params.get("expired") ? "That key is not valid any more. Please sign in again." : "");
  const input = h("input", { id: "api-key", type: "password", autocomplete: "off", spellcheck: "false", placeholder: "lg_…", required: true });
  const form = h("form", { class: "card signin", onsubmit: async (ev) => {
    ev.preventDefault();
    const key = input.value.trim();
    if (!key) return;
    try {
      const res = await fetch(`${API}/plants`, { headers: { Authorization: `Bearer ${key}` } });
      if (!res.ok) {
        msg.hidden = false;
        msg.textContent = res.status === 401 ? "This key was not recognised." : res.status === 403 ? "This key may not read farm data." : `Sign-in failed (${res.status}).`;
        return;
      }
      localStorage.setItem(KEY_STORE, key);
      location.hash = "#/";
    } catch (e) {
      msg.hidden = false;
      msg.textContent = `Cannot reach the server: ${e.message}`;
    }
  } },
  h("h1", {}, "Sign in"),
  h("p", { class: "muted" }, "Paste your farm's API key. It is kept only in this browser."),
  msg,
  h("label", { for: "api-key" }, "API key"), input,
  h("button", { class: "btn", type: "submit", id: "signin-submit" }, "Sign in"));
  show(form);
  input.focus();
}

/* ---------- farm overview ---------- */

async function renderOverview(pg) {
  const stats = h("div", { class: "stats" });
  const active = h("div", {}, h("p", { class: "muted" }, "Loading…"));
  const plantsBox = h("div", { class: "table-wrap" }, h("p", { class: "muted" }, "Loading…"));
  const recent = h("div", { class: "table-wrap" });
  show(
    h("div", { class: "page-head" }, h("div", {}, h("h1", {}, "Farm overview"), h("p", { class: "muted", style: "margin:0" }, "All plants, their latest scans and anything that needs a look."))),
    stats,
    h("section", { class: "card", id: "in-progress" }, h("div", { class: "card-head" }, h("h2", {}, "Scans in progress")), active),
    h("section", { class: "card" }, h("div", { class: "card-head" }, h("h2", {}, "Plants")), plantsBox),
    h("section", { class: "card" }, h("div", { class: "card-head" }, h("h2", {}, "Latest scans")), recent),
  );
  await poll(pg, async () => {
    const [plants, running, latest, alerts] = await Promise.all([
      api("/plants"), api("/dashboard/scans?active=true&limit=50"), api("/dashboard/scans?limit=8"), api("/alerts?status=open&limit=1000"),
    ]);
    if (!pg.alive) return 0;
    const items = plants.items;
    const overdue = items.filter((p) => p.overdue).length;
    stats.replaceChildren(
      stat("Plants", items.length, ""),
      stat("Open alerts", alerts.items.length, alerts.items.length ? "bad" : "good", "#/alerts"),
      stat("Overdue scans", overdue, overdue ? "warn" : "good"),
      stat("Scans in progress", running.items.length, running.items.length ? "" : "good"),
    );
    active.replaceChildren(running.items.length ? scanTable(running.items, { plant: true, progress: true }) : h("p", { class: "empty" }, "No scans are being measured right now."));
    plantsBox.replaceChildren(items.length ? plantsTable(items) : h("p", { class: "empty" }, "No plants yet. Upload a scan to get started."));
    recent.replaceChildren(latest.items.length ? scanTable(latest.items, { plant: true }) : h("p", { class: "empty" }, "No scans yet."));
    setAlertCount(alerts.items.length);
    pg.ready = true;
    document.body.dataset.page = "overview";
    return running.items.length ? 2000 : 10000;
  });
}

function stat(label, value, cls, href) {
  const inner = [h("div", { class: "value" }, String(value)), h("div", { class: "label" }, label)];
  return href ? h("a", { class: `stat ${cls}`, href, style: "color:inherit;text-decoration:none" }, ...inner) : h("div", { class: `stat ${cls}` }, ...inner);
}

function plantsTable(items) {
  return h("table", { id: "plants-table" },
    h("thead", {}, h("tr", {}, h("th", {}, "Plant"), h("th", { class: "hide-sm" }, "Variety"), h("th", { class: "hide-sm" }, "Location"), h("th", {}, "Last scan"),
      h("th", { class: "num" }, "Scans"), h("th", { class: "num" }, "Leaves"), h("th", {}, "Alerts"), h("th", {}, "Schedule"))),
    h("tbody", {}, items.map((p) => h("tr", { class: "clickable", onclick: () => { location.hash = `#/plants/${p.id}`; } },
      h("td", {}, h("a", { href: `#/plants/${p.id}` }, p.code)),
      h("td", { class: "hide-sm" }, p.cultivar || "—"), h("td", { class: "hide-sm" }, p.location || "—"),
      h("td", { title: fmtDateTime(p.last_scan_at) }, p.last_scan_at ? `${fmtDate(p.last_scan_at)} ` : "never", p.last_scan_at ? h("span", { class: "muted small" }, `(${fmtAgo(p.last_scan_at)})`) : null),
      h("td", { class: "num" }, p.scan_count), h("td", { class: "num" }, p.leaf_count),
      h("td", {}, p.open_alerts ? h("span", { class: "badge bad" }, `${p.open_alerts} open`) : h("span", { class: "muted" }, "none")),
      h("td", {}, p.overdue ? h("span", { class: "badge warn" }, "Scan overdue") : p.last_scan_at ? h("span", { class: "badge" }, "On schedule") : h("span", { class: "badge grey" }, "No scans"))))));
}

function scanTable(scans, opts = {}) {
  return h("table", {},
    h("thead", {}, h("tr", {}, opts.plant ? h("th", {}, "Plant") : null, h("th", {}, "Captured"), h("th", {}, "Status"),
      h("th", { class: "num hide-sm" }, "Leaves"), h("th", { class: "num hide-sm" }, "Height"), h("th", {}, opts.progress ? "Progress" : "Notes"))),
    h("tbody", {}, scans.map((s) => h("tr", { class: "clickable", dataset: { scanId: s.id }, onclick: () => { location.hash = `#/scans/${s.id}`; } },
      opts.plant ? h("td", {}, h("a", { href: `#/plants/${s.plant_id}`, onclick: (e) => e.stopPropagation() }, s.plant_code || "plant")) : null,
      h("td", {}, h("a", { href: `#/scans/${s.id}`, onclick: (e) => e.stopPropagation() }, fmtDateTime(s.captured_at))),
      h("td", {}, statusBadge(s)),
      h("td", { class: "num hide-sm" }, s.leaf_count ?? "—"),
      h("td", { class: "num hide-sm" }, fmtNum(s.plant_height_mm, "mm")),
      h("td", { class: "wrap" }, (s.status === "queued" || s.status === "processing") ? progressBar(s) : s.error ? h("span", { class: "small", style: "color:var(--red)" }, s.error) : "")))));
}

/* ---------- plant page ---------- */

async function renderPlant(pg, plantId) {
  const state = { metric: "length_mm", growth: {}, scans: null, alerts: [] };
  const [plant, leaves] = await Promise.all([api(`/plants/${plantId}`), api(`/plants/${plantId}/leaves`)]);
  if (!pg.alive) return;
  const chartDiv = h("div", { class: "chart", id: "growth-chart" });
  const chartNote = h("p", { class: "chart-note" });
  const seg = h("div", { class: "segmented", role: "tablist", id: "metric-switch" }, Object.entries(METRICS).map(([m, def]) =>
    h("button", { type: "button", dataset: { metric: m }, class: m === state.metric ? "on" : "", onclick: () => { state.metric = m; updateSeg(); drawChart(); } }, def.label)));
  const updateSeg = () => seg.querySelectorAll("button").forEach((b) => b.classList.toggle("on", b.dataset.metric === state.metric));
  const csvBtn = h("button", { class: "btn secondary", type: "button", id: "csv-download", onclick: () => downloadCsv(plant, csvBtn) }, "Download table (CSV)");
  const leavesBox = h("div", { class: "table-wrap" });
  const scansBox = h("div", { class: "table-wrap" });
  const alertsBox = h("div", {});
  show(
    h("div", { class: "crumbs" }, h("a", { href: "#/" }, "Farm"), " / ", plant.code),
    h("div", { class: "page-head" },
      h("div", {}, h("h1", {}, `Plant ${plant.code}`),
        h("p", { class: "muted", style: "margin:0" }, [plant.cultivar, plant.location, plant.planted_at ? `planted ${fmtDate(plant.planted_at)}` : null].filter(Boolean).join(" · ") || "No details recorded")),
      h("div", {}, plant.overdue ? h("span", { class: "badge warn" }, "Scan overdue") : null)),
    h("div", { class: "stats" },
      stat("Leaves tracked", plant.leaf_count, ""), stat("Scans", plant.scan_count, ""),
      stat("Last scan", plant.last_scan_at ? fmtAgo(plant.last_scan_at) : "never", plant.overdue ? "warn" : ""),
      stat("Open alerts", plant.open_alerts, plant.open_alerts ? "bad" : "good", "#/alerts")),
    alertsBox,
    h("section", { class: "card" }, h("div", { class: "card-head" }, h("h2", {}, "Growth"), h("div", { style: "display:flex;gap:.6rem;flex-wrap:wrap;align-items:center" }, seg, csvBtn)), chartDiv, chartNote),
    h("section", { class: "card" }, h("div", { class: "card-head" }, h("h2", {}, "Leaves")), leavesBox),
    h("section", { class: "card" }, h("div", { class: "card-head" }, h("h2", {}, "Scan history")), scansBox),
  );
  document.body.dataset.page = "plant";

  async function growthFor(metric) {
    const m = metric === "height" ? "length_mm" : metric;
    if (!state.growth[m]) state.growth[m] = await api(`/plants/${plantId}/growth?metric=${m}`);
    return state.growth[m];
  }

  async function drawChart() {
    const metric = state.metric;
    const g = await growthFor(metric);
    if (!pg.alive || metric !== state.metric) return;
    const { traces, note } = metric === "height" ? heightTraces(g, state.alerts) : leafTraces(g, metric, state.alerts);
    const def = METRICS[metric];
    const layout = {
      margin: { l: 60, r: 20, t: 10, b: 50 }, height: chartDiv.clientHeight || 430,
      font: { family: getComputedStyle(document.documentElement).fontFamily, size: 13, color: "#1f2b22" },
      paper_bgcolor: "#fff", plot_bgcolor: "#fff", hovermode: "closest",
      xaxis: { type: "date", gridcolor: "#edf1ea", linecolor: "#cfd8cc", tickformat: "%d %b" },
      yaxis: { title: { text: `${def.label} (${def.unit})` }, gridcolor: "#edf1ea", linecolor: "#cfd8cc", rangemode: "tozero", zeroline: false },
      legend: { orientation: "h", y: -0.16, x: 0 },
      showlegend: true,
    };
    if (!traces.length) layout.annotations = [{ text: "No measurements yet", showarrow: false, xref: "paper", yref: "paper", x: 0.5, y: 0.5, font: { size: 16, color: "#5f6d63" } }];
    await Plotly.react(chartDiv, traces, layout, { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["lasso2d", "select2d", "autoScale2d"] });
    chartDiv.dataset.metric = metric;
    chartDiv.dataset.state = "ready";
    chartNote.textContent = note;
  }

  async function refresh() {
    const [scans, alerts, lv] = await Promise.all([api(`/plants/${plantId}/scans`), api(`/alerts?plant_id=${plantId}&limit=1000`), api(`/plants/${plantId}/leaves`)]);
    if (!pg.alive) return 0;
    const finishedChanged = state.scans === null || JSON.stringify(scans.items.map((s) => [s.id, s.status])) !== JSON.stringify(state.scans.map((s) => [s.id, s.status]));
    state.scans = scans.items;
    state.alerts = alerts.items;
    if (finishedChanged) {
      state.growth = {};
      const gl = await growthFor("length_mm");
      const corrected = () => { state.scans = null; return refresh(); };
      leavesBox.replaceChildren(lv.items.length ? leavesTable(lv.items, gl, alerts.items, corrected) : h("p", { class: "empty" }, "No leaves measured yet."));
      await drawChart();
    }
    scansBox.replaceChildren(scans.items.length ? scanTable(scans.items, { progress: scans.items.some((s) => s.status === "queued" || s.status === "processing") }) : h("p", { class: "empty" }, "No scans yet."));
    const open = alerts.items.filter((a) => a.status === "open");
    alertsBox.replaceChildren(open.length ? h("div", { class: "notice warn", id: "plant-alerts" }, `${open.length} open alert${open.length > 1 ? "s" : ""}: `,
      open.slice(0, 3).map((a) => (ALERT_KINDS[a.kind] || { title: a.kind }).title.toLowerCase()).join(", "), open.length > 3 ? "…" : "", " — ", h("a", { href: "#/alerts" }, "review alerts")) : "");
    pg.ready = true;
    return scans.items.some((s) => s.status === "queued" || s.status === "processing") ? 2000 : 30000;
  }
  leavesBox.replaceChildren(h("p", { class: "muted" }, leaves.items.length ? "Loading…" : "No leaves measured yet."));
  await poll(pg, refresh);
}

function sigmaOf(o, metric) {
  if (metric === "length_mm" || metric === "surface_length_mm") return o.length_sigma_mm;
  if (metric === "width_mm") return o.width_sigma_mm;
  if (metric === "area_mm2") {
    // Area ~ L * W: relative errors add in quadrature.
    if (!o.length_mm || !o.width_mm || o.length_sigma_mm == null || o.width_sigma_mm == null) return null;
    return o.area_mm2 * Math.hypot(o.length_sigma_mm / o.length_mm, o.width_sigma_mm / o.width_mm);
  }
  return null;
}

function hexToRgba(hex, a) {
  const n = parseInt(hex.slice(1), 16);
  return `rgba(${(n >> 16) & 255},${(n >> 8) & 255},${n & 255},${a})`;
}

function leafTraces(g, metric, plantAlerts) {
  const def = METRICS[metric];
  const traces = [];
  const alertX = [], alertY = [], alertText = [];
  const alertsById = new Map(plantAlerts.map((a) => [a.id, a]));
  for (const leaf of g.leaves) {
    const colour = colourOf(leaf.number);
    const obs = leaf.observations.filter((o) => o[metric] !== null && o[metric] !== undefined);
    if (!obs.length) continue;
    const x = obs.map((o) => plotDate(o.captured_at));
    const y = obs.map((o) => o[metric]);
    const s = obs.map((o) => sigmaOf(o, metric));
    const group = leaf.leaf_id;
    if (s.some((v) => v !== null && v !== undefined)) {
      const up = y.map((v, i) => v + (s[i] || 0));
      const lo = y.map((v, i) => Math.max(0, v - (s[i] || 0)));
      traces.push({ x, y: up, type: "scatter", mode: "lines", line: { width: 0, color: colour }, hoverinfo: "skip", showlegend: false, legendgroup: group, meta: { kind: "band", leaf_id: leaf.leaf_id } });
      traces.push({ x, y: lo, type: "scatter", mode: "lines", line: { width: 0, color: colour }, fill: "tonexty", fillcolor: hexToRgba(colour, 0.16), hoverinfo: "skip", showlegend: false, legendgroup: group, meta: { kind: "band", leaf_id: leaf.leaf_id } });
    }
    const flagged = obs.map((o) => (o.flags || []).some((f) => UNRELIABLE.has(f)));
    // scans that could not see the leaf (out of the image, or hidden): the curve breaks there (a null point)
    // and a hollow grey circle marks the gap, at the size between its neighbours
    const gaps = (leaf.out_of_view || []).map((v) => ({ t: parseDate(v.captured_at).getTime(), v }));
    const rows = obs.map((o, i) => ({ t: parseDate(o.captured_at).getTime(), i })).concat(gaps).sort((a, b) => a.t - b.t);
    traces.push({
      x: rows.map((r) => (r.v ? plotDate(r.v.captured_at) : x[r.i])), y: rows.map((r) => (r.v ? null : y[r.i])),
      type: "scatter", mode: "lines+markers", name: leaf.name || "leaf", legendgroup: group, connectgaps: false,
      line: { color: colour, width: 2.5 },
      marker: { color: rows.map((r) => (r.v || flagged[r.i] ? "#fff" : colour)), size: 8, line: { color: colour, width: 2 } },
      customdata: rows.map((r) => (r.v ? ["", ""] : [s[r.i] == null ? "" : ` ± ${fmtNum(s[r.i], "")}`, obs[r.i].flags && obs[r.i].flags.length ? `<br>${flagText(obs[r.i].flags)}` : ""])),
      hovertemplate: `<b>${leaf.name}</b> %{x|%d %b %Y}<br>${def.label}: %{y:.1f}%{customdata[0]} ${def.unit}%{customdata[1]}<extra></extra>`,
      meta: { kind: "leaf", leaf_id: leaf.leaf_id },
    });
    if (gaps.length) {
      const at = (t) => {
        const before = rows.filter((r) => !r.v && r.t <= t).pop(), after = rows.find((r) => !r.v && r.t >= t);
        const a = before || after, b = after || before;
        return a.t === b.t ? y[a.i] : y[a.i] + (y[b.i] - y[a.i]) * (t - a.t) / (b.t - a.t);
      };
      traces.push({
        x: gaps.map((g) => plotDate(g.v.captured_at)), y: gaps.map((g) => at(g.t)), type: "scatter", mode: "markers",
        legendgroup: group, showlegend: false, marker: { symbol: "circle-open", size: 11, color: "#8a8a8a", line: { width: 2, dash: "dot" } },
        text: gaps.map((g) => (g.v.view === "hidden" ? "hidden behind nearer leaves" : "out of the camera's view")),
        hovertemplate: `<b>${leaf.name}</b> %{x|%d %b %Y}<br>not seen: %{text}<extra></extra>`,
        meta: { kind: "out_of_view", leaf_id: leaf.leaf_id },
      });
    }
    const m = leaf.model;
    if (m && m.ok && m.inflection_date && isFinite(m.rate_per_day) && isFinite(m.final_size)) {
      const t0 = parseDate(obs[0].captured_at).getTime(), t1 = parseDate(obs[obs.length - 1].captured_at).getTime() + 7 * 86400000;
      const ti = parseDate(m.inflection_date).getTime();
      const xs = [], ys = [];
      for (let k = 0; k <= 40; k++) {
        const t = t0 + (t1 - t0) * k / 40;
        xs.push(plotDate(new Date(t).toISOString()));
        ys.push(m.final_size / (1 + Math.exp(-m.rate_per_day * (t - ti) / 86400000)));
      }
      traces.push({ x: xs, y: ys, type: "scatter", mode: "lines", line: { color: colour, width: 1.2, dash: "dot" }, legendgroup: group, showlegend: false, hoverinfo: "skip", meta: { kind: "model", leaf_id: leaf.leaf_id } });
    }
    for (const a of leaf.alerts) {
      const full = alertsById.get(a.id) || a;
      let o = obs.find((ob) => ob.scan_id === a.scan_id);
      if (!o && a.kind === "leaf_disappeared") o = obs[obs.length - 1];
      if (!o) continue;
      alertX.push(plotDate(o.captured_at)); alertY.push(o[metric]);
      alertText.push(`<b>${(ALERT_KINDS[a.kind] || { title: a.kind }).title}</b> · ${leaf.name}<br>${a.status}${full.message ? "<br>" + escapeHtml(full.message) : ""}`);
    }
  }
  if (alertX.length) {
    traces.push({ x: alertX, y: alertY, type: "scatter", mode: "markers", name: "Alert", text: alertText, hovertemplate: "%{text}<extra></extra>",
      marker: { symbol: "circle-open", size: 20, color: "#b3261e", line: { color: "#b3261e", width: 3 } }, meta: { kind: "alerts" } });
  }
  const note = `Shaded band: measurement uncertainty (± 1σ)${metric === "area_mm2" ? ", from the length and width uncertainty" : ""}. ` +
    "Dotted: fitted growth curve, one week ahead. Red rings: alerts. Hollow points are less reliable (leaf at the image edge or partly hidden). " +
    "Grey rings in a gap: scans that could not see the leaf (out of view, or hidden behind nearer leaves).";
  return { traces, note };
}

function heightTraces(g, plantAlerts) {
  const pts = g.height.filter((p) => p.height_mm !== null && p.height_mm !== undefined);
  const traces = [];
  if (pts.length) {
    traces.push({ x: pts.map((p) => plotDate(p.captured_at)), y: pts.map((p) => p.height_mm), type: "scatter", mode: "lines+markers", name: "Plant height",
      line: { color: "#2e7d4f", width: 2.5 }, marker: { size: 8, color: "#2e7d4f" }, hovertemplate: "%{x|%d %b %Y}<br>Height: %{y:.0f} mm<extra></extra>", meta: { kind: "height" } });
    const drops = plantAlerts.filter((a) => a.kind === "height_drop").map((a) => [a, pts.find((p) => p.scan_id === a.scan_id)]).filter(([, p]) => p);
    if (drops.length) {
      traces.push({ x: drops.map(([, p]) => plotDate(p.captured_at)), y: drops.map(([, p]) => p.height_mm), type: "scatter", mode: "markers", name: "Alert",
        text: drops.map(([a]) => `<b>Plant height dropped</b><br>${a.status}`), hovertemplate: "%{text}<extra></extra>",
        marker: { symbol: "circle-open", size: 20, color: "#b3261e", line: { color: "#b3261e", width: 3 } }, meta: { kind: "alerts" } });
    }
  }
  const rate = g.height_weekly_growth_rate_mm;
  return { traces, note: rate != null && isFinite(rate) ? `Height grows about ${fmtNum(rate, "mm")} per week.` : "Plant height per scan." };
}

function escapeHtml(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}

// Tracker corrections for one leaf: split its curve from a date on (the tracker joined two leaves), or
// merge it into another leaf (the tracker split one leaf). The API refuses what cannot be true (409).
function correctionBox(lf, items, obsDates, onDone) {
  const msg = h("span", { class: "small fix-msg" });
  const fail = (e) => {
    if (e instanceof ApiError && e.status === 401) return;
    msg.textContent = e.status === 403 ? "This key can only read; an admin key is needed to correct leaves." : e.message;
    msg.style.color = "var(--red)";
  };
  const run = async (btn, path, body) => {
    btn.disabled = true;
    msg.textContent = "Saving…";
    msg.style.color = "";
    try {
      await api(path, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
      await onDone();
    } catch (e) {
      btn.disabled = false;
      fail(e);
    }
  };
  const splitDates = obsDates.slice(1);
  const splitSel = h("select", { dataset: { splitFrom: lf.leaf_id }, "aria-label": `split ${lf.name} from` },
    splitDates.map((d) => h("option", { value: d }, fmtDate(d))));
  const splitBtn = h("button", { class: "btn secondary", type: "button", dataset: { split: lf.leaf_id },
    onclick: () => run(splitBtn, `/leaves/${lf.leaf_id}/split`, { from_captured_at: splitSel.value }) }, "Split");
  const others = items.filter((o) => o.leaf_id !== lf.leaf_id && o.status !== "merged");
  const mergeSel = h("select", { dataset: { mergeInto: lf.leaf_id }, "aria-label": `merge ${lf.name} into` },
    others.map((o) => h("option", { value: o.leaf_id }, o.name)));
  const mergeBtn = h("button", { class: "btn secondary", type: "button", dataset: { merge: lf.leaf_id },
    onclick: () => run(mergeBtn, `/leaves/${lf.leaf_id}/merge`, { into: mergeSel.value }) }, "Merge");
  return h("details", { class: "fix", dataset: { fix: lf.leaf_id } }, h("summary", {}, "Correct"),
    h("div", { class: "fix-body" },
      splitDates.length ? h("label", {}, "New leaf from ", splitSel, " ", splitBtn) : h("span", { class: "small muted" }, "Seen once: nothing to split."),
      others.length ? h("label", {}, "Same leaf as ", mergeSel, " ", mergeBtn) : null,
      msg));
}

function leavesTable(items, growthLen, alerts, onCorrected) {
  const models = new Map(growthLen.leaves.map((l) => [l.leaf_id, l.model]));
  const dates = new Map(growthLen.leaves.map((l) => [l.leaf_id, l.observations.map((o) => o.captured_at)]));
  const openByLeaf = new Map();
  alerts.filter((a) => a.status === "open" && a.leaf_id).forEach((a) => openByLeaf.set(a.leaf_id, (openByLeaf.get(a.leaf_id) || 0) + 1));
  return h("table", { id: "leaves-table" },
    h("thead", {}, h("tr", {}, h("th", {}, "Leaf"), h("th", {}, "Status"), h("th", {}, "First seen"), h("th", {}, "Last seen"),
      h("th", { class: "num" }, "Length"), h("th", { class: "num" }, "Width"), h("th", { class: "num" }, "Area"),
      h("th", { class: "num" }, "Length gain / week"), h("th", { class: "num" }, "Expected length"), h("th", {}, "Notes"), h("th", {}, "Tracking"))),
    h("tbody", {}, items.map((lf) => {
      const l = lf.latest || {};
      const m = models.get(lf.leaf_id) || {};
      const open = openByLeaf.get(lf.leaf_id) || 0;
      const statusCls = lf.status === "active" ? "" : "grey";
      return h("tr", {},
        h("td", {}, h("span", { class: "swatch", style: `background:${colourOf(lf.number)}` }), h("b", {}, lf.name)),
        h("td", {}, h("span", { class: `badge ${statusCls}` }, lf.status === "active" ? "Growing" : lf.status)),
        h("td", {}, fmtDate(lf.first_seen_at)), h("td", {}, fmtDate(lf.last_seen_at)),
        h("td", { class: "num" }, fmtNum(l.length_mm, "mm")), h("td", { class: "num" }, fmtNum(l.width_mm, "mm")),
        h("td", { class: "num" }, fmtNum(l.area_mm2 != null ? l.area_mm2 / 100 : null, "cm²")),
        h("td", { class: "num" }, m.weekly_growth_rate != null ? fmtNum(m.weekly_growth_rate, "mm") : "—"),
        h("td", { class: "num" }, m.ok ? fmtNum(m.final_size, "mm") : "—"),
        h("td", { class: "wrap" }, open ? h("span", { class: "badge bad" }, `${open} alert${open > 1 ? "s" : ""}`) : null, " ", h("span", { class: "small muted" }, flagText(l.flags))),
        h("td", {}, correctionBox(lf, items, dates.get(lf.leaf_id) || [], onCorrected)));
    })));
}

async function downloadCsv(plant, btn) {
  btn.disabled = true;
  try {
    const res = await apiFetch(`/plants/${plant.id}/growth?format=csv`);
    const url = URL.createObjectURL(await res.blob());
    const a = h("a", { href: url, download: `${plant.code}-growth.csv`, style: "display:none" });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) alert(`Download failed: ${e.message}`);
  } finally {
    btn.disabled = false;
  }
}

/* ---------- scan page ---------- */

async function renderScan(pg, scanId) {
  const head = h("div", {});
  const imageCard = h("section", { class: "card" });
  const leavesCard = h("section", { class: "card" });
  show(head, h("div", { class: "scan-grid" }, imageCard, leavesCard));
  document.body.dataset.page = "scan";
  let shownDone = false;
  let siblings = null;
  await poll(pg, async () => {
    const scan = await api(`/scans/${scanId}`);
    if (!siblings) siblings = (await api(`/plants/${scan.plant_id}/scans`)).items; // newest first
    if (!pg.alive) return 0;
    const i = siblings.findIndex((s) => s.id === scan.id);
    const older = i >= 0 ? siblings[i + 1] : null, newer = i > 0 ? siblings[i - 1] : null;
    const stepper = h("div", { class: "stepper" },
      older ? h("a", { class: "btn secondary", id: "scan-older", href: `#/scans/${older.id}`, title: fmtDateTime(older.captured_at) }, "← Earlier") : null,
      newer ? h("a", { class: "btn secondary", id: "scan-newer", href: `#/scans/${newer.id}`, title: fmtDateTime(newer.captured_at) }, "Later →") : null);
    head.replaceChildren(
      h("div", { class: "crumbs" }, h("a", { href: "#/" }, "Farm"), " / ", h("a", { href: `#/plants/${scan.plant_id}` }, scan.plant_code || "plant"), " / scan"),
      h("div", { class: "page-head" },
        h("div", {}, h("h1", {}, `Scan of ${scan.plant_code || "plant"}`), h("p", { class: "muted", style: "margin:0" }, `Captured ${fmtDateTime(scan.captured_at)}`)),
        h("div", { class: "stepper" }, statusBadge(scan), stepper)));
    const running = scan.status === "queued" || scan.status === "processing";
    if (running) {
      imageCard.replaceChildren(h("h2", {}, "Measuring…"), progressBar(scan), h("p", { class: "muted small" }, "This page updates by itself."));
      leavesCard.replaceChildren(h("h2", {}, "Leaves"), h("p", { class: "empty" }, "Measurements appear when the scan is done."));
      return 1500;
    }
    if (scan.status === "failed") {
      imageCard.replaceChildren(h("h2", {}, "This scan could not be measured"), h("div", { class: "notice bad" }, scan.error || "Unknown error."));
      leavesCard.replaceChildren(h("h2", {}, "Leaves"), h("p", { class: "empty" }, "No measurements."));
      return 0;
    }
    if (!shownDone) {
      shownDone = true;
      await showScanResult(pg, scan, imageCard, leavesCard);
    }
    return 0; // done: stop polling
  });
}

async function showScanResult(pg, scan, imageCard, leavesCard) {
  const leaves = await api(`/scans/${scan.id}/leaves`);
  if (!pg.alive) return;
  const box = h("div", { class: "overlay-box" }, h("p", { class: "muted" }, "Loading image…"));
  const notice = h("div", {});
  const hasImage = (scan.files || []).some((f) => f.kind === "image");
  imageCard.replaceChildren(h("div", { class: "card-head" }, h("h2", {}, "Leaves found in this scan")), notice, box,
    h("dl", { class: "facts" },
      h("dt", {}, "Leaves"), h("dd", {}, scan.leaf_count ?? leaves.items.length),
      h("dt", {}, "Plant height"), h("dd", {}, fmtNum(scan.plant_height_mm, "mm")),
      h("dt", {}, "Leaf finding"), h("dd", {}, scan.detector && scan.detector.name === "uploaded-masks" ? "masks uploaded with the scan" : (scan.detector && scan.detector.name) || "—"),
      h("dt", {}, "Measured"), h("dd", {}, `${fmtDateTime(scan.finished_at)} · pipeline ${scan.pipeline_version || "?"}`)));
  if (!hasImage) notice.replaceChildren(h("div", { class: "notice", id: "no-image-notice" }, "No colour photo was uploaded with this scan (only a 3D point cloud), so the leaf outlines are drawn on a plain background."));
  try {
    const res = await apiFetch(`/scans/${scan.id}/overlay.png`);
    const url = URL.createObjectURL(await res.blob());
    pg.urls.push(url);
    if (!pg.alive) return;
    const img = h("img", { id: "scan-overlay", dataset: { scanId: scan.id }, src: url, alt: `Scan image with ${leaves.items.length} leaves outlined` });
    box.replaceChildren(img);
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 401)) box.replaceChildren(h("p", { class: "muted", style: "padding:1rem" }, e.status === 404 ? "No leaf outlines are available for this scan." : `The image could not be loaded: ${e.message}`));
  }
  leavesCard.replaceChildren(h("div", { class: "card-head" }, h("h2", {}, "Measurements")),
    leaves.items.length ? h("div", { class: "table-wrap" }, h("table", { id: "scan-leaves" },
      h("thead", {}, h("tr", {}, h("th", {}, "Leaf"), h("th", { class: "num" }, "Length"), h("th", { class: "num" }, "Width"), h("th", { class: "num" }, "Area"), h("th", { class: "num" }, "Along surface"))),
      h("tbody", {}, leaves.items.map((o) => h("tr", {},
        h("td", {}, h("span", { class: "swatch", style: `background:${colourOf(o.leaf_number ?? o.label)}` }), h("b", {}, o.leaf_number != null ? `L${o.leaf_number}` : `#${o.label}`),
          o.flags && o.flags.length ? h("div", { class: "small muted" }, flagText(o.flags)) : null),
        h("td", { class: "num", title: o.length_sigma_mm != null ? `± ${fmtNum(o.length_sigma_mm, "mm")}` : null }, fmtNum(o.length_mm, "mm")),
        h("td", { class: "num", title: o.width_sigma_mm != null ? `± ${fmtNum(o.width_sigma_mm, "mm")}` : null }, fmtNum(o.width_mm, "mm")),
        h("td", { class: "num" }, fmtNum(o.area_mm2 != null ? o.area_mm2 / 100 : null, "cm²")),
        h("td", { class: "num" }, fmtNum(o.surface_length_mm, "mm"))))))) : h("p", { class: "empty" }, "No leaves were found in this scan."),
    leaves.items.length ? h("p", { class: "chart-note" }, "Hover a length or width to see its uncertainty. Colours match the outlines and the plant's growth chart.") : null);
}

/* ---------- alerts ---------- */

async function renderAlerts(pg, params) {
  const status = params.get("status") || "open";
  const tabs = h("div", { class: "segmented", id: "alert-tabs" }, [["open", "Open"], ["acknowledged", "Acknowledged"], ["resolved", "Resolved"], ["all", "All"]].map(([s, label]) =>
    h("button", { type: "button", class: s === status ? "on" : "", onclick: () => { location.hash = `#/alerts?status=${s}`; } }, label)));
  const list = h("div", { class: "alerts-list", id: "alerts-list" }, h("p", { class: "muted" }, "Loading…"));
  show(h("div", { class: "page-head" }, h("div", {}, h("h1", {}, "Alerts"), h("p", { class: "muted", style: "margin:0" }, "Changes that may need a look in the greenhouse.")), tabs), list);
  document.body.dataset.page = "alerts";
  const [alerts, plants, openAlerts] = await Promise.all([api(`/alerts${status === "all" ? "" : `?status=${status}`}`), api("/plants"), api("/alerts?status=open&limit=1000")]);
  if (!pg.alive) return;
  setAlertCount(openAlerts.items.length);
  const codes = new Map(plants.items.map((p) => [p.id, p.code]));
  const withLeaves = [...new Set(alerts.items.filter((a) => a.leaf_id).map((a) => a.plant_id))];
  const leafLists = await Promise.all(withLeaves.map((pid) => api(`/plants/${pid}/leaves?include_merged=true`)));
  if (!pg.alive) return;
  const names = new Map(leafLists.flatMap((l) => l.items.map((lf) => [lf.leaf_id, lf])));
  list.replaceChildren(...(alerts.items.length ? alerts.items.map((a) => alertCard(a, codes, names)) : [h("div", { class: "card empty" }, status === "open" ? "No open alerts. Everything looks fine." : "Nothing here.")]));
  pg.ready = true;
}

function alertCard(a, codes, names) {
  const leaf = a.leaf_id ? names.get(a.leaf_id) : null;
  const kind = ALERT_KINDS[a.kind] || { title: a.kind, icon: "!" };
  const actions = h("div", { class: "actions" });
  const statusLabel = h("span", { class: `badge ${a.status === "open" ? "bad" : a.status === "acknowledged" ? "warn" : ""}` }, a.status === "open" ? "Open" : a.status === "acknowledged" ? "Seen" : "Resolved");
  const card = h("div", { class: `alert ${a.status}`, dataset: { alertId: a.id } },
    h("div", { class: "icon", "aria-hidden": "true" }, kind.icon),
    h("div", {},
      h("div", { class: "title" }, kind.title, " · ", h("a", { href: `#/plants/${a.plant_id}` }, `plant ${codes.get(a.plant_id) || ""}`),
        leaf ? [" · ", h("span", { class: "swatch", style: `background:${colourOf(leaf.number)}` }), `leaf ${leaf.name}`] : null),
      a.message ? h("div", {}, a.message) : null,
      h("div", { class: "meta" }, `Raised ${fmtDateTime(a.created_at)}`, a.acknowledged_at ? ` · seen ${fmtDateTime(a.acknowledged_at)}` : "",
        a.scan_id ? [" · ", h("a", { href: `#/scans/${a.scan_id}` }, "view scan")] : null)),
    actions);
  actions.append(statusLabel);
  if (a.status === "open") {
    const btn = h("button", { class: "btn secondary", type: "button", dataset: { ack: a.id }, onclick: async () => {
      btn.disabled = true;
      try {
        const updated = await api(`/alerts/${a.id}/ack`, { method: "POST" });
        card.replaceWith(alertCard(updated, codes, names));
        await refreshAlertCount();
      } catch (e) {
        btn.disabled = false;
        if (!(e instanceof ApiError && e.status === 401)) {
          actions.append(h("span", { class: "small", style: "color:var(--red)" }, e.status === 403 ? "This key can only read; an admin key is needed to acknowledge." : e.message));
        }
      }
    } }, "Acknowledge");
    actions.append(btn);
  }
  return card;
}

async function refreshAlertCount() {
  try {
    setAlertCount((await api("/alerts?status=open&limit=1000")).items.length);
  } catch (e) { /* shown by the page itself */ }
}

function setAlertCount(n) {
  const el = document.getElementById("nav-alerts");
  el.textContent = String(n);
  el.hidden = !n;
}

/* ---------- router ---------- */

async function route() {
  const pg = newPage();
  const [path, query] = (location.hash.replace(/^#/, "") || "/").split("?");
  const params = new URLSearchParams(query || "");
  const parts = path.split("/").filter(Boolean);
  window.scrollTo(0, 0);
  if (parts[0] === "signin" || !getKey()) {
    if (parts[0] !== "signin") { location.hash = "#/signin"; return; }
    renderSignIn(params);
    return;
  }
  document.getElementById("nav").hidden = false;
  if (parts[0] !== "alerts" && parts.length) refreshAlertCount();
  document.querySelectorAll("[data-nav]").forEach((a) => a.classList.toggle("active", (parts[0] || "overview") === a.dataset.nav || (parts[0] === undefined && a.dataset.nav === "overview")));
  try {
    if (!parts.length) await renderOverview(pg);
    else if (parts[0] === "plants" && parts[1]) await renderPlant(pg, decodeURIComponent(parts[1]));
    else if (parts[0] === "scans" && parts[1]) await renderScan(pg, decodeURIComponent(parts[1]));
    else if (parts[0] === "alerts") await renderAlerts(pg, params);
    else show(h("div", { class: "card" }, h("h1", {}, "Page not found"), h("p", {}, h("a", { href: "#/" }, "Back to the farm overview"))));
  } catch (e) {
    if (e instanceof ApiError && e.status === 401) return;
    if (pg.alive) show(errorBox(e));
    if (!(e instanceof ApiError)) console.error(e);
  }
}

document.getElementById("signout").addEventListener("click", () => {
  localStorage.removeItem(KEY_STORE);
  location.hash = "#/signin";
});
window.addEventListener("hashchange", route);
route();
