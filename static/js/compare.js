// Compare view: runs of one input on one timeline (?runs=a,b,…&step=k). The server aligns them
// (GET /api/compare): per run its error, estimate and localized flag by input, the parameters
// in which they differ, and the divergence marks of each run against the first (where their
// estimates part, where only one of the two is within tolerance). Clicking a mark or a chart
// moves the cursor; the URL keeps it. The 3-D view (scene_view.js) draws every run's trail.
import { api, el, fmt } from "./api.js";
import { chartGroup } from "./series_chart.js";
import { attach as attachScene } from "./scene_view.js";

const $ = (sel) => document.querySelector(sel);
const MAX_MARKS = 5; // stretches shown per run and pair
const params = new URLSearchParams(location.search);
const ids = (params.get("runs") || "").split(",").filter(Boolean);
const state = { data: null, inputs: [], index: new Map(), cursor: 0, scene: null };
// a run's colour, the same in the charts, on the map and in the 3-D view (the server's palette)
const color = (i) => state.data.runs[i].color;
const charts = chartGroup((input) => jumpTo(nearestInput(input)), { xLabel: "input" });
let made = null; // the four charts, made once the runs are known

// Every run's values on the common timeline of inputs (null where a run has no step there).
function aligned(runId, values) {
  const s = state.data.series[runId];
  const out = new Array(state.inputs.length).fill(null);
  s.align.forEach((input, i) => { out[state.index.get(input)] = values[i]; });
  return out;
}

// The input nearest to ``x`` (a click between two inputs of a strided run).
function nearestInput(x) {
  let best = state.inputs[0];
  for (const input of state.inputs) if (Math.abs(input - x) < Math.abs(best - x)) best = input;
  return best;
}

// The four time-series charts (one line per run, on the inputs): made and filled once, then
// only the cursor moves.
function draw() {
  const d = state.data;
  if (!made) {
    const lines = (what, width) => d.runs.map((r, i) => ({ label: `${r.name || r.id} ${what}`.trim(), color: color(i), width }));
    made = {
      error: charts.add($("#chart-error"), lines("")),
      position: charts.add($("#chart-position"), lines("")),
      ess: charts.add($("#chart-ess"), lines("")),
      state: charts.add($("#chart-state"), lines("", 4)),
    };
    const per = (f) => d.runs.map((r) => aligned(r.id, f(d.series[r.id])));
    charts.setData(made.error, state.inputs, per((s) => s.error));
    charts.setData(made.position, state.inputs, per((s) => s.position[0]));
    charts.setData(made.ess, state.inputs, per((s) => s.ess));
    const bars = d.runs.map((r, i) => aligned(r.id, d.series[r.id].localized.map((on) => (on ? d.runs.length - i : null))));
    charts.setData(made.state, state.inputs, bars);
  }
  charts.setCursor(state.inputs[state.cursor]);
}

