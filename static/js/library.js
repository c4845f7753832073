// Library page: sources, maps and runs with live status; upload, build and run forms.
import { api, el, fmt, uploadRaw } from "./api.js";

const $ = (sel) => document.querySelector(sel);

function mb(bytes) { return `${(bytes / 1048576).toFixed(1)} MB`; }

function fillSelect(select, rows, label) {
  const keep = select.value;
  select.replaceChildren(...rows.map((r) => el("option", { value: r.id }, label(r))));
  if (rows.some((r) => r.id === keep)) select.value = keep;
}

function progressCell(value) {
  const p = el("progress", { max: "1" });
  p.value = value;
  return el("td", {}, p, ` ${Math.round(value * 100)} %`);
}

async function refresh() {
  const [sources, maps, runs] = await Promise.all([api("/api/sources"), api("/api/maps"), api("/api/runs")]);
  $("#sources tbody").replaceChildren(...sources.map((s) => el("tr", { "data-id": s.id },
    el("td", {}, s.id), el("td", {}, s.name), el("td", {}, s.frames), el("td", {}, mb(s.bytes)),
    el("td", {}, fmt(s.fps, 1)), el("td", {}, s.has_track ? "yes" : "no"),
    el("td", {}, el("button", { onclick: () => removeSource(s.id) }, "delete")))));
  $("#maps tbody").replaceChildren(...maps.map((m) => el("tr", { "data-id": m.id },
    el("td", {}, el("a", { href: `map.html?map=${encodeURIComponent(m.id)}` }, m.id)), el("td", {}, m.source_id), el("td", { class: `status-${m.status}` }, m.status),
    progressCell(m.frames_total ? m.frames_read / m.frames_total : 0), el("td", {}, m.keyframes),
    el("td", { class: "error" }, m.error || ""))));
  const picked = new Set([...document.querySelectorAll("#runs input.pick:checked")].map((c) => c.value));
  $("#runs tbody").replaceChildren(...runs.map((r) => el("tr", { "data-id": r.id },
    el("td", {}, pickBox(r.id, picked.has(r.id)),
      el("a", { href: `run.html?run=${encodeURIComponent(r.id)}` }, r.name || r.id),
      r.parent_id ? el("small", { class: "sub" }, ` fork of ${r.parent_id} at ${r.fork_step}`) : ""),
    el("td", {}, r.label), el("td", {}, r.query_id),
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
  fillSelect($("#run-form [name=map_id]"), maps.filter((m) => m.status === "done"), (m) => `${m.id} (${m.keyframes} kf)`);
  const busy = maps.some((m) => ["queued", "building"].includes(m.status)) ||
    runs.some((r) => ["queued", "running"].includes(r.status));
  setTimeout(refresh, busy ? 500 : 3000);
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
  const table = $("#truth-file").files[0];
  if (table) {
    const res = await fetch(`/api/sources/${encodeURIComponent(body.query_id)}/truth?filename=${encodeURIComponent(table.name)}`, { method: "PUT", body: table });
    if (!res.ok) throw new Error(`truth table: ${(await res.json()).detail}`);
  }
  return body;
}

function wire() {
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
