// Run player: scrub bar over the recorded steps (URL ?run=…&step=…), panels, charts, live feed,
// job controls, and the viser view (embedded; the presenter follows the cursor).
import { api, el, fmt } from "./api.js";
import { particleHistogram, scoresChart, stepAt, timeSeries } from "./charts.js";

const $ = (sel) => document.querySelector(sel);
const FINAL = ["done", "failed", "interrupted", "corrupt"];
const BASE_RATE = 8; // steps per second at 1×

const params = new URLSearchParams(location.search);
const runId = params.get("run");
const state = {
  run: null,
  series: null,
  cursor: Number(params.get("step") || 0),
  shown: null,
  loading: false,
  playing: null,
  sceneBusy: false,
  sceneWanted: null,
};

function nSteps() { return state.series ? state.series.step.length : 0; }

function setStatus(run) {
  state.run = run;
  $("#run-status").textContent = `${run.status} · ${run.steps}/${run.total} steps`;
  $("#run-status").className = `sub status-${run.status}`;
  const active = !FINAL.includes(run.status);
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

function setCursor(k, { push = true } = {}) {
  const n = nSteps();
  if (n === 0) return;
  k = Math.max(0, Math.min(n - 1, Math.round(k)));
  state.cursor = k;
  $("#scrub").value = String(k);
  $("#cursor-label").textContent = `${k} / ${n - 1}`;
  if (push) {
    const url = new URL(location.href);
    url.searchParams.set("step", String(k));
    history.replaceState(null, "", url);
  }
  drawSeries();
  loadStep();
  syncScene();
}

function drawSeries() {
  const s = state.series;
  if (!s) return;
  timeSeries($("#chart-error"), [
    { values: s.error, color: "#d92d20" },
    { values: s.spread_m, color: "#2563eb" },
  ], state.cursor);
  timeSeries($("#chart-ess"), [{ values: s.ess, color: "#067647" }], state.cursor);
}

// Fetch and show the cursor step; a newer cursor while loading is fetched right after.
async function loadStep() {
  if (state.loading) return;
  state.loading = true;
  try {
    while (state.shown !== state.cursor) {
      const k = state.cursor;
      const [step, scores, particles] = await Promise.all([
        api(`/api/runs/${runId}/steps/${k}?particles=false`),
        api(`/api/runs/${runId}/steps/${k}/scores`),
        fetchParticles(k),
      ]);
      renderStep(step, scores, particles);
      state.shown = k;
    }
  } catch (e) {
    $("#run-status").textContent = e.message;
  } finally {
    state.loading = false;
  }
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
  const edges = $("#edges").checked ? "?edges=1" : "";
  $("#query-frame").src = `/api/runs/${runId}/steps/${s.step}/frame.jpg${edges}`;
  $("#matches").replaceChildren(...s.top.map((m, i) => el("figure", { class: i === 0 ? "best" : "" },
    el("img", { src: `/api/maps/${state.run.map_id}/keyframes/${m.keyframe}.jpg`, alt: `key frame ${m.keyframe}` }),
    el("figcaption", {}, `kf ${m.keyframe} · ${fmt(m.score, 3)}`))));
  const markers = [{ x: s.truth_s_m, color: "#12b76a" }, { x: s.estimate_s_m, color: "#d92d20" }];
  scoresChart($("#chart-scores"), sc.keyframe_s_m, sc.scored_idx, sc.scores, markers);
  const kfS = sc.keyframe_s_m;
  particleHistogram($("#chart-particles"), particles.s_m, particles.log_w, kfS[0], kfS[kfS.length - 1], markers);
  document.body.dataset.step = String(s.step);
}

// Ask the presenter to show the cursor step (one request in flight; the latest wins).
async function syncScene() {
  state.sceneWanted = state.cursor;
  if (state.sceneBusy || !state.viserPort) return;
  state.sceneBusy = true;
  try {
    while (state.sceneWanted !== null) {
      const k = state.sceneWanted;
      state.sceneWanted = null;
      await api("/api/scene", { method: "PUT", json: { run_id: runId, step: k } });
      document.body.dataset.sceneStep = String(k);
    }
  } catch (e) {
    console.warn("scene", e);
  } finally {
    state.sceneBusy = false;
  }
}

function play(on) {
  if (state.playing) { clearInterval(state.playing); state.playing = null; }
  $("#play").textContent = on ? "❚❚ pause" : "▶ play";
  if (!on) return;
  const rate = BASE_RATE * Number($("#speed").value);
  state.playing = setInterval(() => {
    if (state.cursor >= nSteps() - 1) {
      if (FINAL.includes(state.run.status)) play(false);
      return;
    }
    setCursor(state.cursor + 1);
  }, 1000 / rate);
}

function connectLive() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/runs/${runId}/live?start=${nSteps()}`);
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "step") {
      const s = state.series;
      const follow = state.cursor >= nSteps() - 1;
      for (const name of ["step", "frame_index", "estimate_s_m", "truth_s_m", "error", "spread_m", "ess", "converged", "resampled"]) s[name].push(msg[name]);
      $("#scrub").max = String(nSteps() - 1);
      if (follow && !state.playing) setCursor(nSteps() - 1, { push: false });
      else { $("#cursor-label").textContent = `${state.cursor} / ${nSteps() - 1}`; drawSeries(); }
    } else if (msg.type === "status") {
      setStatus({ ...state.run, status: msg.status, steps: msg.steps, total: msg.total });
    }
  };
}

async function control(action) {
  // resuming an interrupted run goes back to its last checkpoint: reload the recorded steps
  const restart = action === "resume" && state.run.status === "interrupted";
  try {
    setStatus(await api(`/api/runs/${runId}/${action}`, { method: "POST" }));
    if (restart) location.reload();
  } catch (e) { alert(e.message); }
}

function wire() {
  $("#scrub").addEventListener("input", (e) => setCursor(Number(e.target.value)));
  $("#play").addEventListener("click", () => play(!state.playing));
  $("#edges").addEventListener("change", () => { state.shown = null; loadStep(); });
  $("#speed").addEventListener("change", () => { if (state.playing) play(true); });
  $("#job-pause").addEventListener("click", () => control("pause"));
  $("#job-resume").addEventListener("click", () => control("resume"));
  $("#job-step").addEventListener("click", () => control("step"));
  for (const id of ["#chart-error", "#chart-ess"]) {
    $(id).addEventListener("click", (e) => setCursor(stepAt(e.currentTarget, e, nSteps())));
  }
  document.addEventListener("keydown", (e) => {
    if (e.target.tagName === "INPUT" && e.target.type !== "range") return;
    if (e.key === "ArrowRight") { setCursor(state.cursor + 1); e.preventDefault(); }
    else if (e.key === "ArrowLeft") { setCursor(state.cursor - 1); e.preventDefault(); }
    else if (e.key === " ") { play(!state.playing); e.preventDefault(); }
  });
  window.addEventListener("resize", drawSeries);
}

async function main() {
  if (!runId) { $("#run-title").textContent = "no run given (?run=…)"; return; }
  $("#run-title").textContent = runId;
  const first = await api(`/api/runs/${runId}`);
  if (first.kind === "slam") { // a PF-SLAM run has its own panels (slam_player.js)
    const { startSlamPlayer } = await import("./slam_player.js");
    startSlamPlayer(first);
    return;
  }
  for (const [id, name] of [["#export-tum", "trajectory.tum"], ["#export-csv", "trajectory.csv"], ["#export-report", "report.html"]]) {
    $(id).href = `/api/runs/${runId}/${name}`;
  }
  wire();
  const [run, series, config] = await Promise.all([
    api(`/api/runs/${runId}`), api(`/api/runs/${runId}/series`), api("/api/config"),
  ]);
  state.viserPort = config.viser_port;
  setStatus(run);
  state.series = series.steps ? series : { step: [], frame_index: [], estimate_s_m: [], truth_s_m: [], error: [], spread_m: [], ess: [], converged: [], resampled: [] };
  // viser stays on loopback: the app proxies its client and socket at /viser/ (same origin, same token)
  if (config.viser_port) $("#viser").src = "/viser/";
  $("#scrub").max = String(Math.max(0, nSteps() - 1));
  if (!FINAL.includes(run.status)) connectLive();
  if (nSteps()) setCursor(Math.min(state.cursor, nSteps() - 1), { push: false });
}

main();
