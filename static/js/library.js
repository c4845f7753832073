// Library page: sources, maps and runs with live status; upload, build and run forms.
import { api, el, fmt, uploadRaw } from "./api.js";

const $ = (sel) => document.querySelector(sel);

function mb(bytes) { return `${(bytes / 1048576).toFixed(1)} MB`; }

function fillSelect(select, rows, label) {
  const keep = select.value;
  select.replaceChildren(...rows.map((r) => el("option", { value: r.id }, label(r))));
  if (rows.some((r) => r.id === keep)) select.value = keep;
}

// Names for the tables: a source by its file name, a map by the source it was built from
// (the ids stay in the tooltips and the links).
const names = { sources: new Map(), maps: new Map() };
function sourceName(id) { return names.sources.get(id)?.name ?? id ?? "–"; }
function mapName(id) {
  const m = names.maps.get(id);
  if (!m) return id ?? "–";
  const spacing = m.config && m.config.keyframe_spacing_m ? `, key frames every ${m.config.keyframe_spacing_m} m` : "";
  return `${sourceName(m.source_id)}${spacing}`;
}
const named = (text, id) => el("span", { title: id || "" }, text);

function progressCell(value) {
  const p = el("progress", { max: "1" });
  p.value = value;
  return el("td", {}, p, ` ${Math.round(value * 100)} %`);
}

async function refresh() {
  const [sources, maps, runs] = await Promise.all([api("/api/sources"), api("/api/maps"), api("/api/runs")]);
  names.sources = new Map(sources.map((x) => [x.id, x]));
  names.maps = new Map(maps.map((x) => [x.id, x]));
  $("#sources tbody").replaceChildren(...sources.map((s) => el("tr", { "data-id": s.id },
    el("td", {}, s.id), el("td", {}, s.name), el("td", {}, s.frames), el("td", {}, mb(s.bytes)),
    el("td", {}, fmt(s.fps, 1)), el("td", {}, s.has_track ? "yes" : "no"),
    el("td", {}, el("button", { onclick: () => removeSource(s.id) }, "delete")))));
  $("#maps tbody").replaceChildren(...maps.map((m) => el("tr", { "data-id": m.id },
    el("td", {}, el("a", { href: `map.html?map=${encodeURIComponent(m.id)}`, title: m.id }, mapName(m.id))), el("td", {}, named(sourceName(m.source_id), m.source_id)), el("td", { class: `status-${m.status}` }, m.status),
    progressCell(m.frames_total ? m.frames_read / m.frames_total : 0), el("td", {}, m.keyframes),
    el("td", { class: "error" }, m.error || ""))));
  const picked = new Set([...document.querySelectorAll("#runs input.pick:checked")].map((c) => c.value));
  $("#runs tbody").replaceChildren(...runs.map((r) => el("tr", { "data-id": r.id },
    el("td", {}, pickBox(r.id, picked.has(r.id)),
      el("a", { href: `run.html?run=${encodeURIComponent(r.id)}` }, r.name || r.id),
      r.parent_id ? el("small", { class: "sub" }, ` fork of ${r.parent_id} at ${r.fork_step}`) : ""),
    el("td", {}, r.map_id ? named(mapName(r.map_id), r.map_id) : r.label), el("td", {}, named(sourceName(r.query_id), r.query_id)),
    el("td", { class: `status-${r.status}` }, r.status), progressCell(r.progress),
    el("td", {}, r.quality || "–"),
    el("td", {}, el("a", { href: `run.html?run=${encodeURIComponent(r.id)}` }, "open player"),
      r.status === "interrupted"
        ? el("button", { class: "resume", title: "go on from the run's last checkpoint", onclick: (e) => resumeRun(r.id, e.currentTarget) }, "resume")
        : ""))));
  // each form starts a run of its kind (data-kind) on the sources that feed that kind
  const feeding = (form) => sources.filter((s) => s.feeds === form.dataset.kind);
  fillSelect($("#map-form [name=source_id]"), feeding($("#run-form")), (s) => `${s.name} (${s.id})`);
  fillSelect($("#run-form [name=query_id]"), feeding($("#run-form")), (s) => `${s.name} (${s.id})`);
  fillSelect($("#slam-form [name=source_id]"), feeding($("#slam-form")), (s) => `${s.name} (${s.frames} scans, ${s.id})`);
  fillSelect($("#run-form [name=map_id]"), maps.filter((m) => m.status === "done"), (m) => `${mapName(m.id)} (${m.keyframes} kf)`);
  formDefaults();
  const busy = maps.some((m) => ["queued", "building"].includes(m.status)) ||
    runs.some((r) => ["queued", "running"].includes(r.status));
  setTimeout(refresh, busy ? 500 : 3000);
}

