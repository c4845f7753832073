// Time-series charts over the steps of a run (the run player, the compare view), on uPlot
// (static/vendor, loaded as a classic script before the page's modules): a group of charts
// shares one x range and one hover cursor; drag across a chart to zoom every chart of the
// group to those steps, double-click to see them all again; the legend under each chart gives
// the values at the hovered step; the group's cursor (the player's step) is a line on every
// chart; a click picks a step. Axis values are short (axisLabel: 1980 → "1.98k").
import { axisLabel } from "./charts.js";

const uPlot = globalThis.uPlot;
let groups = 0;

// A group of charts; ``onPick(k)`` gets the x value (step / input) a click picked; ``xLabel``
// names the x values in the legends.
export function chartGroup(onPick, { xLabel = "step" } = {}) {
  const key = `steps-${++groups}`;
  const charts = [];
  let cursorX = null;
  let zooming = false;

  function placeCursor(c) {
    const { min, max } = c.u.scales.x;
    if (min !== null && min !== undefined) { c.el.dataset.xMin = String(Math.round(min)); c.el.dataset.xMax = String(Math.round(max)); }
    const line = c.line;
    if (cursorX === null || !c.u.data[0].length) { line.hidden = true; return; }
    const left = c.u.valToPos(cursorX, "x");
    line.hidden = !(left >= 0 && left <= c.u.over.clientWidth);
    line.style.left = `${left}px`; // CSSOM: allowed by the CSP
  }

  // A chart in ``el`` (an empty div) of ``lines`` [{label, color, width?, dash?}].
  function add(el, lines, { height = 150, yRange = null } = {}) {
    const width = () => Math.max(200, el.clientWidth || 400);
    const opts = {
      width: width(),
      height,
      cursor: { sync: { key, setSeries: false }, drag: { x: true, y: false, setScale: true }, points: { size: 5 } },
      legend: { live: true },
      scales: { x: { time: false }, y: yRange ? { range: () => yRange } : { auto: true } },
      axes: [
        { values: (u, splits) => splits.map((v) => (Number.isInteger(v) ? String(v) : "")), size: 28 },
        { values: (u, splits) => splits.map(axisLabel), size: 46 },
      ],
      series: [
        { label: xLabel, value: (u, v) => (v === null || v === undefined ? "–" : String(v)) },
        ...lines.map((l) => ({
          label: l.label,
          stroke: l.color,
          width: l.width || 1.5,
          dash: l.dash,
          spanGaps: false,
          points: { show: false },
          value: (u, v) => (v === null || v === undefined ? "–" : axisLabel(v)),
        })),
      ],
      hooks: {
        setScale: [(u, scaleKey) => {
          if (scaleKey !== "x") return;
          for (const c of charts) placeCursor(c);
          if (zooming) return;
          zooming = true;
          const { min, max } = u.scales.x;
          for (const c of charts) if (c.u !== u) c.u.setScale("x", { min, max });
          zooming = false;
        }],
      },
    };
    const u = new uPlot(opts, [[], ...lines.map(() => [])], el);
    const line = document.createElement("div");
    line.className = "chart-cursor";
    u.over.append(line);
    // a click (not the end of a drag) picks the step under the pointer
    let downX = null;
    u.over.addEventListener("mousedown", (e) => { downX = e.clientX; });
    u.over.addEventListener("mouseup", (e) => {
      if (downX !== null && Math.abs(e.clientX - downX) < 3 && u.cursor.left >= 0) {
        onPick(Math.round(u.posToVal(u.cursor.left, "x")));
      }
      downX = null;
    });
    const c = { u, el, line, n: -1, width };
    charts.push(c);
    return c;
  }

  // New data for chart ``c``: ``x`` (steps) and one array per line (null = gap). A zoomed
  // group keeps its range while the data grows.
  function setData(c, x, ys) {
    const zoomed = c.n > 0 && (c.u.scales.x.min > x[0] || c.u.scales.x.max < c.n - 1);
    c.n = x.length;
    c.u.setData([x, ...ys], !zoomed);
    placeCursor(c);
  }

  function setCursor(x) {
    cursorX = x;
    for (const c of charts) placeCursor(c);
  }

  function resize() {
    for (const c of charts) { c.u.setSize({ width: c.width(), height: c.u.height }); placeCursor(c); }
  }

  return { add, setData, setCursor, resize, charts };
}
