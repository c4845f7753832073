// The timeline of a run player, shared by the visual player (player.js) and the PF-SLAM player
// (slam_player.js): the scrub bar over the recorded steps with the URL as the state
// (?run=…&step=…), play / pause at a speed, arrow keys and space, clicks on the time series,
// the job controls (pause, resume, step), the live feed of an active run and the tab's own
// 3-D view following the cursor (scene_view.js). A player brings what differs: its series, panels and status.
import { api } from "./api.js";
import { stepAt } from "./charts.js";
import { attach as attachScene } from "./scene_view.js";

const $ = (sel) => document.querySelector(sel);
const BASE_RATE = 8; // steps per second at 1×

// The cursor's part of a player's state: the step in the URL, nothing playing or in flight.
export function timelineState() {
  const step = new URLSearchParams(location.search).get("step");
  return { cursor: Number(step || 0), shown: null, loading: false, playing: null, scene: null };
}

// A timeline over ``state`` (timelineState() plus ``run``, ``series`` with a ``step`` array,
// ``viserPort``). Hooks and options:
//   final        statuses after which a run records no more steps
//   drawSeries() redraw the time series at the cursor
//   showStep(k)  fetch and show step k (async)
//   appendStep(msg)  add a live step message to state.series
//   setStatus(run)   show the run's status and enable its controls
//   charts       selectors of time-series canvases a click on which moves the cursor
//   keyTypes     input types whose key presses still move the cursor
//   onResize()   redraw after the window changed size
export function createTimeline(state, runId, opts) {
  const { final, drawSeries, showStep, appendStep, setStatus, charts, keyTypes, onResize } = opts;

  function nSteps() { return state.series ? state.series.step.length : 0; }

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

  // Fetch and show the cursor step; a newer cursor while loading is fetched right after.
  async function loadStep() {
    if (state.loading) return;
    state.loading = true;
    try {
      while (state.shown !== state.cursor) {
        const k = state.cursor;
        await showStep(k);
        state.shown = k;
      }
    } catch (e) {
      $("#run-status").textContent = e.message;
    } finally {
      state.loading = false;
    }
  }

  // Show the cursor step again (after a display option changed).
  function reloadStep() {
    state.shown = null;
    loadStep();
  }

  // This tab's 3-D view shows the cursor step (scene_view.js: one request in flight, the latest wins).
  function syncScene() {
    if (state.scene) state.scene.show(state.cursor);
  }

  function play(on) {
    if (state.playing) { clearInterval(state.playing); state.playing = null; }
    $("#play").textContent = on ? "❚❚ pause" : "▶ play";
    if (!on) return;
    const rate = BASE_RATE * Number($("#speed").value);
    state.playing = setInterval(() => {
      if (state.cursor >= nSteps() - 1) {
        if (final.includes(state.run.status)) play(false);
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
        const follow = state.cursor >= nSteps() - 1;
        appendStep(msg);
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
    $("#speed").addEventListener("change", () => { if (state.playing) play(true); });
    $("#job-pause").addEventListener("click", () => control("pause"));
    $("#job-resume").addEventListener("click", () => control("resume"));
    $("#job-step").addEventListener("click", () => control("step"));
    for (const id of charts) {
      $(id).addEventListener("click", (e) => setCursor(stepAt(e.currentTarget, e, nSteps())));
    }
    document.addEventListener("keydown", (e) => {
      if (e.target.closest && e.target.closest("dialog")) return; // a form over the player
      if (e.target.tagName === "INPUT" && !keyTypes.includes(e.target.type)) return;
      if (e.key === "ArrowRight") { setCursor(state.cursor + 1); e.preventDefault(); }
      else if (e.key === "ArrowLeft") { setCursor(state.cursor - 1); e.preventDefault(); }
      else if (e.key === " ") { play(!state.playing); e.preventDefault(); }
    });
    window.addEventListener("resize", onResize);
  }

  // Once state.run and state.series are in: the scrub bar's range, the live feed of an active
  // run, the cursor of the URL (clipped to the recorded steps).
  function start() {
    $("#scrub").max = String(Math.max(0, nSteps() - 1));
    if (!final.includes(state.run.status)) connectLive();
    if (nSteps()) setCursor(Math.min(state.cursor, nSteps() - 1), { push: false });
  }

  // What every player does first with the run (GET /api/runs/{id}) and the server's config:
  // the statuses, the controls, the series, the status line, this tab's 3-D view (viser stays
  // on loopback: the app proxies its client and socket at /viser/, same origin and token).
  async function begin(run, config, viserFrame) {
    final.push(...config.final_statuses);
    wire();
    state.series = await api(`/api/runs/${runId}/series`);
    state.viserPort = config.viser_port;
    setStatus(run);
    if (config.viser_port) state.scene = await attachScene($(viserFrame), { runId });
    start();
  }

  return { nSteps, setCursor, reloadStep, wire, start, begin };
}
