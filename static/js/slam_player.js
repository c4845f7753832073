// Run player of a PF-SLAM run (run.js starts it): the same scrub bar, keys, play/step and job
// controls as a visual run (timeline.js), with the occupancy grid of the cursor
// step drawn on a canvas under the scan rays, the particles and the SLAM / dead-reckoning /
// truth trajectories, the ESS and error time series, and the viser view following the cursor.
import { api, fmt } from "./api.js";
import { speedText, wirePresenter } from "./presenter.js";
import { chartGroup } from "./series_chart.js";
import { createTimeline, timelineState } from "./timeline.js";

const $ = (sel) => document.querySelector(sel);
const COLORS = { slam: "#d92d20", dr: "#f79009", truth: "#12b76a", scan: "#06aed4", particle: "#2563eb" };

const runId = new URLSearchParams(location.search).get("run");
const state = {
  run: null,
  series: null,
  view: null, // { step, grid (Image), scan }
  viserPort: null,
  final: [],
  ...timelineState(),
};
const timeline = createTimeline(state, runId, {
  final: state.final,
  drawSeries,
  showStep,
  appendStep,
  setStatus,
  keyTypes: ["range", "checkbox"],
  onResize: () => { charts.resize(); drawMap(); },
});
const charts = chartGroup((k) => timeline.moveTo(k));
let essChart = null, errorChart = null;

// The SLAM trajectory as known at step k: the last loop closure's corrected poses at or
// before k, then the estimates after it (the map of step k is drawn at these poses).
function slamTrack(ser, k) {
  let last = null;
  for (const c of ser.closures || []) if (c.step <= k) last = c;
  if (!last) return ser.slam;
  return last.xy.concat(ser.slam.slice(last.xy.length));
}

function setStatus(run) {
  state.run = run;
  $("#run-status").textContent = `PF-SLAM · ${run.status} · ${run.steps}/${run.total} steps`;
  $("#run-status").className = `sub status-${run.status}`;
  const active = !state.final.includes(run.status);
  $("#job-pause").disabled = !(active && run.status !== "paused");
  $("#job-resume").disabled = !["paused", "interrupted"].includes(run.status);
  $("#job-step").disabled = run.status !== "paused";
  const rec = $("#export-viser");
  rec.hidden = active || !state.viserPort;
  if (!rec.hidden) {
    const file = `${location.origin}/api/runs/${runId}/recording.viser`;
    rec.href = `${location.origin}/viser/?playbackPath=${encodeURIComponent(file)}`;
  }
}

function dist(a, b) { return a && b ? Math.hypot(a[0] - b[0], a[1] - b[1]) : null; }

// The ESS and error charts: new data when steps came in, the cursor line always.
function drawSeries() {
  const s = state.series;
  if (!s) return;
  if (!essChart) {
    essChart = charts.add($("#chart-slam-ess"), [{ label: "ESS", color: "#067647" }]);
    errorChart = charts.add($("#chart-slam-error"), [
      { label: "dead reckoning (m)", color: COLORS.dr },
      { label: "SLAM (m)", color: COLORS.slam },
    ]);
  }
  if (essChart.n !== s.step.length) {
    charts.setData(essChart, s.step, [s.ess]);
    charts.setData(errorChart, s.step, [s.dr.map((p, i) => dist(p, s.truth[i])), s.error_m]);
  }
  charts.setCursor(state.cursor);
}

// The grid of a step, cropped to its known cells, and where it lies (X-Grid-* headers).
async function loadGrid(base) {
  const res = await fetch(`${base}/grid.png?crop=1`);
  if (!res.ok) throw new Error(`${res.status}: grid of ${base}`);
  const [ox, oy] = res.headers.get("X-Grid-Origin").split(",").map(Number);
  const [rows, cols] = res.headers.get("X-Grid-Shape").split(",").map(Number);
  const cell = Number(res.headers.get("X-Grid-Cell"));
  const image = await createImageBitmap(await res.blob());
  return { image, ox, oy, rows, cols, cell };
}

// Fetch and show step k: its numbers, grid, scan and particles on the map canvas.
async function showStep(k) {
  const base = `/api/runs/${runId}/steps/${k}`;
  const [step, grid] = await Promise.all([api(base), loadGrid(base)]);
  const scan = step.has_scan ? await api(`${base}/scan`) : null;
  state.view = { step, grid, scan };
  renderStep(step);
  drawMap();
}

function xy(p) { return p ? `${fmt(p[0], 2)}, ${fmt(p[1], 2)}` : "–"; }

