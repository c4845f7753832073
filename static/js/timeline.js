// The timeline of a run player, shared by the visual player (visual_player.js) and the PF-SLAM
// player (slam_player.js): the scrub bar over the recorded steps with the URL as the state
// (?run=…&step=…), the run's automatic bookmarks on it (GET /api/runs/{id}/events), play at a
// speed (steps skipped, never fallen behind), keys (space, arrows, Home = step 0, End = the
// newest step), "follow" of the newest step of a live run, the job
// controls (pause, resume, step), the live feed and the 3-D view following the cursor
// (scene_view.js: this tab's own view). A player brings what differs: its series, panels and status.
import { api } from "./api.js";
import { attach as attachScene } from "./scene_view.js";

const $ = (sel) => document.querySelector(sel);
const BASE_RATE = 8; // steps per second at 1×
const TICK_MS = 33; // playback looks at the clock this often
const CAPTION_STEPS = 16; // an event's caption shows this many steps after it

// Tell the viewer something about the page (the run, the URL); "" hides the message.
export function message(text) {
  const box = $("#run-message");
  box.textContent = text;
  box.hidden = !text;
}

// The cursor's part of a player's state: the step in the URL (a bad one is said and read as
// step 0), nothing playing or in flight.
export function timelineState() {
  const params = new URLSearchParams(location.search);
  const raw = params.get("step");
  const ok = raw === null || /^\d+$/.test(raw);
  return {
    cursor: ok && raw !== null ? Number(raw) : 0,
    askedStep: ok ? raw : null,
    badStep: ok ? null : raw,
    follow: false,
    shown: null,
    loading: false,
    playing: null,
    events: [],
    stepError: false,
    scene: null,
  };
}