// Every run's estimate trail up to the cursor on one map (and the truth, and a visual run's
// route), north up, scaled to fit; a dot at each run's estimate at the cursor.
function drawMap() {
  const d = state.data;
  const canvas = $("#map-view");
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth || 400, h = canvas.clientHeight || 300;
  canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  const pts = [];
  const add = (xs, ys) => xs.forEach((x, i) => { if (x !== null && ys[i] !== null) pts.push([x, ys[i]]); });
  if (d.route_xy_m) add(d.route_xy_m[0], d.route_xy_m[1]);
  for (const r of d.runs) { add(...d.series[r.id].xy_m); add(...d.series[r.id].truth_xy_m); }
  if (!pts.length) return;
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const scale = Math.min((w - 20) / Math.max(x1 - x0, 1e-6), (h - 20) / Math.max(y1 - y0, 1e-6));
  const px = (x) => 10 + (x - x0) * scale, py = (y) => h - 10 - (y - y0) * scale;
  const path = (xs2, ys2, upto, color, width, dash) => {
    ctx.strokeStyle = color; ctx.lineWidth = width; ctx.setLineDash(dash);
    ctx.beginPath();
    let pen = false;
    for (let i = 0; i < Math.min(upto, xs2.length); i++) {
      if (xs2[i] === null || ys2[i] === null) { pen = false; continue; }
      if (pen) ctx.lineTo(px(xs2[i]), py(ys2[i])); else ctx.moveTo(px(xs2[i]), py(ys2[i]));
      pen = true;
    }
    ctx.stroke(); ctx.setLineDash([]);
  };
  if (d.route_xy_m) path(d.route_xy_m[0], d.route_xy_m[1], Infinity, "#c0c4cc", 4, []);
  const input = state.inputs[state.cursor];
  const first = d.series[d.runs[0].id];
  const upto0 = first.align.filter((a) => a <= input).length;
  path(first.truth_xy_m[0], first.truth_xy_m[1], upto0, "#12b76a", 2, [6, 4]);
  d.runs.forEach((r, i) => {
    const s = d.series[r.id];
    const upto = s.align.filter((a) => a <= input).length;
    const c = color(i);
    path(s.xy_m[0], s.xy_m[1], upto, c, 2, []);
    const k = upto - 1;
    if (k >= 0 && s.xy_m[0][k] !== null) {
      ctx.fillStyle = c;
      ctx.beginPath(); ctx.arc(px(s.xy_m[0][k]), py(s.xy_m[1][k]), 5, 0, 2 * Math.PI); ctx.fill();
    }
  });
}

function showCursor() {
  const d = state.data;
  const input = state.inputs[state.cursor];
  $("#scrub").value = String(state.cursor);
  $("#cursor-label").textContent = `input ${input} (${state.cursor} / ${state.inputs.length - 1})`;
  $("#cursor tbody").replaceChildren(...d.runs.map((r, i) => {
    const s = d.series[r.id];
    const k = s.align.indexOf(input);
    const pos = k < 0 ? null : s.position.map((c) => fmt(c[k], 2)).join(", ");
    return el("tr", { "data-run": r.id },
      el("td", {}, el("i", { class: "swatch", style: `background:${color(i)}` }), r.name || r.id),
      el("td", {}, k < 0 ? "–" : String(k)), el("td", {}, pos ?? "–"),
      el("td", {}, k < 0 ? "–" : fmt(s.error[k], 2)),
      el("td", {}, k < 0 ? "–" : s.localized[k] ? "localized" : "not localized"),
      el("td", {}, k < 0 ? "" : el("a", { href: `run.html?run=${encodeURIComponent(r.id)}&step=${k}` }, "open in player")));
  }));
  document.body.dataset.cursor = String(input);
  draw();
  drawMap();
  if (state.scene) state.scene.compare(ids, input);
}

// The 3-D view of the runs (one trail a run, in its colour); its legend names the runs and the
// parameters in which they differ, as the runs table does.
async function attach3d(config) {
  if (!config.viser_port) { $("#compare-3d").hidden = true; return; }
  const d = state.data;
  state.scene = await attachScene($("#compare-viser"), { camera: "route" });
  const note = (r) => d.differing.map((k) => `${k} = ${r.params[k]}`).join(", ");
  state.scene.setLegend([
    ...d.runs.map((r, i) => ({ name: r.name || r.id, color: color(i), note: note(r) })),
    ...(d.series[d.runs[0].id].truth_xy_m[0].some((v) => v !== null) ? [{ name: "truth (first run)", color: "#12b76a" }] : []),
    ...(d.route_xy_m ? [{ name: "mapped route", color: "#969696" }] : []),
  ]);
}

function setCursor(i) {
  state.cursor = Math.max(0, Math.min(state.inputs.length - 1, Math.round(i)));
  // the run ids stay readable in the URL (searchParams.set would write the commas as %2C)
  const runs = ids.map(encodeURIComponent).join(",");
  history.replaceState(null, "", `${location.pathname}?runs=${runs}&step=${state.inputs[state.cursor]}`);
  showCursor();
}

function jumpTo(input) { setCursor(state.index.get(input) ?? 0); }