function renderStep(s) {
  $("#s-step").textContent = String(s.step);
  $("#s-scan").textContent = String(s.scan_index);
  $("#s-t").textContent = fmt(s.t_s, 2);
  $("#s-pose").textContent = `${xy(s.pose)} · ${fmt((s.pose[2] * 180) / Math.PI, 1)}`;
  $("#s-dr").textContent = xy(s.dead_reckoning);
  $("#s-truth").textContent = xy(s.truth_pose);
  $("#s-error").textContent = fmt(s.error_m, 3);
  $("#s-ess").textContent = `${fmt(s.ess, 1)} / ${s.n_particles}`;
  $("#s-resampled").classList.toggle("on", s.resampled);
  const loop = s.loop_closed_with;
  $("#s-loop").classList.toggle("on", loop !== null && loop !== undefined);
  $("#s-loop").title = loop === null || loop === undefined ? "" : `closed a loop on step ${loop}: the trajectory and map before it were corrected`;
  document.body.dataset.step = String(s.step);
}

// Bounding box [x0, x1, y0, y1] of the trajectories up to the step and the step's scan hits,
// with a 3 m margin and at least 12 m a side; clipped to the grid ``whole``.
function seenBox(s, scan, whole) {
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  const add = (p) => { if (p) { x0 = Math.min(x0, p[0]); x1 = Math.max(x1, p[0]); y0 = Math.min(y0, p[1]); y1 = Math.max(y1, p[1]); } };
  const ser = state.series;
  for (const name of ["slam", "dr", "truth"]) for (let i = 0; i <= s.step && i < ser[name].length; i++) add(ser[name][i]);
  add(s.pose);
  if (scan) scan.endpoints_xy_m.forEach((e, i) => { if (scan.hit[i]) add(e); });
  const m = 3, min = 12;
  x0 -= m; x1 += m; y0 -= m; y1 += m;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const hw = Math.max((x1 - x0) / 2, min / 2), hh = Math.max((y1 - y0) / 2, min / 2);
  return [Math.max(cx - hw, whole[0]), Math.min(cx + hw, whole[1]), Math.max(cy - hh, whole[2]), Math.min(cy + hh, whole[3])];
}

