// The 3-D view of a run player, in one place: viser's client embedded in an iframe (the app
// proxies it at /viser/, same origin and token) and the presenter told which step to show
// (PUT /api/scene; one request in flight, the latest step wins). A per-viewer scene module
// replaces this file's two functions.
import { api } from "./api.js";

// Embed the 3-D view in ``frame`` (a selector) when the server runs viser; a scene handle.
export function embedScene(frame, runId, config) {
  const on = Boolean(config.viser_port);
  if (on) document.querySelector(frame).src = "/viser/";
  let busy = false, wanted = null;
  // Show step k of the run in the 3-D view (body[data-scene-step] says which it shows).
  async function show(k) {
    wanted = k;
    if (busy || !on) return;
    busy = true;
    try {
      while (wanted !== null) {
        const step = wanted;
        wanted = null;
        await api("/api/scene", { method: "PUT", json: { run_id: runId, step } });
        document.body.dataset.sceneStep = String(step);
      }
    } catch (e) {
      console.warn("scene", e);
    } finally {
      busy = false;
    }
  }
  return { on, show };
}