function runsTable() {
  const d = state.data;
  const keys = d.differing;
  const metric = (r) => {
    const m = r.metrics || {};
    if (m.fraction_within_tolerance != null) {
      const conv = m.converged_at_frame == null ? "never converged" : `converged at frame ${m.converged_at_frame}`;
      return `${fmt(100 * m.fraction_within_tolerance, 1)} % of all frames within ±${m.tolerance} ${m.error_unit} (${conv})`;
    }
    if (m.ate_rmse_m != null) return `ATE ${fmt(m.ate_rmse_m, 3)} m`;
    return "–";
  };
  $("#runs thead").replaceChildren(el("tr", {}, el("th", {}, "run"), el("th", {}, "forked at"), el("th", {}, "status"),
    el("th", {}, "result"), ...keys.map((k) => el("th", {}, k))));
  $("#runs tbody").replaceChildren(...d.runs.map((r, i) => el("tr", { "data-run": r.id },
    el("td", {}, el("i", { class: "swatch", style: `background:${color(i)}` }),
      el("a", { href: `run.html?run=${encodeURIComponent(r.id)}` }, r.name || r.id)),
    el("td", {}, r.parent_id ? `step ${r.fork_step} of ${r.parent_id}` : "–"),
    el("td", { class: `status-${r.status}` }, r.status), el("td", {}, metric(r)),
    ...keys.map((k) => el("td", {}, String(r.params[k]))))));
}

function marks() {
  const d = state.data;
  const name = (id) => { const r = d.runs.find((x) => x.id === id); return r.name || r.id; };
  const out = [];
  for (const dv of d.divergence) {
    const tag = `${name(dv.b)} vs ${name(dv.a)}`;
    if (dv.first_apart !== null) {
      out.push(el("button", { class: "mark apart", "data-input": dv.first_apart, onclick: () => jumpTo(dv.first_apart) }, `${tag}: apart from input ${dv.first_apart}`));
    } else out.push(el("span", { class: "mark same" }, `${tag}: never apart by more than ${dv.tolerance} ${dv.unit || ""}`));
    for (const [who, spans] of [[dv.b, dv.b_only], [dv.a, dv.a_only]]) {
      // the longest stretches first: where one run is right for a while and the other is not
      const longest = [...spans].sort((p, q) => (q[1] - q[0]) - (p[1] - p[0])).slice(0, MAX_MARKS);
      for (const [lo, hi] of longest.sort((p, q) => p[0] - q[0])) {
        out.push(el("button", { class: "mark only", "data-input": lo, onclick: () => jumpTo(lo) }, `only ${name(who)} right: ${lo}–${hi}`));
      }
      if (spans.length > MAX_MARKS) out.push(el("span", { class: "mark same" }, `(+${spans.length - MAX_MARKS} shorter)`));
    }
  }
  $("#marks").replaceChildren(...out);
}

async function main() {
  if (ids.length < 1) { $("#compare-title").textContent = "no runs given (?runs=a,b)"; return; }
  let d;
  try { d = await api(`/api/compare?runs=${ids.map(encodeURIComponent).join(",")}`); } catch (e) {
    $("#compare-title").textContent = `cannot compare: ${e.message}`;
    return;
  }
  state.data = d;
  state.inputs = [...new Set(Object.values(d.series).flatMap((s) => s.align))].sort((a, b) => a - b);
  state.inputs.forEach((input, i) => state.index.set(input, i));
  $("#compare-title").textContent = `compare ${d.runs.length} runs`;
  $("#error-unit").textContent = d.unit ? `(${d.unit}; tolerance ${d.tolerance})` : "";
  $("#position-unit").textContent = d.unit ? `(${d.unit})` : "";
  $("#scrub").max = String(Math.max(0, state.inputs.length - 1));
  $("#scrub").addEventListener("input", (e) => setCursor(Number(e.target.value)));
  document.addEventListener("keydown", (e) => {
    if (e.key === "ArrowRight") setCursor(state.cursor + 1);
    else if (e.key === "ArrowLeft") setCursor(state.cursor - 1);
  });
  window.addEventListener("resize", () => { charts.resize(); drawMap(); });
  runsTable();
  marks();
  await attach3d(await api("/api/config"));
  const want = Number(params.get("step") || state.inputs[0]);
  jumpTo(state.index.has(want) ? want : state.inputs[0]);
}

main();