// The map canvas: grid image of the step, then trajectories, scan rays, particles and the pose.
function drawMap() {
  const v = state.view;
  const canvas = $("#slam-map");
  if (!v) return;
  const dpr = window.devicePixelRatio || 1;
  const cw = canvas.clientWidth || 600, ch = canvas.clientHeight || 500;
  if (canvas.width !== Math.round(cw * dpr) || canvas.height !== Math.round(ch * dpr)) {
    canvas.width = Math.round(cw * dpr);
    canvas.height = Math.round(ch * dpr);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.fillStyle = "#808080";
  ctx.fillRect(0, 0, cw, ch);
  const s = v.step;
  const { rows, cols, ox, oy, cell } = v.grid;
  // world window: the whole grid, 20 m around the robot, or (default) what the run has seen:
  // the trajectories so far and this scan, with a margin
  let x0 = ox, x1 = ox + cols * cell, y0 = oy, y1 = oy + rows * cell;
  if ($("#l-follow").checked) {
    const half = 10;
    x0 = s.pose[0] - half; x1 = s.pose[0] + half; y0 = s.pose[1] - half; y1 = s.pose[1] + half;
  } else if (!$("#l-whole").checked) {
    [x0, x1, y0, y1] = seenBox(s, v.scan, [x0, x1, y0, y1]);
  }
  const scale = Math.min(cw / (x1 - x0), ch / (y1 - y0)); // px per metre
  const offX = (cw - (x1 - x0) * scale) / 2, offY = (ch - (y1 - y0) * scale) / 2;
  const px = (x) => offX + (x - x0) * scale;
  const py = (y) => offY + (y1 - y) * scale; // north up
  ctx.imageSmoothingEnabled = scale * cell < 1; // smooth only when cells are below a pixel
  ctx.imageSmoothingQuality = "high";
  ctx.drawImage(v.grid.image, px(ox), py(oy + rows * cell), cols * cell * scale, rows * cell * scale);
  const upto = s.step;
  const ser = state.series;
  if ($("#l-trails").checked && ser) {
    // truth last and thinner, dashed: where SLAM is right it lies on the SLAM line
    for (const [name, color, width] of [["dr", COLORS.dr, 3], ["slam", COLORS.slam, 3], ["truth", COLORS.truth, 1.5]]) {
      const pts = name === "slam" ? slamTrack(ser, upto) : ser[name];
      ctx.strokeStyle = color;
      ctx.lineWidth = width;
      ctx.setLineDash(name === "truth" ? [6, 4] : []);
      ctx.beginPath();
      let pen = false;
      for (let i = 0; i <= upto && i < pts.length; i++) {
        const p = pts[i];
        if (!p) { pen = false; continue; }
        if (pen) ctx.lineTo(px(p[0]), py(p[1])); else ctx.moveTo(px(p[0]), py(p[1]));
        pen = true;
      }
      ctx.stroke();
    }
    ctx.setLineDash([]);
  }
  if ($("#l-scan").checked && v.scan) {
    const [sx, sy] = v.scan.origin;
    ctx.lineWidth = 1;
    ctx.strokeStyle = "rgba(6, 174, 212, 0.35)";
    ctx.beginPath();
    v.scan.endpoints_xy_m.forEach((e, i) => {
      if (!v.scan.hit[i]) return;
      ctx.moveTo(px(sx), py(sy)); ctx.lineTo(px(e[0]), py(e[1]));
    });
    ctx.stroke();
    ctx.fillStyle = COLORS.scan;
    v.scan.endpoints_xy_m.forEach((e, i) => {
      if (v.scan.hit[i]) ctx.fillRect(px(e[0]) - 1.5, py(e[1]) - 1.5, 3, 3);
    });
  }
  if ($("#l-particles").checked && s.particles) {
    ctx.fillStyle = COLORS.particle;
    const p = s.particles;
    for (let i = 0; i < p.x_m.length; i++) {
      ctx.beginPath();
      ctx.arc(px(p.x_m[i]), py(p.y_m[i]), 2.5, 0, 2 * Math.PI);
      ctx.fill();
    }
  }
  // the estimate: a red arrow along its yaw
  const [ex, ey, yaw] = s.pose;
  const len = Math.max(12, 0.6 * scale);
  ctx.strokeStyle = COLORS.slam;
  ctx.fillStyle = COLORS.slam;
  ctx.lineWidth = 3;
  ctx.beginPath();
  ctx.moveTo(px(ex), py(ey));
  ctx.lineTo(px(ex) + len * Math.cos(yaw), py(ey) - len * Math.sin(yaw));
  ctx.stroke();
  ctx.beginPath();
  ctx.arc(px(ex), py(ey), 4, 0, 2 * Math.PI);
  ctx.fill();
  ctx.lineWidth = 1;
  // scale bar
  const bar = [1, 2, 5, 10, 20, 50].find((m) => m * scale >= 60) || 100;
  ctx.fillStyle = "#101828";
  ctx.fillRect(12, ch - 16, bar * scale, 4);
  ctx.font = "12px system-ui, sans-serif";
  ctx.fillText(`${bar} m`, 12, ch - 22);
  canvas.dataset.step = String(s.step);
}

// A live step message into the series (positions as (x, y); truth null where there is none).
function appendStep(msg) {
  const s = state.series;
  s.step.push(msg.step); s.t_s.push(msg.t_s); s.ess.push(msg.ess);
  s.resampled.push(msg.resampled); s.score.push(msg.score); s.error_m.push(msg.error_m);
  s.slam.push(msg.pose.slice(0, 2)); s.dr.push(msg.dead_reckoning.slice(0, 2));
  s.truth.push(msg.truth_pose ? msg.truth_pose.slice(0, 2) : null);
}

// Start the player on the run ``run`` (GET /api/runs/{id}) with the server's ``config``.
export async function start(run, config) {
  $("#export-tum").href = `/api/runs/${runId}/trajectory.tum`;
  $("#export-csv").href = `/api/runs/${runId}/trajectory.csv`;
  $("#export-report").hidden = true;
  for (const id of ["#l-scan", "#l-particles", "#l-trails", "#l-follow", "#l-whole"]) $(id).addEventListener("change", drawMap);
  await timeline.begin(run, config, "#slam-viser");
  wirePresenter(timeline, state, presentNumbers);
}

// The presenter's big numbers at step k, from the series: the error against the truth, the
// last loop closure, the robot's speed.
function presentNumbers(k) {
  const s = state.series;
  const err = s.error_m[k];
  let loop = null;
  for (const c of s.closures || []) if (c.step <= k) loop = c;
  return {
    error: err === null || err === undefined ? "no truth" : `${fmt(err, 2)} m`,
    state: loop ? `mapping · loop closed at ${loop.step}` : "mapping",
    speed: speedText((i) => s.slam[i] || null, s.t_s, k),
  };
}
