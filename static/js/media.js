// The run player's "clip" and "bundle" buttons (run.html, #media-export): a video clip of a
// step range rendered by the server (GET /api/runs/{id}/clip.mp4, streamed as it is encoded,
// with its progress polled from …/clip/progress and a cancel button), and the offline bundle
// (POST …/bundle starts it, …/bundle/progress is polled and shown, …/bundle/cancel stops it;
// once done, GET …/bundle.zip downloads the kept zip). Self-contained: it reads the shown step
// from body[data-step], which every kind's player sets, and touches nothing else of the page.
import { api, el } from "./api.js";

const runId = new URLSearchParams(location.search).get("run");
const box = document.querySelector("#media-export");
if (runId && box) mount(box);

function mount(box) {
  const from = el("input", { type: "number", min: "0", id: "clip-from", "aria-label": "clip from step" });
  const to = el("input", { type: "number", min: "0", id: "clip-to", "aria-label": "clip to step" });
  const fps = el("input", { type: "number", min: "1", max: "60", value: "8", id: "clip-fps", "aria-label": "clip frames per second" });
  const layout = el("select", { id: "clip-layout", "aria-label": "clip layout" },
    el("option", { value: "present" }, "present"), el("option", { value: "panels" }, "panels"));
  const render = el("button", { id: "clip-render", class: "primary" }, "render");
  const cancel = el("button", { id: "clip-cancel", disabled: "" }, "cancel");
  const status = el("span", { id: "clip-status", class: "sub" });
  const form = el("span", { id: "clip-form", class: "clip-form" },
    "steps ", from, " – ", to, " at ", fps, " fps ", layout, " ", render, " ", cancel, " ", status);
  form.hidden = true;
  const open = el("button", { id: "clip-open", title: "an MP4 video of a range of steps, rendered by the server" }, "clip");
  const bundle = el("button", { id: "bundle-make", title: "a zip that plays this run offline: player page, clip, 3-D recording, manifest" }, "bundle");
  const bundleCancel = el("button", { id: "bundle-cancel", hidden: "" }, "cancel bundle");
  const bundleStatus = el("span", { id: "bundle-status", class: "sub" });
  box.append(open, " ", bundle, " ", bundleCancel, " ", bundleStatus, " ", form);

  const STAGES = { starting: "starting", clip: "clipping", recording: "recording the 3-D scene", exports: "adding the exports" };
  function download() {
    const a = el("a", { href: `/api/runs/${runId}/bundle.zip`, download: `${runId}-bundle.zip`, id: "bundle-save" }, "save the bundle");
    bundleStatus.replaceChildren(a);
    a.click();
  }
  bundleCancel.addEventListener("click", async () => {
    try { await api(`/api/runs/${runId}/bundle/cancel`, { method: "POST" }); } catch { /* it ended */ }
  });
  bundle.addEventListener("click", async () => {
    bundle.disabled = true;
    try {
      let p = await api(`/api/runs/${runId}/bundle`, { method: "POST" });
      bundleCancel.hidden = false;
      while (p.status === "running") {
        const part = STAGES[p.stage] || p.stage;
        bundleStatus.textContent = p.stage === "clip"
          ? `bundle: ${part} ${p.frames_done} / ${p.frames} steps (${Math.floor(100 * p.fraction)} %)`
          : `bundle: ${part}…`;
        await new Promise((r) => setTimeout(r, 500));
        p = await api(`/api/runs/${runId}/bundle/progress`);
      }
      if (p.status !== "done") throw new Error(`the bundle was ${p.status}${p.error ? `: ${p.error}` : ""}`);
      download();
    } catch (err) {
      bundleStatus.textContent = String(err.message || err);
    } finally {
      bundle.disabled = false;
      bundleCancel.hidden = true;
    }
  });

  open.addEventListener("click", async () => {
    form.hidden = !form.hidden;
    if (form.hidden) return;
    const run = await api(`/api/runs/${runId}`);
    const last = Math.max(0, run.steps - 1);
    const k = Math.min(last, Number(document.body.dataset.step || 0));
    from.value = String(k);
    to.value = String(Math.min(last, k + 199));
    from.max = to.max = String(last);
  });

  let job = null, abort = null;
  cancel.addEventListener("click", async () => {
    if (!job) return;
    try { await api(`/api/runs/${runId}/clip/cancel?job=${job}`, { method: "POST" }); } catch { /* it ended */ }
    if (abort) abort.abort();
  });

  render.addEventListener("click", async () => {
    job = `c${Date.now().toString(36)}${Math.random().toString(36).slice(2, 8)}`;
    abort = new AbortController();
    const q = new URLSearchParams({ from: from.value, to: to.value, fps: fps.value, layout: layout.value, job });
    render.disabled = true; cancel.disabled = false;
    status.textContent = "starting…";
    const poll = setInterval(async () => {
      try {
        const p = await api(`/api/runs/${runId}/clip/progress?job=${job}`);
        if (p.status === "running") status.textContent = `rendering ${p.frames_done} / ${p.frames} frames`;
      } catch { /* not started yet */ }
    }, 500);
    try {
      const res = await fetch(`/api/runs/${runId}/clip.mp4?${q}`, { signal: abort.signal });
      if (!res.ok) {
        const body = await res.json().catch(() => ({ detail: res.statusText }));
        throw new Error(`${res.status}: ${body.detail}`);
      }
      const parts = [];
      const reader = res.body.getReader();
      for (;;) {
        const { done, value } = await reader.read();
        if (done) break;
        parts.push(value);
      }
      const p = await api(`/api/runs/${runId}/clip/progress?job=${job}`);
      if (p.status !== "done") throw new Error(`the clip ${p.status}${p.error ? `: ${p.error}` : ""}`);
      const url = URL.createObjectURL(new Blob(parts, { type: "video/mp4" }));
      const name = `${runId}-${p.from}-${p.to}-${p.layout}.mp4`;
      const save = el("a", { href: url, download: name, id: "clip-save" }, `save ${name}`);
      status.replaceChildren(`${p.frames} frames in ${p.seconds.toFixed(1)} s · `, save);
      save.click();
    } catch (err) {
      status.textContent = abort.signal.aborted ? "cancelled" : String(err.message || err);
    } finally {
      clearInterval(poll);
      render.disabled = false; cancel.disabled = true;
      job = null;
    }
  });
}
