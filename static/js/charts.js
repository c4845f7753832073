// Canvas charts of the visual run player over the map (K over the key frames, the particles'
// histogram) and the short axis values every chart uses; the time series over the steps are
// uPlot charts (series_chart.js).

function setup(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth || 300;
  const h = canvas.clientHeight || 140;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  ctx.font = "11px system-ui, sans-serif";
  return { ctx, w, h };
}

export const PAD = { l: 42, r: 8, t: 8, b: 18 };

// An axis value in at most 5 characters: 1980 → "1.98k", 0.5 → "0.5", 2e-5 → "2e-5".
export function axisLabel(v) {
  if (!Number.isFinite(v)) return "";
  v = Number(v.toPrecision(3)); // 999.9 → 1000 → "1k"
  const a = Math.abs(v);
  const trim = (x) => String(Number(x.toPrecision(3)));
  if (a === 0) return "0";
  if (a >= 1e9) return `${trim(v / 1e9)}G`;
  if (a >= 1e6) return `${trim(v / 1e6)}M`;
  if (a >= 1000) return `${trim(v / 1e3)}k`;
  if (a >= 0.01) return trim(v);
  const [m, e] = v.toExponential(0).split("e");
  return `${m}e${Number(e)}`;
}

function extent(arrays) {
  let lo = Infinity, hi = -Infinity;
  for (const a of arrays) for (const v of a) if (v !== null && Number.isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!Number.isFinite(lo)) return [0, 1];
  if (hi - lo < 1e-9) return [lo - 1, hi + 1];
  return [Math.min(lo, 0), hi];
}

function axes(ctx, w, h, x0, x1, y0, y1) {
  ctx.strokeStyle = "#d0d5dd";
  ctx.fillStyle = "#667085";
  ctx.beginPath();
  ctx.moveTo(PAD.l, PAD.t); ctx.lineTo(PAD.l, h - PAD.b); ctx.lineTo(w - PAD.r, h - PAD.b);
  ctx.stroke();
  ctx.textAlign = "right";
  ctx.fillText(axisLabel(y1), PAD.l - 4, PAD.t + 8);
  ctx.fillText(axisLabel(y0), PAD.l - 4, h - PAD.b);
  ctx.textAlign = "left";
  ctx.fillText(String(Math.round(x0)), PAD.l, h - 4);
  ctx.textAlign = "right";
  ctx.fillText(String(Math.round(x1)), w - PAD.r, h - 4);
  const sx = (x) => PAD.l + ((x - x0) / (x1 - x0 || 1)) * (w - PAD.l - PAD.r);
  const sy = (y) => h - PAD.b - ((y - y0) / (y1 - y0 || 1)) * (h - PAD.t - PAD.b);
  return { sx, sy };
}

function vline(ctx, x, h, color) {
  ctx.strokeStyle = color;
  ctx.lineWidth = 1.5;
  ctx.beginPath(); ctx.moveTo(x, PAD.t); ctx.lineTo(x, h - PAD.b); ctx.stroke();
  ctx.lineWidth = 1;
}

// K over the map: bars at key-frame arc lengths; markers {x, color}.
export function scoresChart(canvas, keyframeS, scoredIdx, scores, markers) {
  const { ctx, w, h } = setup(canvas);
  const x0 = keyframeS[0] ?? 0, x1 = keyframeS[keyframeS.length - 1] ?? 1;
  const [y0, y1] = extent([scores]);
  const { sx, sy } = axes(ctx, w, h, x0, x1, y0, y1);
  const barW = Math.max(1, (w - PAD.l - PAD.r) / Math.max(keyframeS.length, 1) - 1);
  ctx.fillStyle = "#7a9cc6";
  scoredIdx.forEach((kf, i) => {
    const x = sx(keyframeS[kf]);
    const top = sy(scores[i]);
    const base = sy(Math.max(y0, 0));
    ctx.fillRect(x - barW / 2, Math.min(top, base), barW, Math.abs(base - top));
  });
  for (const m of markers) if (m.x !== null && m.x !== undefined) vline(ctx, sx(m.x), h, m.color);
}

// Weighted histogram of particle positions along the route.
export function particleHistogram(canvas, sM, logW, lo, hi, markers, bins = 80) {
  const { ctx, w, h } = setup(canvas);
  const counts = new Float64Array(bins);
  let maxLw = -Infinity;
  for (const v of logW) maxLw = Math.max(maxLw, v);
  sM.forEach((s, i) => {
    const b = Math.min(bins - 1, Math.max(0, Math.floor(((s - lo) / (hi - lo || 1)) * bins)));
    counts[b] += Math.exp(logW[i] - maxLw);
  });
  const [y0, y1] = extent([Array.from(counts)]);
  const { sx, sy } = axes(ctx, w, h, lo, hi, y0, y1);
  ctx.fillStyle = "#f59e0b";
  const bw = (hi - lo) / bins;
  counts.forEach((c, b) => {
    const xa = sx(lo + b * bw), xb = sx(lo + (b + 1) * bw);
    ctx.fillRect(xa, sy(c), Math.max(1, xb - xa - 0.5), sy(0) - sy(c));
  });
  for (const m of markers) if (m.x !== null && m.x !== undefined) vline(ctx, sx(m.x), h, m.color);
}
