// Map page: build parameters and live progress, the route plot and the key-frame thumbnails.
import { api, el, fmt } from "./api.js";

const $ = (sel) => document.querySelector(sel);
const mapId = new URLSearchParams(location.search).get("map");

function drawRoute(canvas, xy) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  canvas.width = w * dpr; canvas.height = h * dpr;
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  const xs = xy.map((p) => p[0]), ys = xy.map((p) => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const scale = Math.min((w - 20) / (x1 - x0 || 1), (h - 20) / (y1 - y0 || 1));
  const ox = (w - (x1 - x0) * scale) / 2, oy = (h - (y1 - y0) * scale) / 2; // centred
  const sx = (x) => ox + (x - x0) * scale, sy = (y) => h - oy - (y - y0) * scale; // y north up
  ctx.strokeStyle = "#667085";
  ctx.beginPath();
  xy.forEach(([x, y], i) => (i ? ctx.lineTo(sx(x), sy(y)) : ctx.moveTo(sx(x), sy(y))));
  ctx.stroke();
  ctx.fillStyle = "#12b76a";
  for (const [x, y] of xy) { ctx.beginPath(); ctx.arc(sx(x), sy(y), 2.5, 0, 2 * Math.PI); ctx.fill(); }
}

const figure = (kf, k) => el("figure", {},
  el("img", { src: `/api/maps/${mapId}/keyframes/${k}.jpg`, alt: `key frame ${k}`, loading: "lazy" }),
  el("figcaption", {}, `kf ${k} · s ${fmt(kf.s_m[k], 1)} m · frame ${kf.frame_index[k]}`));

async function showKeyframes() {
  const kf = await api(`/api/maps/${mapId}/keyframes`);
  if (kf.count) drawRoute($("#route"), kf.xy_m);
  // While building only the recent key frames have a thumbnail to show: newest first.
  const shown = kf.complete ? kf.s_m.map((_, k) => k) : [...kf.thumbnails].reverse();
  $("#keyframes").replaceChildren(...shown.map((k) => figure(kf, k)));
  $("#kf-note").textContent = kf.complete ? "" :
    `selected so far: ${kf.count} key frames; the ${shown.length} newest shown while the build runs`;
  document.body.dataset.keyframes = String(kf.count);
  document.body.dataset.complete = String(kf.complete);
}

async function poll() {
  const m = await api(`/api/maps/${mapId}`);
  $("#map-status").textContent = m.status;
  $("#map-status").className = `sub status-${m.status}`;
  $("#map-progress").value = m.frames_total ? m.frames_read / m.frames_total : 0;
  $("#map-counts").textContent = `${m.frames_read} / ${m.frames_total} frames · ${m.keyframes} key frames`;
  $("#map-error").textContent = m.error || "";
  const c = m.config;
  $("#map-note").hidden = !c.spacing_assumed;
  $("#map-note").textContent = c.spacing_assumed
    ? `This drive has no track and no frame spacing was given: its frames are assumed ${c.spacing_m} m apart ` +
      "along a straight line, so every distance and error in metres on this map follows from that assumption. " +
      "Build it again with the frame spacing of the drive (library: \"frame spacing\") or upload its track."
    : "";
  $("#map-params tbody").replaceChildren(...Object.entries(m.config).map(([k, v]) =>
    el("tr", {}, el("th", {}, k), el("td", {}, v === null ? "–" : String(v)))));
  if (m.status === "done") await showKeyframes();
  else if (["queued", "building"].includes(m.status)) {
    // The build may finish between the two requests: the next poll shows the whole map.
    if (m.status === "building") await showKeyframes().catch(() => {});
    setTimeout(poll, 500);
  }
}

if (mapId) { $("#map-title").textContent = mapId; poll(); }
else $("#map-title").textContent = "no map given (?map=…)";
