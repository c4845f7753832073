// Sweeps page (?sweep=id&metric=…&x=…&y=…): the sweeps, one sweep's live progress, a heatmap of
// a metric over two of its axes (a varied parameter, the case or the seed) and its trials. A
// cell is the mean over the trials it folds; clicking one opens its worst trial in the run
// player at that trial's worst step (GET /api/sweeps/{id} gives it); ctrl/⌘/shift-click selects
// cells, and "compare selected cells" opens their worst trials in the compare view.
import { api, el, fmt } from "./api.js";

const $ = (sel) => document.querySelector(sel);
const params = new URLSearchParams(location.search);
const view = { id: params.get("sweep"), sweep: null, selected: new Set(), timer: null };
const LOWER_IS_BETTER = /error|rmse|ate|spread|seconds|wall|_s$|_m$/;

const EXAMPLE = `seeds = [0, 1]

[[case]]
name = "my-drive"
map_id = "map-…"            # or map_source_id = "src-…" with map = { keyframe_spacing_m = 1.0 }
query_id = "src-…"
truth = "track"
tolerance = 3.0

[base]
"filter.n_particles" = 500

[grid]
"filter.likelihood_lambda" = [0.3, 0.6, 1.0]

[goal]
metric = "fraction_within_tolerance"
at_least = 0.9
`;

function setUrl() {
  const q = new URLSearchParams();
  if (view.id) q.set("sweep", view.id);
  for (const [key, sel] of [["metric", "#metric"], ["x", "#axis-x"], ["y", "#axis-y"]]) {
    if ($(sel).value) q.set(key, $(sel).value);
  }
  history.replaceState(null, "", `?${q}`);
}

// Higher is better unless the goal says "at_most" or the metric's name reads like a cost.
function higherIsBetter(metric) {
  const goal = view.sweep && view.sweep.goal;
  if (goal && goal.metric === metric) return goal.at_least !== null && goal.at_least !== undefined;
  return !LOWER_IS_BETTER.test(metric);
}

// An axis value as written in the spec (0.2, 300, "gp-day"), not padded to fixed digits.
function label(v) {
  return typeof v === "number" ? String(Number(v.toPrecision(6))) : String(v);
}

function axisValue(trial, axis) {
  if (axis === "case") return trial.case;
  if (axis === "seed") return trial.seed;
  return trial.params[axis];
}

function axisValues(trials, axis) {
  const seen = [];
  for (const t of trials) {
    const v = axisValue(t, axis);
    if (!seen.some((s) => s === v)) seen.push(v);
  }
  return seen.every((v) => typeof v === "number") ? seen.sort((a, b) => a - b) : seen;
}

function fillAxes(s) {
  const axes = [...s.keys, "case", "seed"];
  const metrics = s.metrics.length ? s.metrics : [s.goal ? s.goal.metric : ""];
  const choose = (sel, options, wanted, fallback) => {
    const keep = $(sel).value || wanted;
    $(sel).replaceChildren(...options.map((o) => el("option", { value: o }, o)));
    $(sel).value = options.includes(keep) ? keep : fallback;
  };
  const preferred = s.goal && metrics.includes(s.goal.metric) ? s.goal.metric : metrics[0];
  choose("#metric", metrics, params.get("metric"), preferred);
  const x0 = axes[0];
  const y0 = s.keys.length > 1 ? s.keys[1] : axes.find((a) => a !== x0 && (a !== "seed" || s.cases.length < 2));
  choose("#axis-x", axes, params.get("x"), x0);
  choose("#axis-y", axes, params.get("y"), y0);
}

// Cells of the heatmap: every (x, y) pair with its trials, the mean metric and the worst trial.
function cells(s, metric, ax, ay) {
  const higher = higherIsBetter(metric);
  const out = new Map();
  for (const t of s.trials) {
    const key = JSON.stringify([axisValue(t, ax), axisValue(t, ay)]);
    if (!out.has(key)) out.set(key, { trials: [], values: [], worst: null, worstValue: null });
    const c = out.get(key);
    c.trials.push(t);
    const v = t.metrics[metric];
    if (v === undefined) continue;
    c.values.push(v);
    if (c.worst === null || (higher ? v < c.worstValue : v > c.worstValue)) { c.worst = t; c.worstValue = v; }
  }
  for (const c of out.values()) c.mean = c.values.length ? c.values.reduce((a, b) => a + b, 0) / c.values.length : null;
  return out;
}

function colour(v, lo, hi, higher) {
  if (v === null) return "";
  const share = hi > lo ? (v - lo) / (hi - lo) : 1;
  const good = higher ? share : 1 - share;
  return `hsl(${Math.round(good * 120)}, 70%, 72%)`;
}

function openCell(c) {
  const t = c.worst || c.trials.find((x) => x.status === "done");
  if (!t) return;
  location.href = `run.html?run=${encodeURIComponent(t.run_id)}&step=${t.worst_step ?? 0}`;
}

