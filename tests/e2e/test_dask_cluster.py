"""Sweeps on a real Dask cluster on loopback (`dask scheduler` and two `dask worker`
processes, ports 18786-18793): a small campaign and a small validation through
`--cluster` give the numbers the local run gives, the sessions come back to the campaign's
folder, and a worker killed mid-plan leaves every run completed or failed with a reason.
Every process the tests start is killed after them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import psutil
import pytest
import yaml

from services import lab
from services.recorder.store import read_session
from tests.conftest import REPO, fixlab
from tests.services.test_workpool import PLAN, numbers

pytest.importorskip("distributed", reason="the Dask tests need dask[distributed]")
pytestmark = [pytest.mark.e2e, pytest.mark.timeout(300)]

SCHEDULER = "tcp://127.0.0.1:18786"
DASK = str(Path(sys.executable).parent / "dask")


@dataclass
class Cluster:
    address: str
    scheduler: subprocess.Popen[bytes]
    workers: list[subprocess.Popen[bytes]]
    logs: Path
    worker_addresses: list[str]
    # Each worker's TMPDIR, where a run records before its files go back (a killed
    # worker's run leaves its unfinished session there).
    worker_tmp: list[Path]


def _start(command: list[str], log: Path, home: Path,
           tmp: Path | None = None) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        command, cwd=REPO, stdout=log.open("wb"), stderr=subprocess.STDOUT,
        start_new_session=True,  # its own group, killed whole
        # The local policy on the cluster: a task whose worker dies is run once more.
        env={**os.environ, "FIXLAB_HOME": str(home),
             "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1",
             **({"TMPDIR": str(tmp)} if tmp is not None else {})})


def _kill(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)


def _workers_seen(address: str) -> int:
    import distributed

    dask: Any = distributed  # untyped where this uses it
    with dask.Client(address, timeout="10s") as client:
        return len(client.nthreads())


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    logs, home = tmp_path / "dask-logs", tmp_path / "worker-home"
    logs.mkdir()
    scratch = tmp_path / "dask-scratch"
    addresses = [f"tcp://127.0.0.1:{port}" for port in (18790, 18792)]
    worker_tmp = [tmp_path / f"worker{n}-tmp" for n in (1, 2)]
    started: list[subprocess.Popen[bytes]] = []
    try:
        started.append(_start([DASK, "scheduler", "--host", "127.0.0.1", "--port", "18786",
                               "--no-dashboard"], logs / "scheduler.log", home))
        for n, (address, tmp) in enumerate(zip(addresses, worker_tmp, strict=True), start=1):
            tmp.mkdir()
            started.append(_start(
                [DASK, "worker", SCHEDULER, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                 "--listen-address", address, "--name", f"w{n}",
                 "--memory-limit", "0", "--local-directory", str(scratch)],
                logs / f"worker{n}.log", home, tmp))
        deadline = time.monotonic() + 60
        while True:
            try:
                if _workers_seen(SCHEDULER) == 2:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError("the Dask cluster never had 2 workers: " + "".join(
                    p.read_text() for p in logs.iterdir()))
            time.sleep(0.5)
        yield Cluster(SCHEDULER, started[0], started[1:], logs, addresses, worker_tmp)
    finally:
        for proc in reversed(started):
            _kill(proc)
        left = [p for p in psutil.process_iter(["pid"]) if p.pid in {s.pid for s in started}
                and p.status() != psutil.STATUS_ZOMBIE]
        assert not left, f"still running: {left}"


def test_the_compose_cluster_profile_runs_these_commands_from_the_labs_image() -> None:
    compose = yaml.safe_load((REPO / "compose.yaml").read_text())
    cluster = {name: spec for name, spec in compose["services"].items()
               if "cluster" in spec.get("profiles", [])}
    scheduler = cluster.pop("dask-scheduler")
    assert scheduler["command"][:2] == ["dask", "scheduler"]
    assert scheduler["ports"] == ["127.0.0.1:8786:8786"]
    assert len(cluster) == 2
    for spec in cluster.values():
        assert spec["command"][:3] == ["dask", "worker", "tcp://dask-scheduler:8786"]
        assert spec["command"][spec["command"].index("--nthreads") + 1] == "1"
    image = compose["services"]["world"]["image"]
    assert {s["image"] for s in [scheduler, *cluster.values()]} == {image}
    # Neither `docker compose up` without the profile nor `fixlab up` starts them.
    assert not set(lab.lab_services(compose)) & {"dask-scheduler", *cluster}


def _campaign_numbers(out: Path) -> dict[str, float]:
    results = json.loads((out / "report" / "results.json").read_text())
    return numbers({k: v for k, v in results.items() if k != "campaign"})


@pytest.mark.slow  # (minutes: `pytest -m slow`)
def test_a_campaign_on_the_cluster_gives_the_local_numbers_and_its_sessions_back(
        tmp_path: Path, cluster: Cluster) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    local, remote = tmp_path / "local", tmp_path / "cluster"
    done = fixlab("campaign", str(plan), "--virtual", "--jobs", "1", "--out", str(local),
                  "--quiet", home=tmp_path, timeout_s=240)
    assert done.returncode == 0, done.stderr
    done = fixlab("campaign", str(plan), "--virtual", "--cluster", cluster.address, "--out",
                  str(remote), home=tmp_path, timeout_s=240)
    assert done.returncode == 0, done.stderr
    assert "[run 3 of 3" in done.stderr
    sessions = sorted((remote / "sessions").glob("*.mcap"))
    assert len(sessions) == 3  # recorded on the workers, written here
    saved = json.loads((remote / "campaign.json").read_text())
    assert all(Path(r["session"]).parent == remote / "sessions" for r in saved["runs"])
    sitting = saved["sittings"][-1]
    assert sitting["cluster"] == cluster.address and sitting["jobs"] == 2
    assert len(sitting["worker_versions"]) == 2
    one, two = _campaign_numbers(local), _campaign_numbers(remote)
    assert len(one) > 50
    assert one == two


def _lines(out: Path) -> list[dict[str, Any]]:
    lines: list[dict[str, Any]] = json.loads((out / "validation.json").read_text())["lines"]
    return lines


@pytest.mark.slow  # (minutes: `pytest -m slow`)
def test_a_validation_on_the_cluster_gives_the_local_boundary(
        tmp_path: Path, cluster: Cluster) -> None:
    local, remote = tmp_path / "local", tmp_path / "cluster"
    for out, where in ((local, ["--jobs", "1"]), (remote, ["--cluster", cluster.address])):
        done = fixlab("validate", "--freq-hz", "3", "--no-ramps", *where, "--out", str(out),
                      "--quiet", home=tmp_path, timeout_s=240)
        assert done.returncode == 0, done.stderr
    assert _lines(local) == _lines(remote)
    assert _lines(local)[0]["simulated"] is not None
    execution = json.loads((remote / "validation.json").read_text())["execution"]
    assert execution["cluster"] == cluster.address and execution["seed"] == 0


# Runs long enough (several seconds each) to be caught running.
KILL_PLAN = """
[[run]]
kind = "sinusoid"
amplitude_deg = 1.0
period_s = [1.0, 0.8, 0.6, 0.5]
cycles = 30
"""


def _unfinished_sessions(tmp: Path) -> list[Path]:
    """The sessions a worker's runs are recording (each run in its own scratch folder,
    removed when the run ends)."""
    return sorted(tmp.glob("fixlab-run-*/*.mcap"))


def _await_a_run_on(cluster: Cluster, worker: int, timeout_s: float = 120.0) -> list[str]:
    """The tasks the worker holds, once it holds one (Client.processing) and has started
    recording its run."""
    import distributed

    dask: Any = distributed  # untyped where this uses it
    address = cluster.worker_addresses[worker]
    deadline = time.monotonic() + timeout_s
    with dask.Client(cluster.address, timeout="10s") as client:
        while True:
            held: list[str] = client.processing([address]).get(address, [])
            if held and _unfinished_sessions(cluster.worker_tmp[worker]):
                return held
            assert time.monotonic() < deadline, f"{address} never ran a task"
            time.sleep(0.1)


@pytest.mark.slow  # (minutes: `pytest -m slow`)
def test_a_worker_killed_mid_plan_leaves_every_run_completed_or_failed_with_a_reason(
        tmp_path: Path, cluster: Cluster) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(KILL_PLAN)
    out = tmp_path / "c"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "campaign", str(plan), "--virtual",
         "--cluster", cluster.address, "--out", str(out)], cwd=REPO, text=True,
        env={**os.environ, "FIXLAB_HOME": str(tmp_path)}, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE)
    try:
        assert proc.stderr is not None
        held = _await_a_run_on(cluster, 0)
        cluster.workers[0].send_signal(signal.SIGKILL)
        _, stderr = proc.communicate(timeout=240)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert cluster.workers[0].wait(timeout=10) == -signal.SIGKILL
    # The run it was recording when it died (its scratch folder never cleaned up).
    unfinished = _unfinished_sessions(cluster.worker_tmp[0])
    assert len(unfinished) == 1, (held, unfinished)
    runs = json.loads((out / "campaign.json").read_text())["runs"]
    assert len(runs) == 4
    for run in runs:
        assert run["state"] == "completed" or (run["state"] == "failed" and run["reason"]), run
    killed = [r for r in runs if unfinished[0].stem.endswith(r["name"])]
    assert len(killed) == 1, (unfinished, runs)
    run = killed[0]
    if run["state"] == "completed":  # run again, on the other worker: a second recording
        again = Path(run["session"])
        assert again.parent == out / "sessions"
        assert read_session(again).metadata["fixlab.outcome"]["state"] == "completed"
    else:
        assert "the cluster lost it" in run["reason"], run
    assert any(r["state"] == "completed" and r is not run for r in runs)
