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


def _start(command: list[str], log: Path, home: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        command, cwd=REPO, stdout=log.open("wb"), stderr=subprocess.STDOUT,
        start_new_session=True,  # its own group, killed whole
        # The local policy on the cluster: a task whose worker dies is run once more.
        env={**os.environ, "FIXLAB_HOME": str(home),
             "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1"})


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
    started: list[subprocess.Popen[bytes]] = []
    try:
        started.append(_start([DASK, "scheduler", "--host", "127.0.0.1", "--port", "18786",
                               "--no-dashboard"], logs / "scheduler.log", home))
        for n, port in enumerate((18790, 18792), start=1):
            started.append(_start(
                [DASK, "worker", SCHEDULER, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                 "--listen-address", f"tcp://127.0.0.1:{port}", "--name", f"w{n}",
                 "--memory-limit", "0", "--local-directory", str(scratch)],
                logs / f"worker{n}.log", home))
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
        yield Cluster(SCHEDULER, started[0], started[1:], logs)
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


KILL_PLAN = """
[[run]]
kind = "sinusoid"
amplitude_deg = 1.0
period_s = [1.0, 0.8, 0.6, 0.5]
cycles = 10
"""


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
        said: list[str] = []
        while not any("[run 2 of 4" in line for line in said):
            line = proc.stderr.readline()
            assert line, "".join(said)
            said.append(line)
        time.sleep(3.0)  # both workers into a run
        cluster.workers[0].send_signal(signal.SIGKILL)
        _, stderr = proc.communicate(timeout=240)
    finally:
        proc.kill()
    assert proc.returncode == 0, "".join(said) + stderr
    assert cluster.workers[0].wait(timeout=10) == -signal.SIGKILL
    runs = json.loads((out / "campaign.json").read_text())["runs"]
    assert len(runs) == 4
    for run in runs:
        assert run["state"] == "completed" or (run["state"] == "failed" and run["reason"]), run
    assert any(r["state"] == "completed" for r in runs)
