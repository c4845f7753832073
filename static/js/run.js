// The run page: asks the server what kind of run ?run=… is and which panels it has, shows
// those panels and starts that kind's player (KIND_player.js, which exports start(run, config)).
import { api } from "./api.js";
import { wireForks } from "./fork.js";

const runId = new URLSearchParams(location.search).get("run");

async function main() {
  const title = document.querySelector("#run-title");
  if (!runId) { title.textContent = "no run given (?run=…)"; return; }
  title.textContent = runId;
  const [run, panels, config] = await Promise.all([
    api(`/api/runs/${runId}`), api(`/api/runs/${runId}/panels`), api("/api/config"),
  ]);
  document.body.dataset.kind = panels.kind;
  for (const node of document.querySelectorAll("[data-kind]")) node.hidden = node.dataset.kind !== panels.kind;
  for (const node of document.querySelectorAll("[data-panel]")) {
    if (!panels.panels.includes(node.dataset.panel)) node.hidden = true;
  }
  wireForks(run);
  const player = await import(`./${panels.kind}_player.js`);
  await player.start(run, config);
}

main();
