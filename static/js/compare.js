// Compare view: runs of one input on one timeline (?runs=a,b,…&step=k). The server aligns them
// (GET /api/compare): per run its error, estimate and localized flag by input, the parameters
// in which they differ, and the divergence marks of each run against the first (where their
// estimates part, where only one of the two is within tolerance). Clicking a mark or a chart
// moves the cursor; the URL keeps it.
import { api, el, fmt } from "./api.js";
import { stepAt, timeSeries } from "./charts.js";

const $ = (sel) => document.querySelector(sel);
const COLORS = ["#d92d20", "#2563eb", "#067647", "#f79009", "#7a5af8", "#0e9384", "#c11574", "#475467"];
const params = new URLSearchParams(location.search);
const ids = (params.get("runs") || "").split(",").filter(Boolean);
const state = { data: null, inputs: [], index: new Map(), cursor: 0 };

// Every run's values on the common timeline of inputs (null where a run has no step there).
function aligned(runId, values) {
  const s = state.data.series[runId];
  const out = new Array(state.inputs.length).fill(null);
  s.align.forEach((input, i) => { out[state.index.get(input)] = values[i]; });
  return out;
}

function draw() {
  const d = state.data;
  const lines = (f) => d.runs.map((r, i) => ({ values: aligned(r.id, f(d.series[r.id])), color: COLORS[i % COLORS.length] }));
  timeSeries($("#chart-error"), lines((s) => s.error), state.cursor);
  timeSeries($("#chart-position"), lines((s) => s.position[0]), state.cursor);
  timeSeries($("#chart-ess"), lines((s) => s.ess), state.cursor);
  const bars = d.runs.map((r, i) => ({
    values: aligned(r.id, d.series[r.id].localized.map((on) => (on ? d.runs.length - i : null))),
    color: COLORS[i % COLORS.length],
  }));
  timeSeries($("#chart-state"), bars, state.cursor);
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
      el("td", {}, el("i", { class: "swatch", style: `background:${COLORS[i % COLORS.length]}` }), r.name || r.id),
      el("td", {}, k < 0 ? "–" : String(k)), el("td", {}, pos ?? "–"),
      el("td", {}, k < 0 ? "–" : fmt(s.error[k], 2)),
      el("td", {}, k < 0 ? "–" : s.localized[k] ? "localized" : "not localized"),
      el("td", {}, k < 0 ? "" : el("a", { href: `run.html?run=${encodeURIComponent(r.id)}&step=${k}` }, "open in player")));
  }));
  document.body.dataset.cursor = String(input);
  draw();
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
    if (m.fraction_within_tolerance_after_convergence != null) return `${fmt(100 * m.fraction_within_tolerance_after_convergence, 1)} % within ±${m.tolerance} ${m.error_unit}`;
    if (m.ate_rmse_m != null) return `ATE ${fmt(m.ate_rmse_m, 3)} m`;
    return "–";
  };
  $("#runs thead").replaceChildren(el("tr", {}, el("th", {}, "run"), el("th", {}, "forked at"), el("th", {}, "status"),
    el("th", {}, "result"), ...keys.map((k) => el("th", {}, k))));
  $("#runs tbody").replaceChildren(...d.runs.map((r, i) => el("tr", { "data-run": r.id },
    el("td", {}, el("i", { class: "swatch", style: `background:${COLORS[i % COLORS.length]}` }),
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
      for (const [lo, hi] of spans.slice(0, 12)) {
        out.push(el("button", { class: "mark only", "data-input": lo, onclick: () => jumpTo(lo) }, `only ${name(who)} right: ${lo}–${hi}`));
      }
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
  for (const id of ["#chart-error", "#chart-position", "#chart-ess", "#chart-state"]) {
    $(id).addEventListener("click", (e) => setCursor(stepAt($(id), e, state.inputs.length)));
  }
  document.addEventListener("keydown", (e) => {
    if (e.key === "ArrowRight") setCursor(state.cursor + 1);
    else if (e.key === "ArrowLeft") setCursor(state.cursor - 1);
  });
  window.addEventListener("resize", draw);
  runsTable();
  marks();
  const want = Number(params.get("step") || state.inputs[0]);
  jumpTo(state.index.has(want) ? want : state.inputs[0]);
}

main();
