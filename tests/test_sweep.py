"""Sweeps on Ray: a spec is checked before anything runs; every trial is an ordinary run folder
(byte-identical to ``vizloc localize`` of the same configuration and seed); a killed sweep
restarted finishes every trial exactly once; a two-node Ray cluster on loopback runs one."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import ray

from vizloc.errors import ConfigError, InputError
from vizloc.slam.room import box_room, loop_poses, simulate, write_carmen
from vizloc.sweep.engine import RESULTS_LOG, run_sweep
from vizloc.sweep.spec import load_spec
from vizloc.sweep.trial import map_folder


@pytest.fixture()
def no_ray() -> Iterator[None]:
    yield
    if ray.is_initialized():
        ray.shutdown()


def _spec(tmp: Path, ref: Path, query: Path, grid: str, seeds: str = "[0, 1]") -> Path:
    spec = tmp / "sweep.toml"
    spec.write_text(
        f'seeds = {seeds}\n\n[[case]]\nname = "route"\nmap_source = "{ref}"\n'
        "map = { spacing_m = 2.0, keyframe_spacing_m = 2.0 }\n"
        f'query = "{query}"\ntruth = "index"\ntolerance = 2\n\n'
        '[base]\n"filter.n_particles" = 300\n\n'
        f'[grid]\n{grid}\n\n[goal]\nmetric = "fraction_within_tolerance"\nat_least = 0.8\n'
    )
    return spec


def test_a_bad_spec_is_an_error_naming_it_before_anything_runs(
    route_folders, tmp_path: Path
) -> None:
    ref, query = route_folders
    out = tmp_path / "out"
    cases = [
        ('"filter.likelihod_lambda" = [0.3]', "filter.likelihod_lambda"),
        ('"filter.likelihood_lambda" = []', "grid.filter.likelihood_lambda"),
        ('scorer = ["no-such-scorer"]', "scorer"),
        ('"filter.likelihood_lambda" = ["x"]', "filter.likelihood_lambda"),
    ]
    for grid, field in cases:
        with pytest.raises(ConfigError) as err:
            load_spec(_spec(tmp_path, ref, query, grid))
        assert err.value.field == field, grid
    bad = tmp_path / "bad.toml"
    for text, field in [
        ("seedz = [0]\n[[case]]\nname='a'\nlog='x'", "seedz"),
        (f"[[case]]\nname = 'a'\nmap_source = '{ref}'\nquery = '{tmp_path}/nope'", "case[0].query"),
        (
            f"[[case]]\nname = 'a'\nmap_source = '{ref}'\nquery = '{query}'\ncolour = 1",
            "case[0].colour",
        ),
        (
            f"[[case]]\nname = 'a'\nmap_source = '{ref}'\nquery = '{query}'\n[goal]\nmetric = 'x'",
            "goal",
        ),
        ("seeds = [-1]\n[[case]]\nname='a'\nlog='x'", "seeds"),
        (f"[[case]]\nname = 'a'\nmap_source = '{ref}'\nquery = '{query}'\n[grid]", "grid"),
        (
            f"[[case]]\nname = 'a'\nmap_source = '{ref}'\nquery = '{query}'\n"
            "[goal]\nmetric = 'x'\nat_least = 'high'",
            "goal.at_least",
        ),
    ]:
        bad.write_text(text)
        with pytest.raises(ConfigError) as err:
            load_spec(bad)
        assert err.value.field == field, text
    bad.write_text("seeds = [0")
    with pytest.raises(InputError):
        load_spec(bad)
    assert not out.exists()


def test_a_sweep_runs_every_trial_as_an_ordinary_run(route_folders, tmp_path: Path, no_ray) -> None:
    ref, query = route_folders
    spec = load_spec(_spec(tmp_path, ref, query, '"filter.likelihood_lambda" = [0.3, 0.6]'))
    out = tmp_path / "sweep"
    rows = run_sweep(spec, out, max_parallel=2, progress=False)
    assert [(r["case"], r["filter.likelihood_lambda"], r["seed"]) for r in rows] == [
        ("route", 0.3, 0), ("route", 0.3, 1), ("route", 0.6, 0), ("route", 0.6, 1),
    ]  # fmt: skip
    assert all(r["status"] == "ok" and r["frames"] == 120 for r in rows)
    with open(out / "results.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 4 and {"case", "seed", "status", "run_dir", "wall_s", "error"} <= set(
        table[0]
    )
    assert "fraction_within_tolerance" in table[0]
    summary = (out / "summary.md").read_text()
    assert "filter.likelihood_lambda = 0.3" in summary and "of 2" in summary
    # the same trial made by `vizloc localize` is the same run, byte for byte
    config = tmp_path / "lambda.toml"
    config.write_text("[localize.filter]\nn_particles = 300\nlikelihood_lambda = 0.6\n")
    ref_run = tmp_path / "localize"
    cli = [sys.executable, "-m", "vizloc.cli.main", "localize", "--map",
           str(map_folder(spec.cases[0], out)), str(query), "--truth", "index", "--tolerance", "2",
           "--config", str(config), "--seed", "1", "-o", str(ref_run)]  # fmt: skip
    done = subprocess.run(cli, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    trial = out / rows[3]["run_dir"]
    for name in ("trajectory.tum", "trajectory.csv", "store/steps.dat"):
        assert (trial / name).read_bytes() == (ref_run / name).read_bytes(), name
    assert len(list((out / "maps").iterdir())) == 1  # the map was built once


def test_a_failing_trial_is_recorded_with_its_error_and_the_sweep_goes_on(
    route_folders, tmp_path: Path, no_ray
) -> None:
    ref, query = route_folders
    empty = tmp_path / "no-frames"
    empty.mkdir()  # exists (the spec is fine) but holds no frame: the trial itself fails
    spec = tmp_path / "two.toml"
    spec.write_text(
        f'[[case]]\nname = "broken"\nmap_source = "{ref}"\nmap = {{ spacing_m = 2.0 }}\n'
        f'query = "{empty}"\ntruth = "index"\n\n'
        f'[[case]]\nname = "route"\nmap_source = "{ref}"\nmap = {{ spacing_m = 2.0 }}\n'
        f'query = "{query}"\ntruth = "index"\ntolerance = 2\n'
        '[base]\n"filter.n_particles" = 200\n'
    )
    rows = run_sweep(load_spec(spec), tmp_path / "out", max_parallel=1, progress=False)
    assert [(r["case"], r["status"]) for r in rows] == [("broken", "failed"), ("route", "ok")]
    assert rows[0]["error"] and "no-frames" in rows[0]["error"]
    assert rows[1]["frames"] == 120 and rows[1]["error"] is None
    with open(tmp_path / "out" / "results.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [r["status"] for r in table] == ["failed", "ok"] and table[0]["error"]
    assert not (tmp_path / "out" / "trials" / "broken-p000-s0").exists()  # nothing half-made
    assert "| (defaults) | 2 | 1 |" in (tmp_path / "out" / "summary.md").read_text()


def test_a_killed_sweep_restarted_finishes_every_trial_exactly_once(
    route_folders, tmp_path: Path
) -> None:
    ref, query = route_folders
    spec = _spec(tmp_path, ref, query, '"filter.likelihood_lambda" = [0.2, 0.4, 0.6]')
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "vizloc.cli.main", "sweep", str(spec), "-o", str(out),
           "--max-parallel", "1", "--quiet"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 180
    log = out / RESULTS_LOG
    while not (log.is_file() and len(log.read_text().splitlines()) >= 2):
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        assert time.monotonic() < deadline, "no trial finished"
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    if proc.stderr:
        proc.stderr.close()
    first = len(log.read_text().splitlines())
    assert 2 <= first < 6
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    ids = [json.loads(line)["id"] for line in log.read_text().splitlines()]
    assert sorted(ids) == sorted({t.id for t in load_spec(spec).trials()})  # each exactly once
    with open(out / "results.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 6
    assert not list((out / "trials").glob(".*.partial"))


def test_a_sweep_on_a_two_node_ray_cluster(tmp_path: Path, no_ray) -> None:
    from ray.cluster_utils import Cluster

    poses = loop_poses(40)
    log = write_carmen(tmp_path / "room-corrected.log.gz", poses, simulate(poses, box_room(), 90))
    spec = tmp_path / "slam.toml"
    spec.write_text(
        'seeds = [0, 1]\n[[case]]\nname = "room"\n'
        f'log = "{log}"\nodometry_noise = [0.02, 0.01]\n'
        "[base]\nn_particles = 8\ngrid = { initial_size_m = 12.0, free_ray_max_m = 12.0 }\n"
        '[grid]\nbeta = [0.5, 1.0]\n[goal]\nmetric = "ate_rmse_m"\nat_most = 0.3\n'
    )
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        rows = run_sweep(load_spec(spec), tmp_path / "out", address=cluster.address, progress=False)
        assert len(ray.nodes()) == 2
    finally:
        ray.shutdown()
        cluster.shutdown()
    assert len(rows) == 4 and all(r["status"] == "ok" and r["scans"] == 40 for r in rows)
    assert "ate_rmse_m mean" in (tmp_path / "out" / "summary.md").read_text()


def test_an_unreachable_cluster_is_an_error_before_any_trial(
    route_folders, tmp_path: Path, no_ray
) -> None:
    from vizloc.errors import VizlocError

    ref, query = route_folders
    spec = load_spec(_spec(tmp_path, ref, query, '"filter.likelihood_lambda" = [0.3]'))
    with pytest.raises(VizlocError, match=r"127\.0\.0\.1:1"):
        run_sweep(spec, tmp_path / "out", address="127.0.0.1:1", progress=False)
    assert not (tmp_path / "out" / "trials").exists()


def test_without_ray_a_sweep_says_how_to_install_it(
    route_folders, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from vizloc.errors import VizlocError

    ref, query = route_folders
    spec = load_spec(_spec(tmp_path, ref, query, '"filter.likelihood_lambda" = [0.3]'))
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as if not installed
    with pytest.raises(VizlocError, match=r"pip install 'vizloc\[scale\]'"):
        run_sweep(spec, tmp_path / "out", progress=False)
    assert not (tmp_path / "out" / "trials").exists()