// Defaults that follow what is selected (only while the viewer has not changed the field):
// the query is another drive than the map's own; its truth is its track, else the frame
// index when it has as many frames as the map's drive (aligned drives such as Gardens
// Point), else none; a map of a drive without a track gets a frame spacing; a corrected
// CARMEN log (odometry = truth) gets the README's odometry noise, and the form says so.
const touched = new Set();
function formDefaults() {
  const runForm = $("#run-form");
  const map = names.maps.get(runForm.querySelector("[name=map_id]").value);
  const query = runForm.querySelector("[name=query_id]");
  if (map && !touched.has(query) && query.value === map.source_id) {
    const other = [...query.options].find((o) => o.value !== map.source_id);
    if (other) query.value = other.value;
  }
  const q = names.sources.get(query.value);
  const truth = runForm.querySelector("[name=truth]");
  if (q && !touched.has(truth)) {
    const aligned = map && names.sources.get(map.source_id)?.frames === q.frames;
    truth.value = q.has_track ? "track" : aligned ? "index" : "none";
  }
  const trackOpt = [...truth.options].find((o) => o.value === "track");
  if (trackOpt) trackOpt.disabled = Boolean(q && !q.has_track);
  const src = names.sources.get($("#map-form [name=source_id]").value);
  const spacing = $("#map-form [name=spacing_m]");
  spacing.disabled = Boolean(src && src.has_track);
  spacing.placeholder = src && src.has_track ? "from its track" : "1 (assumed)";
  const log = names.sources.get($("#slam-form [name=source_id]").value);
  const corrected = Boolean(log && log.codec === "carmen" && log.has_track && /corrected/i.test(log.name));
  const note = $("#slam-note");
  note.textContent = !log ? "" : corrected
    ? `${log.name}: a corrected CARMEN log — its odometry is the corrected pose (the truth), so without noise dead reckoning is exact; the README adds σ 0.03 m / 0.01 rad.`
    : `${log.name}: ${log.codec} log, ${log.frames} scans, ${log.has_track ? "with" : "no"} truth poses; its own odometry is used.`;
  for (const [name, value] of [["sigma_xy_m", corrected ? "0.03" : "0"], ["sigma_yaw_rad", corrected ? "0.01" : "0"]]) {
    const input = $(`#slam-form [name=${name}]`);
    if (!touched.has(input)) input.value = value;
  }
}

function pickBox(id, checked) {
  const box = el("input", { type: "checkbox", class: "pick", value: id, title: "compare", "aria-label": `compare ${id}` });
  box.checked = checked;
  return box;
}

// The runs ticked in the table, side by side on one timeline (runs of one input).
function compareSelected() {
  const ids = [...document.querySelectorAll("#runs input.pick:checked")].map((c) => c.value);
  if (ids.length) location.href = `compare.html?runs=${ids.map(encodeURIComponent).join(",")}`;
}

// An interrupted run goes on from its last checkpoint (its steps equal an uninterrupted run's).
// The table shows the new status at its next refresh.
async function resumeRun(id, button) {
  button.disabled = true;
  button.textContent = "resuming…";
  try {
    await api(`/api/runs/${id}/resume`, { method: "POST" });
  } catch (e) { button.disabled = false; button.textContent = "resume"; alert(e.message); }
}

async function removeSource(id) {
  try { await api(`/api/sources/${id}`, { method: "DELETE" }); } catch (e) { alert(e.message); }
}

