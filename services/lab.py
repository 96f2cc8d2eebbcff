"""The lab supervisor (`fixlab up/down`): run the services compose.yaml lists as local processes.

The plan (which processes, with which command and environment) is a pure function of the
compose file; the supervisor starts, watches and stops the processes. State lives under
$FIXLAB_HOME (default ~/.fixlab): `lab.json` (what was started), `logs/<service>.log` (each
service's output) and one folder per named volume (`sessions/`).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import psutil
import yaml
import zenoh

from protocol.keys import DEFAULT_ROUTER_ENDPOINT, Keys
from services import security
from services.client import AliveWatcher, NoRouter, open_client
from services.home import fixlab_home as fixlab_home  # (re-exported: the lab's state)
from services.runner import LOG_FILE_ENV

LOCAL_COMMAND_KEY = "x-fixlab-local"
# How long `fixlab up` waits for every token at most (it returns as soon as all are seen):
# the world first measures its renderers (SAPIEN's, where a Vulkan device exists, for up to
# 6 s), and a loaded 2-core machine takes 20-30 s to start eight Python services.
ALIVE_TIMEOUT_S = 60.0
STOP_GRACE_S = 5.0
_ENDPOINT = re.compile(r"\b(tcp|udp|tls)/([A-Za-z0-9_.\-]+):(\d+)")
# Where compose mounts a service's secrets (its certificate, key and the lab CA), and the flag
# that points a service at them (services/runner.py).
SECRETS_PATH = "/run/secrets"
TLS_FLAG = "--tls-dir"
# The loop's services (vision -> head -> world), linked to each other directly on this host
# (Zenoh peers) rather than through the router: it shortens each hop (bench/bench_loop.py).
# A secure lab keeps every link through the router, where its access rules are enforced.
PEER_LINKED = ("world", "vision", "head-controller")
PEER_LISTEN = "tcp/127.0.0.1:0"


class LabError(RuntimeError):
    """Something about the lab a user must fix (a bad compose file, a busy port, ...)."""


def default_compose_file() -> Path:
    """compose.yaml in the current folder, else the one beside this checkout's packages."""
    here = Path.cwd() / "compose.yaml"
    return here if here.exists() else Path(__file__).resolve().parents[1] / "compose.yaml"


# --- the plan (pure) ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LocalService:
    """One compose service as a local process."""

    name: str
    argv: tuple[str, ...]
    environment: dict[str, str]
    log_path: str
    folders: tuple[str, ...] = ()  # local folders of the named volumes it mounts


