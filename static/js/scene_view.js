// The 3-D view of one page: its own viser client, bound to a view of its own on the server
// (POST /api/views), so what this tab shows and where its camera looks never changes another
// tab's. attach() wraps an <iframe> in a toolbar (camera mode, viser's panel) and a legend
// beside it, and returns the view:
//   view.show(step)           the run's step (PUT /api/views/{id}/run); the latest call wins
//   view.compare(runs, input) several runs at one input (PUT /api/views/{id}/compare)
//   view.setCamera(mode)      "follow" | "north" | "route" | "free"
//   view.setPanels(on)        show or minimise viser's own panel
//   view.setLegend(entries)   [{name, color, ramp?, note?}]: a page's own legend (compare)
//   view.id, view.detach()
// A view the server evicted (404) is made again and the iframe reloaded. body[data-scene-step]
// (and [data-scene-input]) tell tests which step the view has drawn.
import { api, el } from "./api.js";

const MODES = [["follow", "follow (behind)"], ["north", "follow (north up)"], ["route", "whole route"], ["free", "free"]];

export async function attach(frame, { runId = null, camera = "follow", legend = true } = {}) {
  const state = { id: null, camera, panels: false, wanted: null, busy: false, ownLegend: false, legendTimer: null };
  const select = el("select", { class: "scene-camera", "aria-label": "camera" },
    ...MODES.map(([v, label]) => el("option", { value: v }, label)));
  select.value = camera;
  const panels = el("input", { type: "checkbox", class: "scene-panels" });
  const bar = el("div", { class: "scene-bar" }, el("label", {}, "camera ", select),
    el("label", {}, panels, " viser panels"));
  const list = el("ul", { class: "scene-legend", "aria-label": "3-D legend" });
  const box = el("div", { class: "scene-view" });
  frame.replaceWith(box);
  box.append(bar, el("div", { class: "scene-row" }, frame, legend ? list : ""));

  async function create() {
    const v = await api("/api/views", { method: "POST", json: { camera: state.camera, panels: state.panels } });
    state.id = v.id;
    frame.dataset.view = v.id;
    frame.src = v.viewer;
    return v;
  }

  // PUT to the view; a view evicted meanwhile is made again (its iframe reloads) and asked again.
  async function put(part, json) {
    try {
      return await api(`/api/views/${state.id}/${part}`, { method: "PUT", json });
    } catch (e) {
      if (!String(e.message).startsWith("404: view")) throw e;
      await create();
      return api(`/api/views/${state.id}/${part}`, { method: "PUT", json });
    }
  }

  function drawLegend(entries) {
    list.replaceChildren(...entries.map((e) => {
      const swatch = el("i", { class: "swatch", style: e.ramp ? `background: linear-gradient(90deg, ${e.color}, ${e.ramp})` : `background: ${e.color}` });
      return el("li", {}, swatch, el("span", {}, e.name), e.note ? el("small", {}, e.note) : "");
    }));
  }

  // The legend of the view's layers; none until its client connected and drew: ask again.
  function legendOf(v) {
    if (state.ownLegend) return;
    drawLegend(v.legend);
    if (!v.legend.length && !state.legendTimer) {
      state.legendTimer = setTimeout(async () => {
        state.legendTimer = null;
        try { legendOf(await api(`/api/views/${state.id}`)); } catch (e) { console.warn("3-D view", e); }
      }, 1000);
    }
  }

  // One request in flight; a newer wish while it runs is sent right after (the latest wins).
  async function send(part, json, mark) {
    state.wanted = { part, json, mark };
    if (state.busy) return;
    state.busy = true;
    try {
      while (state.wanted) {
        const w = state.wanted;
        state.wanted = null;
        const v = await put(w.part, w.json);
        legendOf(v);
        for (const [k, val] of Object.entries(w.mark)) document.body.dataset[k] = String(val);
      }
    } catch (e) {
      console.warn("3-D view", e);
    } finally {
      state.busy = false;
    }
  }

  select.addEventListener("change", () => view.setCamera(select.value));
  panels.addEventListener("change", () => view.setPanels(panels.checked));
  window.addEventListener("pagehide", () => {
    if (state.id) fetch(`/api/views/${state.id}`, { method: "DELETE", keepalive: true });
  });

  const view = {
    get id() { return state.id; },
    show(step) { return send("run", { run_id: runId, step }, { sceneStep: step }); },
    compare(runs, input) { return send("compare", { runs, input }, { sceneInput: input }); },
    async setCamera(mode) {
      state.camera = mode;
      select.value = mode;
      await put("camera", { mode });
      document.body.dataset.sceneCamera = mode;
    },
    async setPanels(on) {
      state.panels = on;
      panels.checked = on;
      await put("panels", { shown: on });
      document.body.dataset.scenePanels = String(on);
    },
    setLegend(entries) { state.ownLegend = true; drawLegend(entries); },
    detach() { if (state.id) api(`/api/views/${state.id}`, { method: "DELETE" }).catch(() => {}); },
  };
  await create();
  document.body.dataset.sceneCamera = camera;
  document.body.dataset.scenePanels = "false";
  return view;
}
