// The run page: asks the server what kind of run ?run=… is and which panels it has, shows
// those panels and starts that kind's player (KIND_player.js, which exports start(run, config)).
// A run the server does not have, or a page without ?run=, says so and shows no player.
import { api, el } from "./api.js";
import { wireForks } from "./fork.js";
import { message } from "./timeline.js";

const runId = new URLSearchParams(location.search).get("run");

// No player: the message, a link back to the library, no controls.
function noPlayer(text) {
  document.querySelector("#timeline").hidden = true;
  message(text);
  document.querySelector("#run-message").append(" ", el("a", { href: "./" }, "The library lists the runs."));
  document.body.dataset.player = "none";
}

async function main() {
  const title = document.querySelector("#run-title");
  if (!runId) { title.textContent = "no run given"; noPlayer("This page shows one run: run.html?run=<run id>."); return; }
  title.textContent = runId;
  let run, panels, config;
  try {
    [run, panels, config] = await Promise.all([
      api(`/api/runs/${encodeURIComponent(runId)}`), api(`/api/runs/${encodeURIComponent(runId)}/panels`), api("/api/config"),
    ]);
  } catch (e) {
    const gone = e.message.startsWith("404");
    noPlayer(gone ? `There is no run "${runId}" on this server.` : `The run "${runId}" cannot be shown: ${e.message}.`);
    return;
  }
  title.textContent = run.name || runId;
  document.title = `vizloc — ${run.name || runId}`;
  document.body.dataset.kind = panels.kind;
  for (const node of document.querySelectorAll("[data-kind]")) node.hidden = node.dataset.kind !== panels.kind;
  for (const node of document.querySelectorAll("[data-panel]")) {
    if (!panels.panels.includes(node.dataset.panel)) node.hidden = true;
  }
  wireForks(run);
  const player = await import(`./${panels.kind}_player.js`);
  await player.start(run, config);
  // the page's buttons start disabled, so none can be clicked before its handler is wired;
  // these three work from now on, the job controls follow the run's status (setStatus)
  for (const id of ["#play", "#present", "#fork-here"]) document.querySelector(id).disabled = false;
  document.body.dataset.player = panels.kind;
}

main().catch((e) => message(`The player stopped: ${e.message}`));