def load_compose(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise LabError(f"cannot read {path}: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise LabError(f"{path} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("services"), dict):
        raise LabError(f"{path} has no `services` mapping")
    return data


def lab_services(compose: Mapping[str, Any]) -> dict[str, Any]:
    """The compose services that make the lab: those `docker compose up` starts without a
    `--profile` (a service with `profiles`, the Dask cluster's, is not the lab's)."""
    return {name: spec for name, spec in compose["services"].items()
            if not (spec or {}).get("profiles")}


def plan_local_services(
    compose: Mapping[str, Any], *, home: Path, router_endpoint: str = DEFAULT_ROUTER_ENDPOINT,
    python: str = sys.executable, certs: Path | None = None, peer_links: bool = True,
) -> list[LocalService]:
    """The local processes that stand for the compose services, in start order.

    Rules, so that the command compose gives each service runs unchanged on this host:
    - the command is `x-fixlab-local` + `command` when the service's image is not ours
      (the router), else `command`; a leading `fixlab` runs this Python's fixlab;
    - in endpoints, the host of any compose service and 0.0.0.0 become 127.0.0.1, and the
      router's port becomes `router_endpoint`'s, protocol included (so tests can use a free
      port, and a plain lab dials tcp/ where compose says tls/);
    - secure (`certs`, a `fixlab certs` folder): compose's secrets folder /run/secrets is
      `certs`, and every service must have `--tls-dir`; plain: `--tls-dir` is dropped and
      tls/ endpoints become tcp/ (the loopback lab of `fixlab up`);
    - plain and with `peer_links`, the loop's services (PEER_LINKED) also listen on a free
      loopback port, so they run as Zenoh peers linked directly to each other;
    - a named volume `NAME:/path` becomes the folder `home/NAME`, in arguments and values;
    - the environment is this process's, with the service's `environment` laid over it.
    """
    services: Mapping[str, Any] = lab_services(compose)
    router_host, router_port = _endpoint_host_port(router_endpoint)
    router_proto = router_endpoint.split("/", 1)[0]
    compose_router_port = _router_port(services)
    hosts = set(services) | {"0.0.0.0", "localhost", "127.0.0.1"}

    def local_endpoint(match: re.Match[str]) -> str:
        proto, host, port = match.groups()
        if host not in hosts:
            return match.group(0)
        if port == compose_router_port:
            return f"{router_proto}/{router_host}:{router_port}"
        return f"{'tcp' if proto == 'tls' and certs is None else proto}/127.0.0.1:{port}"

    planned = []
    for name in _start_order(services):
        spec = services[name] or {}
        command = spec.get("command")
        if isinstance(command, str):
            command = command.split()
        if not isinstance(command, list) or not command:
            raise LabError(f"service {name}: a list `command` is needed to run it locally")
        local = spec.get(LOCAL_COMMAND_KEY)
        argv = [str(a) for a in (list(local) + command if local else command)]
        if argv[0] != "fixlab":
            raise LabError(f"service {name}: `fixlab up` runs fixlab commands, not {argv[0]!r}")
        volumes = _volume_folders(name, spec.get("volumes") or [], home)
        argv = _secured(name, argv, certs)
        mapped = {**volumes, SECRETS_PATH: certs} if certs is not None else volumes
        argv = [_local_value(a, mapped, local_endpoint) for a in argv]
        if peer_links and certs is None and name in PEER_LINKED and "--listen" not in argv:
            argv += ["--listen", PEER_LISTEN]
        env = {str(k): _local_value(str(v), volumes, local_endpoint)
               for k, v in _environment(spec.get("environment")).items()}
        planned.append(LocalService(
            name=name,
            argv=(python, "-m", "services.cli", *argv[1:]),
            environment=env,
            log_path=str(home / "logs" / f"{name}.log"),
            folders=tuple(str(folder) for folder in volumes.values()),
        ))
    return planned


def _secured(service: str, argv: list[str], certs: Path | None) -> list[str]:
    """A secure lab's command keeps its TLS folder (and must have one); a plain lab's drops it."""
    if certs is not None:
        if not any(a == TLS_FLAG or a.startswith(TLS_FLAG + "=") for a in argv):
            raise LabError(f"service {service}: a secure lab needs `{TLS_FLAG} DIR` in its "
                           "command")
        return argv
    kept: list[str] = []
    skip = False
    for arg in argv:
        if skip:
            skip = False
        elif arg == TLS_FLAG:
            skip = True
        elif not arg.startswith(TLS_FLAG + "="):
            kept.append(arg)
    return kept


def _endpoint_host_port(endpoint: str) -> tuple[str, str]:
    match = _ENDPOINT.fullmatch(endpoint)
    if not match:
        raise LabError(f"not a tcp/HOST:PORT or tls/HOST:PORT endpoint: {endpoint!r}")
    return match.group(2), match.group(3)


def _router_port(services: Mapping[str, Any]) -> str:
    """The port the compose router listens on (its `--listen`/`-l` argument)."""
    spec = services.get("router") or {}
    command = [str(a) for a in spec.get("command") or []]
    for flag, value in itertools.pairwise(command):
        if flag in ("--listen", "-l"):
            return _endpoint_host_port(value)[1]
    raise LabError("compose.yaml needs a `router` service with a `--listen tcp/HOST:PORT` command")


def _start_order(services: Mapping[str, Any]) -> list[str]:
    """Services after those they depend on (compose order otherwise)."""
    order: list[str] = []

    def visit(name: str, path: tuple[str, ...]) -> None:
        if name in order:
            return
        if name in path:
            raise LabError(f"depends_on cycle: {' -> '.join((*path, name))}")
        if name not in services:
            raise LabError(f"service {path[-1]} depends on unknown service {name}")
        depends = (services[name] or {}).get("depends_on") or []
        for dependency in depends:
            visit(dependency, (*path, name))
        order.append(name)

    for name in services:
        visit(name, ())
    return order


def _environment(raw: Any) -> dict[str, str]:
    if raw is None:
        return {}
    if isinstance(raw, dict):
        return {str(k): "" if v is None else str(v) for k, v in raw.items()}
    return dict(item.split("=", 1) if "=" in item else (item, "") for item in raw)


def _volume_folders(service: str, volumes: Iterable[Any], home: Path) -> dict[str, Path]:
    """Container path -> local folder, for each named volume a service mounts."""
    folders = {}
    for volume in volumes:
        if not isinstance(volume, str) or ":" not in volume:
            raise LabError(f"service {service}: only `NAME:/path` volumes run locally ({volume!r})")
        source, target = volume.split(":")[:2]
        folders[target] = home / source if not source.startswith((".", "/")) else Path(source)
    return folders


def _local_value(value: str, volumes: Mapping[str, Path], endpoint: Any) -> str:
    for target, folder in volumes.items():
        if value == target or value.startswith(target + "/"):
            value = str(folder) + value[len(target):]
    return _ENDPOINT.sub(endpoint, value)


# --- the state file ----------------------------------------------------------------------


@dataclass
class RunningService:
    name: str
    pid: int
    create_time: float
    argv: list[str]
    log_path: str

    def process(self) -> psutil.Process | None:
        """The process if it is still the one we started (pids get reused)."""
        try:
            proc = psutil.Process(self.pid)
            if abs(proc.create_time() - self.create_time) > 0.5 or (
                proc.status() == psutil.STATUS_ZOMBIE
            ):
                return None
            return proc
        except psutil.Error:
            return None


@dataclass
class LabState:
    router_endpoint: str
    prefix: str
    compose_file: str
    started_at: str
    services: list[RunningService] = field(default_factory=list)
    # Mutual TLS and access control (`fixlab up --secure`): the CLI connects as admin.
    secure: bool = False
    # The loop's services linked directly (PEER_LINKED; `fixlab up --no-peer-links`: not).
    peer_links: bool = True

    @staticmethod
    def path(home: Path) -> Path:
        return home / "lab.json"

    @classmethod
    def load(cls, home: Path) -> LabState | None:
        try:
            raw = json.loads(cls.path(home).read_text(encoding="utf-8"))
            raw["services"] = [RunningService(**s) for s in raw["services"]]
            return cls(**raw)
        except FileNotFoundError:
            return None
        except (ValueError, KeyError, TypeError) as exc:
            raise LabError(f"{cls.path(home)} is damaged ({exc}); remove it and retry") from exc

    def save(self, home: Path) -> None:
        home.mkdir(parents=True, exist_ok=True)
        tmp = self.path(home).with_suffix(".tmp")
        tmp.write_text(json.dumps(asdict(self), indent=2), encoding="utf-8")
        tmp.replace(self.path(home))

    def running(self) -> list[RunningService]:
        return [s for s in self.services if s.process() is not None]


# --- processes ---------------------------------------------------------------------------


def start_process(service: LocalService) -> RunningService:
    """Start one service in its own process group, its output appended to its log."""
    for folder in (Path(service.log_path).parent, *map(Path, service.folders)):
        folder.mkdir(parents=True, exist_ok=True)
    with open(service.log_path, "ab") as log:
        log.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} starting: "
                  f"{' '.join(service.argv)}\n".encode())
        log.flush()
        proc = subprocess.Popen(
            service.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            # (the service logs to the same file itself, rotating it: services/runner.py)
            env={**os.environ, **service.environment, LOG_FILE_ENV: service.log_path},
            start_new_session=True,
        )
    return RunningService(name=service.name, pid=proc.pid,
                          create_time=psutil.Process(proc.pid).create_time(),
                          argv=list(service.argv), log_path=service.log_path)