function drawHeatmap() {
  const s = view.sweep;
  const metric = $("#metric").value, ax = $("#axis-x").value, ay = $("#axis-y").value;
  const grid = cells(s, metric, ax, ay);
  const xs = axisValues(s.trials, ax), ys = axisValues(s.trials, ay);
  const means = [...grid.values()].map((c) => c.mean).filter((m) => m !== null);
  const lo = Math.min(...means), hi = Math.max(...means), higher = higherIsBetter(metric);
  const head = el("tr", {}, el("th", {}, `${ay} \\ ${ax}`), ...xs.map((x) => el("th", {}, label(x))));
  const rows = ys.map((y) => el("tr", {}, el("th", {}, label(y)), ...xs.map((x) => {
    const key = JSON.stringify([x, y]);
    const c = grid.get(key);
    if (!c) return el("td", { class: "cell empty" }, "");
    const done = c.trials.filter((t) => t.status === "done").length;
    const td = el("td", {
      class: `cell${c.mean === null ? " empty" : ""}${view.selected.has(key) ? " selected" : ""}`,
      "data-x": String(x), "data-y": String(y),
      "data-run": c.worst ? c.worst.run_id : "",
      "data-step": c.worst ? String(c.worst.worst_step ?? 0) : "",
      title: `${done} of ${c.trials.length} trials done; worst ${c.worst ? `${fmt(c.worstValue, 4)} (${c.worst.trial})` : "–"}`,
    }, c.mean === null ? `${done}/${c.trials.length}` : fmt(c.mean, 3));
    if (c.mean !== null) td.style.backgroundColor = colour(c.mean, lo, hi, higher);
    td.addEventListener("click", (e) => {
      if (c.mean === null) return;
      if (e.ctrlKey || e.metaKey || e.shiftKey) {
        if (view.selected.has(key)) view.selected.delete(key); else view.selected.add(key);
        td.classList.toggle("selected");
        updateCompare(grid);
        return;
      }
      openCell(c);
    });
    return td;
  })));
  $("#heatmap").replaceChildren(el("thead", {}, head), el("tbody", {}, ...rows));
  updateCompare(grid);
}

function updateCompare(grid) {
  const runs = [...view.selected].map((k) => grid.get(k)).filter((c) => c && c.worst).map((c) => c.worst.run_id);
  const button = $("#compare-cells");
  button.disabled = runs.length < 2;
  button.dataset.runs = runs.join(",");
}

function drawTrials() {
  const s = view.sweep;
  const metric = $("#metric").value;
  $("#trials thead").replaceChildren(el("tr", {},
    ...["trial", "case", "seed", ...s.keys, "status", "steps", metric || "metric", "worst step", "error"].map((h) => el("th", {}, h))));
  $("#trials tbody").replaceChildren(...s.trials.map((t) => el("tr", { "data-run": t.run_id },
    el("td", {}, t.status === "done" ? el("a", { href: `run.html?run=${encodeURIComponent(t.run_id)}` }, t.trial) : t.trial),
    el("td", {}, t.case), el("td", {}, t.seed),
    ...s.keys.map((k) => el("td", {}, label(t.params[k]))),
    el("td", {}, t.status), el("td", {}, `${t.steps} / ${t.total}`),
    el("td", {}, fmt(t.metrics[metric], 4)),
    el("td", {}, t.worst_step === null ? "–" : el("a", { href: `run.html?run=${encodeURIComponent(t.run_id)}&step=${t.worst_step}` }, t.worst_step)),
    el("td", { class: "error" }, t.error || ""))));
}

function drawSweep() {
  const s = view.sweep;
  $("#sweep-view").hidden = false;
  $("#sweep-title").textContent = `${s.name || s.id} — ${s.status}`;
  $("#sweep-bar").value = s.total ? (s.done + s.failed) / s.total : 0;
  $("#sweep-progress").textContent = `${s.done} done, ${s.failed} failed, ${s.running} running, ${s.queued} queued of ${s.total} trials`;
  $("#sweep-error").textContent = s.error || "";
  $("#cancel-sweep").hidden = !["queued", "running"].includes(s.status);
  document.body.dataset.sweepStatus = s.status;
  fillAxes(s);
  drawHeatmap();
  drawTrials();
  setUrl();
}

async function loadSweep() {
  clearTimeout(view.timer);
  if (!view.id) return;
  try {
    view.sweep = await api(`/api/sweeps/${encodeURIComponent(view.id)}`);
    drawSweep();
    if (["queued", "running"].includes(view.sweep.status)) view.timer = setTimeout(loadSweep, 1000);
  } catch (err) {
    $("#sweep-view").hidden = false;
    $("#sweep-error").textContent = err.message;
  }
}

async function loadList() {
  const rows = await api("/api/sweeps");
  $("#sweeps tbody").replaceChildren(...rows.map((s) => el("tr", {},
    el("td", {}, el("a", { href: `?sweep=${encodeURIComponent(s.id)}` }, s.id)),
    el("td", {}, s.name || ""), el("td", {}, s.status),
    el("td", {}, `${s.done} / ${s.failed} / ${s.total}`), el("td", {}, s.keys.join(", ")))));
}

async function submit(e) {
  e.preventDefault();
  $("#sweep-msg").textContent = "";
  const form = new FormData(e.target);
  const name = String(form.get("name") || "").trim();
  try {
    const s = await api(`/api/sweeps${name ? `?name=${encodeURIComponent(name)}` : ""}`, {
      method: "POST", body: String(form.get("spec")), headers: { "Content-Type": "application/toml" },
    });
    view.id = s.id;
    view.selected.clear();
    await loadList();
    await loadSweep();
  } catch (err) {
    $("#sweep-msg").textContent = err.message;
  }
}

for (const sel of ["#metric", "#axis-x", "#axis-y"]) {
  $(sel).addEventListener("change", () => { view.selected.clear(); drawHeatmap(); drawTrials(); setUrl(); });
}
$("#compare-cells").addEventListener("click", (e) => {
  if (e.target.dataset.runs) location.href = `compare.html?runs=${e.target.dataset.runs}`;
});
$("#cancel-sweep").addEventListener("click", async () => {
  try { await api(`/api/sweeps/${encodeURIComponent(view.id)}/cancel`, { method: "POST" }); } catch (err) { $("#sweep-error").textContent = err.message; }
  loadSweep();
});
$("#sweep-form").addEventListener("submit", submit);
$("#spec-text").value = EXAMPLE;
loadList();
loadSweep();