// A timeline over ``state`` (timelineState() plus ``run``, ``series`` with a ``step`` array).
// Hooks and options:
//   final        statuses after which a run records no more steps
//   drawSeries() redraw the time series at the cursor
//   showStep(k)  fetch and show step k (async)
//   appendStep(msg)  add a live step message to state.series
//   setStatus(run)   show the run's status and enable its controls
//   keyTypes     input types whose key presses still move the cursor
//   onResize()   redraw after the window changed size
//   onCursor(k)  (optional) after the cursor moved (the presenter's numbers)
export function createTimeline(state, runId, opts) {
  const { final, drawSeries, showStep, appendStep, setStatus, keyTypes, onResize } = opts;
  const listeners = opts.onCursor ? [opts.onCursor] : [];

  function nSteps() { return state.series ? state.series.step.length : 0; }
  function active() { return state.run && !final.includes(state.run.status); }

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
    if (state.scene) state.scene.show(k);
    showCaption();
    for (const f of listeners) f(k);
  }

  // A move by the viewer: off the newest step, a live run stops following it.
  function moveTo(k) {
    if (k < nSteps() - 1) setFollow(false);
    setCursor(k);
  }

  function setFollow(on) {
    state.follow = Boolean(on) && active();
    $("#follow").checked = state.follow;
    document.body.dataset.follow = String(state.follow);
    if (state.follow && nSteps()) setCursor(nSteps() - 1, { push: false });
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
      if (state.stepError) { state.stepError = false; message(""); }
    } catch (e) {
      // said, and tried again in a second (a step of a live run may not be readable yet)
      state.stepError = true;
      message(`step ${state.cursor} could not be shown: ${e.message}`);
      setTimeout(() => { if (state.shown !== state.cursor) loadStep(); }, 1000);
    } finally {
      state.loading = false;
    }
  }

  // Show the cursor step again (after a display option changed).
  function reloadStep() {
    state.shown = null;
    loadStep();
  }

  // Play from the cursor at BASE_RATE × speed steps per second of wall time: each tick moves
  // the cursor to where the clock says it should be, so a slow paint skips steps instead of
  // slowing the playback (body[data-play-rate] is the rate held, steps/s).
  function play(on) {
    if (state.playing) { clearInterval(state.playing); state.playing = null; }
    $("#play").textContent = on ? "❚❚ pause" : "▶ play";
    document.body.dataset.playing = String(Boolean(on));
    if (!on) return;
    const rate = BASE_RATE * Number($("#speed").value);
    const t0 = performance.now(), k0 = state.cursor;
    state.playing = setInterval(() => {
      const last = nSteps() - 1;
      const target = Math.min(last, k0 + Math.floor(((performance.now() - t0) / 1000) * rate));
      if (target !== state.cursor) setCursor(target);
      const s = (performance.now() - t0) / 1000;
      if (s > 0.5) document.body.dataset.playRate = ((state.cursor - k0) / s).toFixed(2);
      if (target >= last && !active()) play(false);
    }, Math.min(TICK_MS, 1000 / rate));
  }

  function togglePlay() { play(!state.playing); }

  // -- bookmarks --------------------------------------------------------------------------------
  async function loadEvents() {
    try {
      const body = await api(`/api/runs/${runId}/events`);
      state.events = body.events;
    } catch (e) {
      console.warn("events", e);
      return;
    }
    drawMarks();
    showCaption();
  }

  // A mark per event along the scrub bar, where its step lies; a click jumps to it.
  function drawMarks() {
    const n = Math.max(nSteps(), state.run ? state.run.total || 0 : 0);
    const box = $("#event-marks");
    box.replaceChildren(...state.events.map((ev) => {
      const b = document.createElement("button");
      b.className = `event-mark kind-${ev.kind}`;
      b.dataset.step = String(ev.step);
      b.title = `step ${ev.step}: ${ev.caption}`;
      b.setAttribute("aria-label", b.title);
      b.style.left = `${(100 * ev.step) / Math.max(1, n - 1)}%`; // CSSOM: allowed by the CSP
      b.addEventListener("click", () => moveTo(ev.step));
      return b;
    }));
    document.body.dataset.events = String(state.events.length);
  }

  // The caption of the latest event at or shortly before the cursor.
  function showCaption() {
    let ev = null;
    for (const e of state.events) if (e.step <= state.cursor && state.cursor - e.step < CAPTION_STEPS) ev = e;
    const box = $("#event-caption");
    box.textContent = ev ? ev.caption : "";
    box.dataset.kind = ev ? ev.kind : "";
    box.hidden = !ev;
  }

  function connectLive() {
    const proto = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${proto}://${location.host}/api/runs/${runId}/live?start=${nSteps()}`);
    let eventsAt = 0;
    ws.onmessage = (ev) => {
      const msg = JSON.parse(ev.data);
      if (msg.type === "step") {
        appendStep(msg);
        $("#scrub").max = String(nSteps() - 1);
        if (state.follow && !state.playing) setCursor(nSteps() - 1, { push: false });
        else { $("#cursor-label").textContent = `${state.cursor} / ${nSteps() - 1}`; drawSeries(); }
        if (performance.now() - eventsAt > 2000) { eventsAt = performance.now(); loadEvents(); }
      } else if (msg.type === "status") {
        setStatus({ ...state.run, status: msg.status, steps: msg.steps, total: msg.total });
        $("#follow-box").hidden = !active();
        if (!active()) { setFollow(false); loadEvents(); }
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

  // Keys of the player: space plays, arrows step, Home goes to step 0, End to the newest step
  // (and follows it while the run computes); none of them scrolls the page.
  function onKey(e) {
    if (e.target.closest && e.target.closest("dialog")) return; // a form over the player
    const typing = e.target.tagName === "INPUT" && !["range", "checkbox", ...keyTypes].includes(e.target.type);
    if (typing || e.target.tagName === "TEXTAREA") return;
    if (e.target.tagName === "SELECT" || e.ctrlKey || e.metaKey || e.altKey) return;
    const keys = {
      ArrowRight: () => moveTo(state.cursor + 1),
      ArrowLeft: () => moveTo(state.cursor - 1),
      Home: () => moveTo(0),
      End: () => { setCursor(nSteps() - 1); setFollow(true); },
      " ": togglePlay,
    };
    const act = keys[e.key];
    if (!act) return;
    e.preventDefault();
    act();
  }

  function wire() {
    $("#scrub").addEventListener("input", (e) => moveTo(Number(e.target.value)));
    $("#play").addEventListener("click", togglePlay);
    $("#speed").addEventListener("change", () => { if (state.playing) play(true); });
    $("#follow").addEventListener("change", (e) => setFollow(e.target.checked));
    $("#job-pause").addEventListener("click", () => control("pause"));
    $("#job-resume").addEventListener("click", () => control("resume"));
    $("#job-step").addEventListener("click", () => control("step"));
    document.addEventListener("keydown", onKey);
    window.addEventListener("resize", () => { onResize(); drawMarks(); });
  }

  // Once state.run and state.series are in: the scrub bar's range, the live feed of an active
  // run (followed when the URL names no step), the cursor of the URL (clipped to the recorded
  // steps, said when it was beyond them or not a step).
  function start() {
    const n = nSteps();
    $("#scrub").max = String(Math.max(0, n - 1));
    $("#follow-box").hidden = !active();
    if (state.badStep !== null) message(`step=${state.badStep} is not a step number: showing step 0.`);
    else if (n && state.cursor > n - 1) message(`step ${state.cursor} is beyond the ${n} recorded steps: showing step ${n - 1}.`);
    if (active()) connectLive();
    if (n) setCursor(Math.min(state.cursor, n - 1), { push: false });
    else $("#cursor-label").textContent = "no steps yet";
    setFollow(active() && state.askedStep === null);
    loadEvents();
  }

  // What every player does first with the run (GET /api/runs/{id}) and the server's config:
  // the statuses, the controls, the series, the status line, this tab's own 3-D view (viser
  // stays on loopback: the app proxies its client and socket at /viser/, same origin and token).
  async function begin(run, config, viserFrame) {
    final.push(...config.final_statuses);
    wire();
    state.series = await api(`/api/runs/${runId}/series`);
    state.viserPort = config.viser_port;
    setStatus(run);
    if (config.viser_port) state.scene = await attachScene($(viserFrame), { runId });
    start();
  }

  function onCursor(f) { listeners.push(f); }

  return { nSteps, setCursor, moveTo, reloadStep, wire, start, begin, play, togglePlay, onCursor, active };
}
