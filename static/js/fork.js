// The run page's fork parts, the same for every kind: "fork here" (a dialog with the run's
// parameters prefilled; the ones a fork cannot change are shown, not editable) and the fork
// tree (the parent and the step it forked at, the run's own forks). A fork opens the compare
// view of the parent and the fork at the step it forked at.
import { api, el } from "./api.js";

const $ = (sel) => document.querySelector(sel);
const runId = new URLSearchParams(location.search).get("run");

function cursorStep() {
  const step = new URLSearchParams(location.search).get("step") || "";
  return /^\d+$/.test(step) ? Number(step) : 0;
}

function isFixed(key, fixed) { return fixed.some((f) => key === f || key.startsWith(`${f}.`)); }

function parse(text, like) {
  if (typeof like === "boolean") return text === "true";
  if (typeof like === "number") return Number(text);
  return text;
}

async function openDialog() {
  const dialog = $("#fork-dialog");
  const { config, fixed } = await api(`/api/runs/${runId}/config`);
  const k = cursorStep();
  $("#fork-step").value = String(k);
  const rows = Object.entries(config).map(([key, value]) => {
    const input = el("input", { name: key, value: String(value), "data-original": String(value) });
    if (isFixed(key, fixed)) { input.disabled = true; input.title = "a fork keeps the parent's"; }
    return el("label", {}, el("span", {}, key), input);
  });
  $("#fork-params").replaceChildren(...rows);
  $("#fork-msg").textContent = "";
  dialog.showModal();
  dialog.dataset.config = JSON.stringify(config);
}

async function submit(e) {
  e.preventDefault();
  const dialog = $("#fork-dialog");
  const config = JSON.parse(dialog.dataset.config);
  const params = {};
  for (const input of $("#fork-params").querySelectorAll("input:not([disabled])")) {
    if (input.value !== input.dataset.original) params[input.name] = parse(input.value, config[input.name]);
  }
  const step = Number($("#fork-step").value);
  const name = $("#fork-name").value.trim() || null;
  try {
    const fork = await api(`/api/runs/${runId}/fork`, { method: "POST", json: { step, params, name } });
    location.href = `compare.html?runs=${encodeURIComponent(runId)},${encodeURIComponent(fork.id)}&step=${step}`;
  } catch (err) { $("#fork-msg").textContent = err.message; }
}

async function showTree(run) {
  const runs = await api("/api/runs");
  const parts = [];
  if (run.parent_id) {
    parts.push("forked from ", el("a", { href: `run.html?run=${encodeURIComponent(run.parent_id)}&step=${run.fork_step}` }, run.parent_id),
      ` at step ${run.fork_step} · `,
      el("a", { href: `compare.html?runs=${encodeURIComponent(run.parent_id)},${encodeURIComponent(run.id)}&step=${run.fork_step}` }, "compare"));
  }
  const children = runs.filter((r) => r.parent_id === run.id);
  if (children.length) {
    if (parts.length) parts.push(" · ");
    parts.push("forks: ");
    children.forEach((c, i) => {
      if (i) parts.push(", ");
      parts.push(el("a", { href: `run.html?run=${encodeURIComponent(c.id)}&step=${c.fork_step}` }, c.name || c.id), ` (step ${c.fork_step})`);
    });
    const all = [run.id, ...children.map((c) => c.id)].slice(0, 8).map(encodeURIComponent).join(",");
    parts.push(" · ", el("a", { href: `compare.html?runs=${all}` }, "compare all"));
  }
  $("#fork-tree").replaceChildren(...parts);
}

export function wireForks(run) {
  $("#fork-here").addEventListener("click", () => openDialog().catch((e) => alert(e.message)));
  $("#fork-form").addEventListener("submit", submit);
  $("#fork-cancel").addEventListener("click", () => $("#fork-dialog").close());
  showTree(run).catch(() => {});
}
