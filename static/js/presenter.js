// Presenter mode of the run player (run.html?…&present=1, the "present" button, key P): the
// page full screen with the 3-D view large, the query frame and its match (or the SLAM grid)
// beside it, one line of big numbers (error, state, speed), the event captions big, and
// auto-play from a chosen step at a chosen speed (&play=1&speed=2 in the URL plays at once).
// Esc leaves it. The layout is style.css's body.present rules; the numbers come from the
// player's ``numbers(k)`` hook: {error, state, speed} as text.
const $ = (sel) => document.querySelector(sel);

export function wirePresenter(timeline, state, numbers) {
  const params = new URLSearchParams(location.search);

  function setUrl(on) {
    const url = new URL(location.href);
    if (on) url.searchParams.set("present", "1"); else url.searchParams.delete("present");
    history.replaceState(null, "", url);
  }

  function show(k) {
    if (!document.body.classList.contains("present")) return;
    const n = numbers(k);
    $("#p-error").textContent = n.error;
    $("#p-state").textContent = n.state;
    $("#p-speed").textContent = n.speed;
    $("#p-step").textContent = `${k} / ${timeline.nSteps() - 1}`;
  }

  function enter({ fullscreen = false } = {}) {
    document.body.classList.add("present");
    $("#present-bar").hidden = false;
    $("#p-from").value = String(state.cursor);
    setUrl(true);
    // full screen needs a click or a key press; a link with present=1 fills the window
    if (fullscreen && document.fullscreenEnabled && !document.fullscreenElement) {
      document.documentElement.requestFullscreen().catch(() => {});
    }
    show(state.cursor);
    window.dispatchEvent(new Event("resize"));
  }

  function exit() {
    document.body.classList.remove("present");
    $("#present-bar").hidden = true;
    setUrl(false);
    if (document.fullscreenElement) document.exitFullscreen().catch(() => {});
    window.dispatchEvent(new Event("resize"));
  }

  function playFrom() {
    const from = Number($("#p-from").value);
    if (!Number.isInteger(from) || from < 0) { $("#p-from").value = String(state.cursor); return; }
    timeline.play(false);
    timeline.moveTo(from);
    timeline.play(true);
  }

  $("#present").addEventListener("click", () => enter({ fullscreen: true }));
  $("#p-exit").addEventListener("click", exit);
  $("#p-play").addEventListener("click", playFrom);
  document.addEventListener("keydown", (e) => {
    if (e.target.tagName === "INPUT" && e.target.type !== "range" && e.target.type !== "checkbox") return;
    if (e.key === "Escape" && document.body.classList.contains("present")) exit();
    else if ((e.key === "p" || e.key === "P") && !e.ctrlKey && !e.metaKey) {
      if (document.body.classList.contains("present")) exit(); else enter({ fullscreen: true });
    }
  });
  timeline.onCursor(show);

  const speed = params.get("speed");
  if (speed && [...$("#speed").options].some((o) => o.value === speed)) $("#speed").value = speed;
  if (params.get("present") === "1") enter();
  if (params.get("play") === "1") timeline.play(true);
}

// The estimate's speed [m/s] at step k from positions ``posAt(i)`` (a number along a route or
// an [x, y] pair) and times ``t``, over the last few steps (text, "–" when unknown).
export function speedText(posAt, t, k, span = 4) {
  const j = Math.max(0, k - span);
  const a = posAt(j), b = posAt(k);
  if (j === k || a === null || b === null || t[k] === t[j]) return "–";
  const d = Array.isArray(a) ? Math.hypot(b[0] - a[0], b[1] - a[1]) : Math.abs(b - a);
  return `${(d / (t[k] - t[j])).toFixed(1)} m/s`;
}
