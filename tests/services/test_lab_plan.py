"""compose.yaml is valid, and `fixlab up` can run every command in it."""

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from compose_spec import PyCompose

from services import lab
from services.cli import build_parser, service_modules
from tests.conftest import REPO

COMPOSE = REPO / "compose.yaml"


def test_compose_file_is_valid_against_the_compose_spec() -> None:
    compose = PyCompose.from_yaml(COMPOSE.read_text())  # strict: unknown keys are errors
    compose.validate()
    data = yaml.safe_load(COMPOSE.read_text())
    for name, spec in data["services"].items():
        for volume in spec.get("volumes", []):
            assert volume.split(":")[0] in data["volumes"], f"{name}: undeclared volume {volume}"


@pytest.mark.skipif(shutil.which("docker-compose") is None,
                    reason="Debian's docker-compose is not installed (apt-get install "
                           "docker-compose)")
def test_docker_compose_config_accepts_the_file() -> None:
    subprocess.run(["docker-compose", "-f", str(COMPOSE), "config", "-q"], check=True)


def test_compose_has_sessions_volume_and_tls_router_endpoints() -> None:
    data = yaml.safe_load(COMPOSE.read_text())
    services = lab.lab_services(data)
    assert "sessions" in data["volumes"]
    router = services["router"]["command"]
    assert router[router.index("--listen") + 1] == "tls/0.0.0.0:7447"
    for name, spec in services.items():
        if name != "router":
            assert "tls/router:7447" in spec["command"], name
        assert spec["build"] == "."


def test_plan_runs_every_compose_command_locally(tmp_path: Path) -> None:
    plan = lab.plan_local_services(lab.load_compose(COMPOSE), home=tmp_path,
                                   router_endpoint="tcp/127.0.0.1:17001")
    assert plan[0].name == "router"
    assert {s.name for s in plan} == set(lab.lab_services(yaml.safe_load(COMPOSE.read_text())))
    modules = service_modules()
    for service in plan:
        assert service.argv[:3] == (sys.executable, "-m", "services.cli")
        args = build_parser().parse_args(service.argv[3:])
        assert args.command == "service" and args.name == service.name
        modules[service.name].parser().parse_args(args.service_args)  # exits on a bad flag
        joined = " ".join(service.argv)
        assert "router:" not in joined and "0.0.0.0" not in joined
        assert "tcp/127.0.0.1:17001" in joined
        assert service.log_path == str(tmp_path / "logs" / f"{service.name}.log")


def _compose(**services: dict[str, Any]) -> dict[str, Any]:
    router = {"image": "eclipse/zenoh", "command": ["-l", "tcp/0.0.0.0:7447"],
              "x-fixlab-local": ["fixlab", "service", "router"]}
    return {"services": {"router": router, **services}}


def test_plan_rewrites_hosts_volumes_and_environment(tmp_path: Path) -> None:
    compose = _compose(rec={
        "command": ["fixlab", "service", "recorder", "--connect", "tcp/router:7447",
                    "--out", "/data/sessions/today", "--peer", "tcp/rec:9000",
                    "--other", "tcp/lab.example:7447"],
        "environment": ["A=1", "DIR=/data/sessions"],
        "volumes": ["sessions:/data/sessions"],
        "depends_on": ["router"],
    })
    plan = lab.plan_local_services(compose, home=tmp_path, router_endpoint="tcp/127.0.0.1:9999")
    router, rec = plan
    assert router.argv[3:] == ("service", "router", "-l", "tcp/127.0.0.1:9999")
    assert rec.argv[3:] == ("service", "recorder", "--connect", "tcp/127.0.0.1:9999",
                            "--out", f"{tmp_path}/sessions/today", "--peer", "tcp/127.0.0.1:9000",
                            "--other", "tcp/lab.example:7447")
    assert rec.environment == {"A": "1", "DIR": f"{tmp_path}/sessions"}


def test_plan_orders_by_depends_on(tmp_path: Path) -> None:
    compose = _compose(
        b={"command": ["fixlab", "service", "b"], "depends_on": ["a"]},
        a={"command": ["fixlab", "service", "a"], "depends_on": ["router"]},
    )
    names = [s.name for s in lab.plan_local_services(compose, home=tmp_path)]
    assert names == ["router", "a", "b"]


@pytest.mark.parametrize("extra, words", [
    ({"x": {"command": ["zenohd"]}}, "runs fixlab commands"),
    ({"x": {"image": "fixlab"}}, "a list `command`"),
    ({"x": {"command": ["fixlab"], "depends_on": ["y"]}}, "unknown service y"),
    ({"x": {"command": ["fixlab"], "depends_on": ["x"]}}, "cycle"),
    ({"x": {"command": ["fixlab"], "volumes": ["/a"]}}, "NAME:/path"),
])
def test_plan_refuses_what_cannot_run_locally(tmp_path: Path, extra: dict[str, Any],
                                              words: str) -> None:
    with pytest.raises(lab.LabError, match=words):
        lab.plan_local_services(_compose(**extra), home=tmp_path)


def test_unreadable_compose_files(tmp_path: Path) -> None:
    with pytest.raises(lab.LabError, match="cannot read"):
        lab.load_compose(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("services: [1, 2\n")
    with pytest.raises(lab.LabError, match="not valid YAML"):
        lab.load_compose(bad)
    bad.write_text("volumes: {}\n")
    with pytest.raises(lab.LabError, match="no `services`"):
        lab.load_compose(bad)


def test_a_plain_lab_links_the_loop_directly_unless_told_not_to(tmp_path: Path) -> None:
    compose = lab.load_compose(COMPOSE)
    for peer_links in (True, False):
        plan = lab.plan_local_services(compose, home=tmp_path, peer_links=peer_links)
        listening = {s.name for s in plan if s.name != "router" and "--listen" in s.argv}
        assert listening == (set(lab.PEER_LINKED) if peer_links else set())
        for service in plan:
            if service.name in listening:
                assert service.argv[service.argv.index("--listen") + 1] == lab.PEER_LISTEN
