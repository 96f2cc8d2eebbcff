"""Campaigns on worker processes (services.workpool): `--jobs 2` gives the numbers `--jobs 1`
gives, a run whose worker is killed is run again, then failed with the reason, and Ctrl-C
with two runs in flight marks both aborted with their sessions closed so, and resumes."""

from __future__ import annotations

import json
import multiprocessing.forkserver
import multiprocessing.resource_tracker
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import psutil
import pytest

from services.campaign import Campaign, Ended, VirtualRuns, carry_out
from services.plans import RunStep, sinusoid
from services.recorder.store import read_session
from services.workpool import ProcessPool, describe_execution
from tests.conftest import REPO, fixlab

pytestmark = pytest.mark.timeout(300)

# Three frequencies (the least G(s) is fitted from), each with two cycles after the start.
PLAN = """
[[run]]
kind = "sinusoid"
amplitude_deg = 1.0
period_s = [1.0, 0.8, 0.6]
cycles = 4
"""


def numbers(value: Any, path: str = "") -> dict[str, float]:
    """Every number in a JSON document, by its path."""
    if isinstance(value, dict):
        return {k: v for key, item in value.items() for k, v in numbers(item, f"{path}.{key}")
                .items()}
    if isinstance(value, list):
        return {k: v for i, item in enumerate(value) for k, v in numbers(item, f"{path}[{i}]")
                .items()}
    if isinstance(value, bool) or not isinstance(value, int | float):
        return {}
    return {path: float(value)}


def test_two_jobs_give_the_numbers_one_job_gives(tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    results = {}
    for jobs in ("1", "2"):
        out = tmp_path / f"jobs{jobs}"
        done = fixlab("campaign", str(plan), "--virtual", "--jobs", jobs, "--out", str(out),
                      home=tmp_path, timeout_s=240)
        assert done.returncode == 0, done.stderr
        assert "[run 3 of 3" in done.stderr  # the progress display
        saved = json.loads((out / "report" / "results.json").read_text())
        sitting = saved["campaign"]["sittings"][-1]
        assert sitting["jobs"] == int(jobs) and sitting["cluster"] == "local"
        assert sitting["seed"] == 0 and sitting["versions"]["fixlab"]
        # How it was run is on the page too.
        page = (out / "report" / "report.html").read_text()
        assert describe_execution(sitting).split(";")[0] in page
        results[jobs] = saved
    one, two = (numbers({k: v for k, v in results[j].items() if k != "campaign"})
                for j in ("1", "2"))
    assert results["1"]["fit"]["converged"]  # a real fit, compared bit for bit
    assert len(one) > 50
    assert one == two


class KillsItsWorker:
    """A campaign's task that SIGKILLs the worker running it: always for runs named in
    `always`, the first time only for those in `once` (a marker file remembers); every
    other run is a real virtual run."""

    def __init__(self, runs: VirtualRuns, marker_dir: Path, *, once: str, always: str) -> None:
        self.runs, self.marker_dir, self.once, self.always = runs, marker_dir, once, always

    def __call__(self, step: RunStep, folder: str | None) -> Ended:
        marker = self.marker_dir / f"{step.name}.killed"
        if step.name == self.always or (step.name == self.once and not marker.exists()):
            marker.touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return self.runs.ended(step, folder)


def test_a_run_whose_worker_is_killed_is_run_again_then_failed_with_the_reason(
        tmp_path: Path) -> None:
    steps = [sinusoid(1.0, period, cycles=3) for period in (1.0, 0.8, 0.6)]
    campaign = Campaign.open(tmp_path / "c", "killed", steps, "virtual")
    task = KillsItsWorker(VirtualRuns(), tmp_path, once=steps[1].name, always=steps[2].name)
    pool = ProcessPool(2)
    try:
        carry_out(campaign, task, pool=pool, progress=False)
    finally:
        pool.close()
        _stop_the_pools_helpers()
    states = [(r.state, r.reason) for r in campaign.runs]
    assert states[0] == ("completed", "")
    assert states[1] == ("completed", "")  # killed once, completed in a new worker
    assert states[2][0] == "failed"
    assert "worker process" in states[2][1] and "died, 2 times" in states[2][1]
    saved = json.loads((campaign.folder / "campaign.json").read_text())
    assert [r["state"] for r in saved["runs"]] == ["completed", "completed", "failed"]
    assert len(list(campaign.sessions_dir.glob("*.mcap"))) == 2  # the killed runs left none
    assert campaign.timings["lab_s"] > 0  # the runs' timings came back from the workers


def notes_its_worker(step: RunStep, folder: str | None) -> Ended:
    """A campaign's task that only writes, where it is to record, the pid of the worker it
    ran in and the folder it was given (a study with no virtual lab to wait for)."""
    assert folder is not None
    Path(folder).mkdir(parents=True, exist_ok=True)
    (Path(folder) / f"{step.name}.pid").write_text(json.dumps([os.getpid(), folder]))
    return Ended("completed", "", None)


def test_a_relative_sessions_dir_is_where_the_workers_record(tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    code = str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")  # from another folder
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", "campaign", "plan.toml", "--virtual", "--jobs",
         "2", "--out", "c", "--sessions-dir", "recorded", "--quiet"], cwd=tmp_path,
        env={**os.environ, "FIXLAB_HOME": str(tmp_path), "PYTHONPATH": code}, text=True,
        capture_output=True, timeout=240)
    assert done.returncode == 0, done.stderr
    recorded = sorted((tmp_path / "recorded").glob("*.mcap"))
    assert len(recorded) == 3
    assert not list((tmp_path / "c" / "sessions").glob("*.mcap"))
    runs = json.loads((tmp_path / "c" / "campaign.json").read_text())["runs"]
    assert sorted(Path(r["session"]) for r in runs) == recorded  # absolute: opened anywhere
    assert (tmp_path / "c" / "report" / "results.json").is_file()  # the report found them