async function upload(file, track) {
  const bar = $("#upload-progress");
  const msg = $("#upload-msg");
  bar.hidden = false;
  msg.textContent = `uploading ${file.name}…`;
  msg.className = "";
  try {
    const src = await uploadRaw(`/api/sources?filename=${encodeURIComponent(file.name)}`, file, (p) => { bar.value = p; });
    if (track) {
      const res = await fetch(`/api/sources/${src.id}/track?filename=${encodeURIComponent(track.name)}`, { method: "PUT", body: track });
      if (!res.ok) throw new Error(`track: ${(await res.json()).detail}`);
    }
    msg.textContent = `added ${src.id}: ${src.frames} ${src.feeds === $("#slam-form").dataset.kind ? "scans" : "frames"}`;
  } catch (e) {
    msg.textContent = e.message;
    msg.className = "error";
  }
}

function formJson(form) {
  const out = {};
  for (const [k, v] of new FormData(form).entries()) {
    const input = form.querySelector(`[name=${k}]`);
    if (input && input.type === "number" && v === "") continue; // left empty: the server's default
    out[k] = input && input.type === "number" ? Number(v) : v;
  }
  return out;
}

// The run request of the form: its fields, the parameters (JSON nested like a --config file's
// [localize] table; the server names a wrong key) and, when a truth table is chosen, that file
// attached to the query first (PUT /api/sources/{id}/truth, checked there).
async function runBody(form) {
  const body = formJson(form);
  delete body.truth_file;
  const text = (body.config || "").trim();
  delete body.config;
  if (text) {
    try { body.config = JSON.parse(text); } catch (err) { throw new Error(`parameters: not JSON (${err.message})`); }
  }
  if (body.query_scale !== undefined) { // a LocalizeConfig key: it goes with the parameters
    body.config = { ...(body.config || {}), query_scale: body.query_scale };
  }
  delete body.query_scale;
  const table = $("#truth-file").files[0];
  if (table) {
    const res = await fetch(`/api/sources/${encodeURIComponent(body.query_id)}/truth?filename=${encodeURIComponent(table.name)}`, { method: "PUT", body: table });
    if (!res.ok) throw new Error(`truth table: ${(await res.json()).detail}`);
  }
  return body;
}

function wire() {
  for (const form of ["#map-form", "#run-form", "#slam-form"]) {
    // a field the viewer set keeps its value until another map, drive or log is selected
    $(form).addEventListener("change", (e) => {
      const t = e.target;
      if (["map_id", "query_id", "source_id"].includes(t.name)) touched.clear();
      if (t.name !== "map_id" && t.name !== "source_id") touched.add(t);
      formDefaults();
    });
  }
  $("#compare-runs").addEventListener("click", compareSelected);
  const drop = $("#drop");
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    const files = [...e.dataTransfer.files];
    const video = files.find((f) => !/\.(csv|gpx)$/i.test(f.name));
    const track = files.find((f) => /\.(csv|gpx)$/i.test(f.name));
    if (video) upload(video, track);
  });
  $("#upload-btn").addEventListener("click", () => {
    const f = $("#file-input").files[0];
    if (f) upload(f, $("#track-input").files[0]);
  });
  $("#map-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    $("#map-msg").textContent = "";
    try { await api("/api/maps", { method: "POST", json: formJson(e.target) }); } catch (err) { $("#map-msg").textContent = err.message; }
  });
  $("#slam-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    $("#slam-msg").textContent = "";
    const f = formJson(e.target);
    const body = { kind: e.target.dataset.kind, source_id: f.source_id, n_particles: f.particles, seed: f.seed, delay_s: f.delay_s };
    if (f.sigma_xy_m > 0 || f.sigma_yaw_rad > 0) body.odometry_noise = { sigma_xy_m: f.sigma_xy_m, sigma_yaw_rad: f.sigma_yaw_rad };
    try {
      const run = await api("/api/runs", { method: "POST", json: body });
      location.href = `run.html?run=${encodeURIComponent(run.id)}`;
    } catch (err) { $("#slam-msg").textContent = err.message; }
  });
  $("#run-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    $("#run-msg").textContent = "";
    try {
      const run = await api("/api/runs", { method: "POST", json: await runBody(e.target) });
      location.href = `run.html?run=${encodeURIComponent(run.id)}`;
    } catch (err) { $("#run-msg").textContent = err.message; }
  });
}

wire();
refresh();
