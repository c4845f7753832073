// Run player of a visual run (run.js starts it): the query frame and its best matches, K over
// the map, particles along the route, error/spread and ESS charts, and the viser view (embedded;
// the presenter follows the cursor). The scrub bar, play, keys, job controls, live feed and
// presenter sync are the shared timeline (timeline.js).
import { api, el, fmt } from "./api.js";
import { particleHistogram, scoresChart } from "./charts.js";
import { speedText, wirePresenter } from "./presenter.js";
import { chartGroup } from "./series_chart.js";
import { createTimeline, timelineState } from "./timeline.js";

const $ = (sel) => document.querySelector(sel);

const runId = new URLSearchParams(location.search).get("run");
const state = { run: null, series: null, viserPort: null, final: [], ...timelineState() };
const timeline = createTimeline(state, runId, {
  final: state.final,
  drawSeries,
  showStep,
  // a live step carries every per-step value of the series (the server's one step schema)
  appendStep: (msg) => {
    for (const [name, values] of Object.entries(state.series)) if (Array.isArray(values)) values.push(msg[name]);
  },
  setStatus,
  keyTypes: ["range"],
  onResize: () => charts.resize(),
});
const charts = chartGroup((k) => timeline.moveTo(k));
let errorChart = null, essChart = null;

function setStatus(run) {
  state.run = run;
  $("#run-status").textContent = `${run.status} · ${run.steps}/${run.total} steps`;
  $("#run-status").className = `sub status-${run.status}`;
  const active = !state.final.includes(run.status);
  const rec = $("#export-viser");
  rec.hidden = active || !state.viserPort;
  if (!rec.hidden) {
    const file = `${location.origin}/api/runs/${runId}/recording.viser`;
    rec.href = `${location.origin}/viser/?playbackPath=${encodeURIComponent(file)}`;
  }
  $("#job-pause").disabled = !(active && run.status !== "paused");
  $("#job-resume").disabled = !["paused", "interrupted"].includes(run.status);
  $("#job-step").disabled = run.status !== "paused";
}

// The error / spread and ESS charts: new data when steps came in, the cursor line always.
function drawSeries() {
  const s = state.series;
  if (!s) return;
  if (!errorChart) {
    errorChart = charts.add($("#chart-error"), [
      { label: `error (${s.error_unit || "no truth"})`, color: "#d92d20" },
      { label: "spread (m)", color: "#2563eb" },
      { label: "tolerance", color: "#98a2b3", dash: [4, 4] },
    ]);
    essChart = charts.add($("#chart-ess"), [{ label: "ESS", color: "#067647" }]);
  }
  if (errorChart.n !== s.step.length) {
    const tol = s.tolerance === null || s.tolerance === undefined ? null : s.tolerance;
    charts.setData(errorChart, s.step, [s.error, s.spread_m, s.step.map(() => tol)]);
    charts.setData(essChart, s.step, [s.ess]);
  }
  charts.setCursor(state.cursor);
}

// Fetch and show step k: its numbers, query frame, best matches, scores and particles.
// The query frame is fetched and decoded beside the JSON, so the panels change together.
async function showStep(k) {
  const frame = new Image();
  frame.src = frameUrl(k);
  const [step, scores, particles] = await Promise.all([
    api(`/api/runs/${runId}/steps/${k}?particles=false`),
    api(`/api/runs/${runId}/steps/${k}/scores`),
    fetchParticles(k),
    frame.decode().catch(() => {}), // a frame that fails shows as the page's image does
  ]);
  renderStep(step, scores, particles);
}

function frameUrl(k) {
  return `/api/runs/${runId}/steps/${k}/frame.jpg${$("#edges").checked ? "?edges=1" : ""}`;
}

// Particles of step k from the compact form: float32 rows (s_m, v_mps, log_w).
async function fetchParticles(k) {
  const res = await fetch(`/api/runs/${runId}/steps/${k}/particles.bin`);
  if (!res.ok) throw new Error(`${res.status}: particles of step ${k}`);
  const table = new Float32Array(await res.arrayBuffer());
  const n = table.length / 3;
  const sM = new Float32Array(n), logW = new Float32Array(n);
  for (let i = 0; i < n; i++) { sM[i] = table[3 * i]; logW[i] = table[3 * i + 2]; }
  return { s_m: sM, log_w: logW };
}

function renderStep(s, sc, particles) {
  const unit = s.error_unit || "";
  $("#v-step").textContent = String(s.step);
  $("#v-frame").textContent = String(s.frame_index);
  $("#v-t").textContent = fmt(s.t_s, 2);
  $("#v-est").textContent = fmt(s.estimate_s_m, 2);
  $("#v-truth").textContent = fmt(s.truth_s_m, 2);
  $("#v-error").textContent = s.error === null ? "–" : `${fmt(s.error, 2)} ${unit}`;
  $("#v-spread").textContent = fmt(s.spread_m, 2);
  $("#v-ess").textContent = fmt(s.ess, 1);
  $("#f-converged").classList.toggle("on", s.converged);
  $("#f-resampled").classList.toggle("on", s.resampled);
  $("#f-injected").classList.toggle("on", s.injected > 0);
  $("#f-injected").textContent = s.injected > 0 ? `injected ${s.injected}` : "injected";
  $("#f-standing").classList.toggle("on", Boolean(s.standing));
  $("#f-outside").classList.toggle("on", Boolean(s.outside_map));
  $("#query-frame").src = frameUrl(s.step);
  $("#matches").replaceChildren(...s.top.map((m, i) => el("figure", { class: i === 0 ? "best" : "" },
    el("img", { src: `/api/maps/${state.run.map_id}/keyframes/${m.keyframe}.jpg`, alt: `key frame ${m.keyframe}` }),
    el("figcaption", {}, `kf ${m.keyframe} · ${fmt(m.score, 3)}`))));
  const markers = [{ x: s.truth_s_m, color: "#12b76a" }, { x: s.estimate_s_m, color: "#d92d20" }];
  scoresChart($("#chart-scores"), sc.keyframe_s_m, sc.scored_idx, sc.scores, markers);
  const kfS = sc.keyframe_s_m;
  particleHistogram($("#chart-particles"), particles.s_m, particles.log_w, kfS[0], kfS[kfS.length - 1], markers);
  document.body.dataset.step = String(s.step);
}

// Start the player on the run ``run`` (GET /api/runs/{id}) with the server's ``config``.
export async function start(run, config) {
  for (const [id, name] of [["#export-tum", "trajectory.tum"], ["#export-csv", "trajectory.csv"], ["#export-report", "report.html"]]) {
    $(id).href = `/api/runs/${runId}/${name}`;
  }
  $("#edges").addEventListener("change", () => timeline.reloadStep());
  await timeline.begin(run, config, "#viser");
  wirePresenter(timeline, state, presentNumbers);
}

// The localization state at step k, and whether the vehicle is beyond an end of the map.
function stateText(s, k) {
  const st = s.localization ? s.localization[k] || "–" : (s.converged[k] ? "localized" : "searching");
  return s.outside_map && s.outside_map[k] ? `${st} · off the map` : st;
}

// The presenter's big numbers at step k, from the series.
function presentNumbers(k) {
  const s = state.series;
  const err = s.error[k];
  return {
    error: err === null || err === undefined ? "–" : `${fmt(err, 1)} ${s.error_unit || ""}`,
    state: stateText(s, k),
    // the estimate's speed means something only once the filter knows where it is
    speed: s.converged[k] ? speedText((i) => s.estimate_s_m[i], s.t_s, k, 8) : "–",
  };
}