def test_the_tasks_are_given_the_sessions_folder_as_an_absolute_path(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A worker whose working folder is not this one (a Dask worker's) records where asked.
    monkeypatch.chdir(tmp_path)
    steps = [sinusoid(1.0, 1.0, cycles=3)]
    for out, record_in, where in (("c1", Path("recorded"), tmp_path / "recorded"),
                                  ("c2", None, tmp_path / "c2" / "sessions")):
        campaign = Campaign.open(Path(out), "relative", steps, "virtual")
        carry_out(campaign, notes_its_worker, progress=False, record_in=record_in)
        _, folder = json.loads((where / f"{steps[0].name}.pid").read_text())
        assert folder == str(where)


def _stop_the_pools_helpers() -> None:
    # The forkserver and resource tracker this process started for its workers would
    # last as long as pytest does.
    multiprocessing.forkserver._forkserver._stop()  # type: ignore[attr-defined]
    multiprocessing.resource_tracker._resource_tracker._stop()  # type: ignore[attr-defined]


def test_a_worker_that_died_idle_is_replaced_and_the_study_goes_on(tmp_path: Path) -> None:
    steps = [sinusoid(1.0, period, cycles=3) for period in (1.0, 0.8, 0.6)]
    campaign = Campaign.open(tmp_path / "c", "idle-death", steps, "virtual")
    pool = ProcessPool(2)

    def kill_idle(index: int) -> int:
        idle = pool._slots[index]
        pid = idle.pid.result(timeout=60)
        os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 20
        # Until the slot's executor has seen its worker die: its next submit would raise.
        while not idle.executor._broken:
            assert time.monotonic() < deadline, "the executor never saw its worker die"
            time.sleep(0.05)
        return pid

    try:
        dead = [kill_idle(1)]
        carry_out(campaign, notes_its_worker, pool=pool, progress=False)
        # Between tasks again: what the next one is given counts no attempt for the death.
        dead.append(kill_idle(0))
        pool.submit("after", os.getpid)
        after = pool.next_finished()
        alive = {s.pid.result(timeout=10) for s in pool._slots}
    finally:
        pool.close()
        _stop_the_pools_helpers()
    assert [(r.state, r.reason) for r in campaign.runs] == [("completed", "")] * 3
    ran_in = {json.loads((campaign.sessions_dir / f"{s.name}.pid").read_text())[0]
              for s in steps}
    assert dead[0] not in ran_in and len(ran_in) == 2  # the first dead worker's slot: new
    assert not set(dead) & alive and len(alive) == 2
    assert (after.tag, after.lost, after.attempts) == ("after", "", 1)
    assert after.value in alive


LONG_PLAN = """
[[run]]
kind = "sinusoid"
amplitude_deg = 1.0
period_s = 1.0
cycles = 3

[[run]]
kind = "sinusoid"
amplitude_deg = 1.0
period_s = 0.8
cycles = 40

[[run]]
kind = "sinusoid"
amplitude_deg = 1.0
period_s = 0.6
cycles = 30
"""


@pytest.mark.slow  # (minutes: `pytest -m slow`)
def test_ctrl_c_with_two_runs_in_flight_aborts_both_and_the_campaign_resumes(
        tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(LONG_PLAN)
    out = tmp_path / "c"
    command = [sys.executable, "-m", "services.cli", "campaign", str(plan), "--virtual",
               "--jobs", "2", "--out", str(out)]
    env = {**os.environ, "FIXLAB_HOME": str(tmp_path)}
    proc = subprocess.Popen(command, cwd=REPO, env=env, text=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    try:
        assert proc.stderr is not None
        said: list[str] = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any("[run 3 of 3" in s for s in said):
            said.append(proc.stderr.readline())
        time.sleep(2.0)  # into the third run, the second still going
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=90)
        said.append(proc.stderr.read())
    finally:
        proc.kill()
    campaign = json.loads((out / "campaign.json").read_text())
    states = [(r["state"], r["reason"]) for r in campaign["runs"]]
    assert code == 130, (states, "".join(said))
    assert [s for s, _ in states] == ["completed", "aborted", "aborted"], states
    aborted = [read_session(p) for p in sorted((out / "sessions").glob("*.mcap"))
               if "0.6s" in p.name or "0.8s" in p.name]
    assert len(aborted) == 2  # whole, readable files, marked so
    assert {s.metadata["fixlab.outcome"]["state"] for s in aborted} == {"aborted"}
    resumed = subprocess.run(command, cwd=REPO, env=env, text=True, capture_output=True,
                             timeout=240)
    assert resumed.returncode == 0, resumed.stderr
    assert "(2 to do)" in resumed.stderr
    campaign = json.loads((out / "campaign.json").read_text())
    assert [r["state"] for r in campaign["runs"]] == ["completed"] * 3
    assert len(campaign["sittings"]) == 2


@pytest.mark.slow  # (minutes: `pytest -m slow`)
def test_the_workers_of_a_killed_campaign_do_not_outlive_it(tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(LONG_PLAN)
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "campaign", str(plan), "--virtual", "--jobs",
         "2", "--out", str(tmp_path / "c")], cwd=REPO, text=True,
        env={**os.environ, "FIXLAB_HOME": str(tmp_path)}, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE)
    try:
        assert proc.stderr is not None
        assert "[run 2 of 3" in proc.stderr.readline() + proc.stderr.readline() + \
            proc.stderr.readline()
        deadline = time.monotonic() + 20
        started: list[psutil.Process] = []
        while len(started) < 3 and time.monotonic() < deadline:  # resource tracker, 2 workers
            started = psutil.Process(proc.pid).children(recursive=True)
            time.sleep(0.2)
        assert len(started) >= 3, started
        proc.kill()  # no chance to stop them
        proc.wait(timeout=10)
        _, alive = psutil.wait_procs(started, timeout=10)
        assert not alive, alive
    finally:
        proc.kill()


@pytest.mark.slow  # (minutes: `pytest -m slow`)
def test_ctrl_z_with_two_runs_in_flight_pauses_once_both_have_ended(tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(LONG_PLAN)
    out = tmp_path / "c"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "campaign", str(plan), "--virtual", "--jobs",
         "2", "--out", str(out)], cwd=REPO, text=True,
        env={**os.environ, "FIXLAB_HOME": str(tmp_path)}, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE)
    try:
        assert proc.stderr is not None
        said = [proc.stderr.readline() for _ in range(3)]
        assert "[run 2 of 3" in said[-1], said  # runs 1 and 2 in flight
        proc.send_signal(signal.SIGTSTP)
        while not said[-1].startswith("fixlab campaign: paused"):
            said.append(proc.stderr.readline())
            assert said[-1], said
        assert "pausing when the runs in progress end" in "".join(said)
        assert "paused after run 2 of 3" in said[-1]
        time.sleep(0.5)
        assert Path(f"/proc/{proc.pid}/stat").read_text().split()[2] == "T"  # stopped
        states = [r["state"] for r in json.loads((out / "campaign.json").read_text())["runs"]]
        assert states == ["completed", "completed", "pending"]
        proc.send_signal(signal.SIGCONT)
        assert proc.wait(timeout=180) == 0
    finally:
        proc.kill()
    states = [r["state"] for r in json.loads((out / "campaign.json").read_text())["runs"]]
    assert states == ["completed"] * 3