def stop_processes(services: Iterable[RunningService], grace_s: float = STOP_GRACE_S
                   ) -> dict[str, str]:
    """Stop them all at once: SIGTERM, then SIGKILL for any still there after grace_s (so a
    lab stops within twice grace_s however many services hang).

    Returns how each one ended: "stopped" (exited on SIGTERM), "killed", or "gone" (it had
    already exited).
    """
    outcome: dict[str, str] = {}
    signalled: dict[str, psutil.Process] = {}
    for service in services:
        proc = service.process()
        try:
            if proc is not None:
                proc.send_signal(signal.SIGTERM)
                signalled[service.name] = proc
                continue
        except psutil.NoSuchProcess:
            pass
        outcome[service.name] = "gone"
    deadline = time.monotonic() + grace_s
    for name, proc in signalled.items():
        if _wait_exited(proc, deadline - time.monotonic()):
            outcome[name] = "stopped"
            continue
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()
        outcome[name] = "killed"
    for name, proc in signalled.items():
        if outcome[name] == "killed":
            _wait_exited(proc, grace_s)
    return outcome


def _wait_exited(proc: psutil.Process, timeout_s: float) -> bool:
    """Wait until the process has exited. A zombie counts as exited: the services are not our
    children (`fixlab up` has returned), and whoever adopted them may reap them late."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if proc.status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        time.sleep(0.01)
    return False


def tail(path: str, lines: int = 8) -> str:
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


# --- bringing the lab up and down (`fixlab up`, `fixlab down`) ------------------------------


def up(home: Path, *, compose_file: Path | None, router_endpoint: str, prefix: str,
       timeout_s: float, secure: bool, peer_links: bool = True) -> int:
    """`fixlab up`: start the compose file's services (or, if the lab is up, those of them
    that are not running) and wait for their liveliness tokens; the exit code."""
    state = LabState.load(home)
    if state and state.running():
        return _bring_back(state, home, timeout_s)
    endpoint, certs = _secure_endpoint(router_endpoint, secure)
    compose_file = compose_file or default_compose_file()
    plan = plan_local_services(load_compose(compose_file), home=home,
                               router_endpoint=endpoint, certs=certs, peer_links=peer_links)
    for probe in dict.fromkeys((endpoint, "tcp/" + endpoint.split("/", 1)[1])):
        try:
            open_client(probe).close()
        except NoRouter:
            continue
        raise LabError(f"a Zenoh router already answers at {endpoint} (another "
                       "lab?): stop it, or give --router-endpoint another port")
    state = LabState(router_endpoint=endpoint, prefix=prefix, compose_file=str(compose_file),
                     started_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"), secure=secure,
                     peer_links=peer_links)
    t0 = time.monotonic()
    print(f"starting {len(plan)} services from {compose_file} (logs in {home / 'logs'})")
    try:
        state.services.append(start_process(plan[0]))  # the router, first
        state.save(home)
        session = open_client(endpoint, timeout_s=timeout_s)
    except NoRouter:
        return _abort_up(state, home, f"the router did not answer at {endpoint} "
                         f"within {timeout_s:g} s", [plan[0].name], state.services)
    try:
        failed = _start_and_wait(state, home, plan[1:], session, t0 + timeout_s,
                                 wait_also=[plan[0].name])
    finally:
        session.close()
    if failed:
        return _abort_up(state, home, *failed, state.services)
    for started in state.services:
        print(f"  {started.name:<16} alive  pid {started.pid:<8} log {started.log_path}")
    print(f"lab up: {len(plan)} services alive in {time.monotonic() - t0:.2f} s; router "
          f"{endpoint}, prefix {prefix!r}"
          + (f"; mutual TLS and access control, certificates in {certs}" if certs else ""))
    return 0


def _secure_endpoint(endpoint: str, secure: bool) -> tuple[str, Path | None]:
    """The router endpoint and certificate folder of `fixlab up [--secure]`: a secure lab
    listens on tls/ (its certificates are made in $FIXLAB_HOME/certs if missing)."""
    if not secure:
        if endpoint.startswith("tls/"):
            raise LabError("a tls/ router endpoint is for `fixlab up --secure`")
        return endpoint, None
    endpoint = "tls/" + endpoint.split("/", 1)[1]
    certs = security.default_certs_dir()
    missing = [name for name in security.IDENTITIES
               if security.Identity.in_folder(certs, name).missing()]
    if len(missing) == len(security.IDENTITIES) and not (certs / "ca.crt").exists():
        security.make_certs(certs)
        print(f"made the lab CA and {len(security.IDENTITIES)} certificates in {certs}")
    elif missing:
        raise LabError(f"{certs} lacks certificates for {', '.join(missing)}: "
                       f"`fixlab certs --out {certs} --force` makes a new set")
    return endpoint, certs


def _bring_back(state: LabState, home: Path, timeout_s: float) -> int:
    """The lab is up: start only the services of its compose file that are not running."""
    running = {s.name for s in state.running()}
    plan = plan_local_services(load_compose(Path(state.compose_file)), home=home,
                               router_endpoint=state.router_endpoint,
                               certs=_secure_endpoint(state.router_endpoint, state.secure)[1],
                               peer_links=state.peer_links)
    missing = [s for s in plan if s.name not in running]
    if not missing:
        print(f"the lab is already up ({', '.join(sorted(running))}; router "
              f"{state.router_endpoint}). `fixlab status` shows it, `fixlab down` stops it.")
        return 0
    if plan[0] in missing:
        raise LabError("the router of the running lab is gone: `fixlab down`, then "
                       "`fixlab up`")
    print(f"the lab is up; starting what is missing: {', '.join(s.name for s in missing)}")
    state.services = [s for s in state.services if s.name in running]
    before = list(state.services)
    t0 = time.monotonic()
    session = open_client(state.router_endpoint, timeout_s=timeout_s)
    try:
        failed = _start_and_wait(state, home, missing, session, t0 + timeout_s)
    finally:
        session.close()
    if failed:
        return _abort_up(state, home, *failed, [s for s in state.services if s not in before],
                         keep_state=True)
    print(f"back up in {time.monotonic() - t0:.2f} s: {', '.join(s.name for s in missing)}")
    return 0


def _start_and_wait(state: LabState, home: Path, services: list[LocalService],
                    session: zenoh.Session, deadline: float, wait_also: Sequence[str] = ()
                    ) -> tuple[str, list[str]] | None:
    """Start services and wait for their liveliness tokens; (why, which) if some failed."""
    watcher = AliveWatcher(session, Keys(state.prefix))
    try:
        for service in services:
            state.services.append(start_process(service))
            state.save(home)
        names = [*wait_also, *(service.name for service in services)]
        missing = set(names)
        while missing and time.monotonic() < deadline:
            missing = watcher.wait_for(names, min(0.2, max(0.0, deadline - time.monotonic())))
            exited = [s.name for s in state.services if s.process() is None and s.name in missing]
            if exited:
                return "exited during start-up", exited
    finally:
        watcher.close()
    if missing:
        return "no liveliness token within the time allowed", sorted(missing)
    return None


def _abort_up(state: LabState, home: Path, why: str, culprits: list[str],
              to_stop: Sequence[RunningService], *, keep_state: bool = False) -> int:
    print(f"fixlab up failed: {', '.join(culprits)}: {why}", file=sys.stderr)
    for service in state.services:
        if service.name in culprits:
            print(f"--- last lines of {service.log_path}:\n{tail(service.log_path)}",
                  file=sys.stderr)
    outcome = stop_processes(list(reversed(to_stop)))
    if keep_state:
        state.services = [s for s in state.services if s not in to_stop]
        state.save(home)
    else:
        LabState.path(home).unlink(missing_ok=True)
    print("stopped: " + ", ".join(f"{n} {o}" for n, o in outcome.items()), file=sys.stderr)
    return 1


def down(home: Path, grace_s: float = STOP_GRACE_S) -> int:
    """`fixlab down`: stop every service the lab started, last first; the exit code."""
    state = LabState.load(home)
    if state is None or not state.running():
        LabState.path(home).unlink(missing_ok=True)
        print("the lab is not up: nothing to stop")
        return 0
    # The router last: a service stopping flushes what it still has to say through it.
    outcome = stop_processes([s for s in state.services if s.name != "router"], grace_s=grace_s)
    outcome |= stop_processes([s for s in state.services if s.name == "router"],
                              grace_s=grace_s)
    LabState.path(home).unlink(missing_ok=True)
    for name, how in outcome.items():
        print(f"  {name:<16} {how}")
    print("lab down")
    return 0
