"""Running a sweep on Ray: maps first, then every trial as a Ray task; results as they come.

``run_sweep(spec, SWEEP_DIR)`` runs a spec's trials; ``run_trials(tasks)`` runs any list of
:class:`~vizloc.sweep.trial.TrialTask` (the benches' and the dashboard's trials). Both start
Ray on this machine (one worker per core, or ``max_parallel``) or join a cluster (``address``: ``auto``, ``ray://HOST:PORT``, or a GCS
address). Each trial is a task declaring one CPU; at most ``max_parallel`` are in flight. A
cluster's nodes need vizloc installed and the same paths: the sweep folder and the spec's inputs
on shared storage (NFS or the like), since a trial writes its run folder where the driver reads
it. Without Ray the sweep says how to install it.

Every finished trial is appended to ``SWEEP_DIR/results.jsonl`` at once (a killed sweep keeps
what finished); a restart skips the trials recorded ``ok`` there and redoes the rest — a trial
whose folder finished but was not recorded is read back, an interrupted one resumes from its
checkpoint. At the end (and as trials finish) ``results.csv`` has one row per trial: ``case``,
``seed``, one column per parameter, ``status``, ``run_dir``, every metric, ``wall_s``,
``error``; ``summary.md`` (also printed) gives each parameter set's mean and worst of the goal's
metric over seeds and cases and how many trials meet the goal.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import socket
import sys
import time
from collections.abc import Callable, Generator, Iterable, Sequence
from pathlib import Path
from typing import Any

from vizloc.errors import VizlocError
from vizloc.run.metrics import write_text_atomic
from vizloc.sweep.spec import SweepSpec, Trial
from vizloc.sweep.trial import TRIALS_DIR, TrialTask, run_trial, with_map

RESULTS_LOG = "results.jsonl"


def _ray() -> Any:
    try:
        import ray  # the optional `scale` extra
    except ImportError:
        raise VizlocError(
            "sweeps run on Ray, which is not installed: pip install 'vizloc[scale]'"
        ) from None
    return ray


def _reachable(address: str, timeout_s: float = 3.0) -> None:
    """A ``HOST:PORT`` (or ``ray://HOST:PORT``) address that takes no TCP connection is a
    VizlocError at once (Ray itself would retry for a minute)."""
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        return  # "auto" and the like: Ray finds the cluster itself
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise VizlocError(f"--address {address}: no Ray cluster answers there ({exc})") from None


def start_ray(address: str | None, max_parallel: int | None) -> Any:
    """Ray, started here or joined at ``address``; an unreachable address is a VizlocError."""
    ray = _ray()
    if ray.is_initialized():
        return ray
    if address is not None:
        _reachable(address)
    try:
        if address is None:
            cpus = max_parallel or os.cpu_count() or 1
            ray.init(
                address="local",  # a new instance, never another process's cluster here
                num_cpus=cpus,
                include_dashboard=False,
                log_to_driver=False,
                object_store_memory=200 * 1024 * 1024,
                configure_logging=False,
            )
        else:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = "a local Ray" if address is None else f"--address {address}"
        raise VizlocError(f"{where}: cannot start or reach Ray ({exc})") from None
    return ray


def recorded(sweep_dir: Path) -> dict[str, dict[str, Any]]:
    """The trials a sweep folder recorded, by id (the last record of each)."""
    out: dict[str, dict[str, Any]] = {}
    path = sweep_dir / RESULTS_LOG
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                row = json.loads(line)
            except ValueError:  # a line torn by a kill
                continue
            if isinstance(row, dict) and "id" in row:
                out[row["id"]] = row
    return out


def _record(sweep_dir: Path, result: dict[str, Any]) -> None:
    with open(sweep_dir / RESULTS_LOG, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(result, default=str) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _scalar_metrics(metrics: dict[str, Any] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in (metrics or {}).items():
        if value is None or isinstance(value, bool | int | float | str):
            out[key] = value
        elif isinstance(value, dict):
            out.update(
                {f"{key}.{k}": v for k, v in value.items() if isinstance(v, int | float | str)}
            )
    return out


def write_results(
    spec: SweepSpec, sweep_dir: Path, results: dict[str, dict[str, Any]]
) -> list[dict[str, Any]]:
    """``results.csv`` of the trials recorded so far (in the spec's order); its rows."""
    rows = []
    for t in spec.trials():
        r = results.get(t.id)
        if r is None:
            continue
        row: dict[str, Any] = {"case": t.case.name, "seed": t.seed}
        row.update({k: t.params.get(k) for k in spec.keys})
        row.update({"status": r["status"], "run_dir": f"{TRIALS_DIR}/{t.id}"})
        row.update(_scalar_metrics(r.get("metrics")))
        row.update({"wall_s": round(float(r.get("wall_s") or 0.0), 3), "error": r.get("error")})
        rows.append(row)
    columns: list[str] = []
    for row in rows:
        columns += [c for c in row if c not in columns]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(sweep_dir / "results.csv", buf.getvalue())
    return rows


def summary(spec: SweepSpec, results: dict[str, dict[str, Any]]) -> str:
    """A Markdown table: per parameter set, the goal metric's mean and worst over seeds and
    cases, how many trials meet the goal, and how many failed."""
    goal = spec.goal
    head = ["parameters", "trials", "failed"]
    if goal:
        head += [f"{goal.metric} mean", "worst", "meet the goal"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, ps in enumerate(spec.param_sets):
        mine = [results[t.id] for t in spec.trials() if t.params_index == i and t.id in results]
        name = ", ".join(f"{k} = {v}" for k, v in ps.items()) or "(defaults)"
        cells = [name, str(len(mine)), str(sum(r["status"] != "ok" for r in mine))]
        if goal:
            vals = [(r.get("metrics") or {}).get(goal.metric) for r in mine if r["status"] == "ok"]
            nums = [
                float(v) for v in vals if isinstance(v, int | float) and math.isfinite(float(v))
            ]
            worst = (min(nums) if goal.at_least is not None else max(nums)) if nums else None
            cells += [
                f"{sum(nums) / len(nums):.4g}" if nums else "–",
                "–" if worst is None else f"{worst:.4g}",
                f"{sum(goal.met(v) for v in vals)} of {len(mine)}",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _bar(done: int, total: int, failed: int, began: float) -> str:
    width = 30
    fill = int(width * done / max(total, 1))
    rate = done / max(time.monotonic() - began, 1e-9)
    eta = (total - done) / rate if rate > 0 and done else float("nan")
    eta_text = "–" if math.isnan(eta) else f"{eta:.0f} s"
    return f"\rsweep [{'#' * fill}{'-' * (width - fill)}] {done}/{total} trials, {failed} failed, eta {eta_text}"


TICK_S = 0.5  # trial_events yields a tick at least this often while trials compute
CANCEL_WAIT_S = 20.0  # how long a closed trial_events waits for its cancelled workers


def trial_events(
    tasks: Iterable[TrialTask], address: str | None = None, max_parallel: int | None = None
) -> Generator[tuple[str, Any], None, None]:
    """Run ``tasks`` as Ray tasks of one CPU each, at most ``max_parallel`` (default: the
    cluster's CPUs) in flight, and say what happens: ``("submitted", task id)`` as a task is
    handed to Ray, ``("finished", result)`` as one ends (:func:`vizloc.sweep.trial.run_trial`'s
    result, in the order they end) and ``("tick", None)`` at least every :data:`TICK_S` while
    they compute. ``tasks`` is taken lazily, one as a slot frees (a generator may stop giving
    tasks, e.g. at a time budget). Closing the generator cancels the tasks in flight (their
    workers are killed, and waited for up to :data:`CANCEL_WAIT_S`; an unfinished run folder
    stays partial). A visual task names its map
    folder (:func:`vizloc.sweep.trial.with_map` builds it once, before)."""
    ray = start_ray(address, max_parallel)
    remote = ray.remote(num_cpus=1)(run_trial)
    limit = max_parallel or max(1, int(ray.cluster_resources().get("CPU", 1)))
    source = iter(tasks)
    pending: dict[Any, str] = {}
    more = True
    try:
        while more or pending:
            while more and len(pending) < limit:
                task = next(source, None)
                if task is None:
                    more = False
                    break
                pending[remote.remote(task)] = task.id
                yield "submitted", task.id
            if not pending:
                break
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=TICK_S)
            if not ready:
                yield "tick", None
            for ref in ready:
                pending.pop(ref)
                yield "finished", ray.get(ref)
    finally:
        for ref in pending:  # closed early: stop what computes
            ray.cancel(ref, force=True)
        if pending:  # and wait until their workers are gone (a folder is theirs till then)
            ray.wait(list(pending), num_returns=len(pending), timeout=CANCEL_WAIT_S)


def run_trials(
    tasks: Iterable[TrialTask],
    address: str | None = None,
    max_parallel: int | None = None,
    on_result: Callable[[dict[str, Any]], None] | None = None,
    on_submit: Callable[[str], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> list[dict[str, Any]]:
    """:func:`trial_events` with callbacks: ``on_submit(task id)``, ``on_result(result)``;
    when ``stop()`` turns true the tasks in flight are cancelled. The results in the order
    the tasks were taken."""
    taken: list[str] = []
    results: dict[str, dict[str, Any]] = {}
    events = trial_events(tasks, address, max_parallel)
    try:
        for kind, value in events:
            if kind == "submitted":
                taken.append(value)
                if on_submit is not None:
                    on_submit(value)
            elif kind == "finished":
                results[value["id"]] = value
                if on_result is not None:
                    on_result(value)
            if stop is not None and stop():
                break
    finally:
        events.close()
    return [results[i] for i in taken if i in results]


def sweep_tasks(spec: SweepSpec, sweep_dir: Path, trials: Sequence[Trial]) -> list[TrialTask]:
    """The tasks of ``trials`` (their maps built, once each): run folders under ``trials/``."""
    cases = {t.case.name: with_map(t.case, sweep_dir) for t in trials}
    return [
        TrialTask(
            t.id,
            cases[t.case.name],
            spec.base,
            t.params,
            t.seed,
            str(sweep_dir / TRIALS_DIR / t.id),
        )
        for t in trials
    ]


def run_sweep(
    spec: SweepSpec,
    sweep_dir: str | Path,
    address: str | None = None,
    max_parallel: int | None = None,
    progress: bool = True,
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every trial of ``spec`` not yet recorded in ``sweep_dir`` (see the module docstring);
    the rows of ``results.csv``."""
    out = Path(sweep_dir)
    out.mkdir(parents=True, exist_ok=True)
    start_ray(address, max_parallel)  # an unreachable cluster fails before any map is built
    trials = spec.trials()
    results = {k: v for k, v in recorded(out).items() if v.get("status") == "ok"}
    todo = [t for t in trials if t.id not in results]
    tasks = sweep_tasks(spec, out, todo)
    began, done, failed = time.monotonic(), len(trials) - len(todo), 0

    def finished(result: dict[str, Any]) -> None:
        nonlocal done, failed
        _record(out, result)
        results[result["id"]] = result
        done += 1
        failed += result["status"] != "ok"
        if on_result is not None:
            on_result(result)
        if progress:
            print(_bar(done, len(trials), failed, began), end="", file=sys.stderr, flush=True)
        write_results(spec, out, results)

    run_trials(tasks, address, max_parallel, finished)
    if progress:
        print(file=sys.stderr)
    rows = write_results(spec, out, results)
    write_text_atomic(out / "summary.md", summary(spec, results))
    return rows
