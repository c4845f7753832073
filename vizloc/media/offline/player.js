// The offline run player of a vizloc bundle: a classic script (file:// pages load no ES module
// and may not fetch()), over window.VIZLOC_RUN (data/run.js). The frame of step k is frame k of
// clip.mp4 (one frame per step); the numbers are formatted as the live run player formats them.
(function () {
  "use strict";
  const run = window.VIZLOC_RUN;
  const $ = (sel) => document.querySelector(sel);
  const video = $("#clip"), scrub = $("#scrub"), label = $("#cursor-label");
  if (!run) {
    $("#message").hidden = false;
    $("#message").textContent = "data/run.js is missing: this page needs the bundle's folder as it was unzipped.";
    return;
  }

  // the live player's fmt (static/js/api.js): fixed decimals, "–" for a missing value
  function fmt(v, digits) {
    if (v === null || v === undefined || Number.isNaN(v)) return "–";
    return typeof v === "number" ? v.toFixed(digits) : String(v);
  }
  function xy(p, d) { return p ? `${fmt(p[0], d)}, ${fmt(p[1], d)}` : "–"; }
  const formats = {
    int: (v) => (v === null || v === undefined ? "–" : String(v)),
    num: (v, d) => fmt(v, d),
    num_unit: (v, d) => (v === null || v === undefined ? "–" : `${fmt(v, d)} ${run.unit}`),
    text: (v) => String(v),
    xy: (v, d) => xy(v, d),
    pose: (v, d) => (v ? `${xy(v, d)} · ${fmt((v[2] * 180) / Math.PI, 1)}` : "–"),
    of_particles: (v, d) => `${fmt(v, d)} / ${run.n_particles}`,
  };

  const rows = run.fields.map((f) => {
    const row = document.createElement("div");
    const k = document.createElement("span"), v = document.createElement("span");
    k.className = "k"; v.className = "v"; k.textContent = f.label; v.dataset.key = f.key;
    row.append(k, v);
    $("#numbers").append(row);
    return { field: f, node: v };
  });

  document.title = `vizloc — ${run.name} (offline)`;
  $("#title").textContent = `${run.name} · ${run.kind} run · ${run.steps} steps`;
  scrub.max = String(run.steps - 1);
  let cursor = 0, playing = null;

  function show(k) {
    cursor = Math.max(0, Math.min(run.steps - 1, k));
    scrub.value = String(cursor);
    label.textContent = `${cursor} / ${run.steps - 1}`;
    $("#n-step").textContent = String(cursor);
    for (const { field, node } of rows) {
      node.textContent = formats[field.format](run.columns[field.key][cursor], field.digits);
    }
    document.body.dataset.step = String(cursor);
    if (!playing) video.currentTime = (cursor + 0.5) / run.fps; // the middle of frame k
  }
  video.addEventListener("seeked", () => {
    document.body.dataset.shown = String(Math.floor(video.currentTime * run.fps));
  });
  video.addEventListener("error", () => {
    $("#message").hidden = false;
    $("#message").textContent = "clip.mp4 could not be played (the numbers still follow the slider).";
  });

  function stop() {
    if (!playing) return;
    cancelAnimationFrame(playing); playing = null;
    video.pause();
    $("#play").textContent = "▶ play";
    show(cursor);
  }
  function play() {
    if (playing) return stop();
    if (cursor >= run.steps - 1) show(0);
    $("#play").textContent = "❚❚ pause";
    video.play();
    const tick = () => {
      const k = Math.min(run.steps - 1, Math.floor(video.currentTime * run.fps));
      if (k !== cursor) { playing = -1; show(k); }
      if (video.ended || k >= run.steps - 1) { playing = -1; stop(); return; }
      playing = requestAnimationFrame(tick);
    };
    playing = requestAnimationFrame(tick);
  }

  scrub.addEventListener("input", () => { stop(); show(Number(scrub.value)); });
  $("#play").addEventListener("click", play);
  document.addEventListener("keydown", (e) => {
    if (e.target === scrub && (e.key === "ArrowLeft" || e.key === "ArrowRight")) return; // the slider moves itself
    const keys = { ArrowLeft: cursor - 1, ArrowRight: cursor + 1, Home: 0, End: run.steps - 1 };
    if (e.key in keys) { e.preventDefault(); stop(); show(keys[e.key]); }
    else if (e.key === " ") { e.preventDefault(); play(); }
  });
  const start = Number(new URLSearchParams(location.search).get("step"));
  show(Number.isInteger(start) ? start : 0);
})();
