"""`fixlab up / status / bounds / zoom / down` as a user runs them, on a free loopback port."""

from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from services import lab
from services.client import open_client
from tests.conftest import REPO, StartService, fixlab, fixlab_processes, lab_down

pytestmark = pytest.mark.e2e


@pytest.fixture
def home(fixlab_home: Path, endpoint: str) -> Iterator[Path]:
    yield fixlab_home
    lab_down(fixlab_home, endpoint)  # whatever a failed test left up


def test_up_status_query_down(home: Path, endpoint: str) -> None:
    up = fixlab("up", "--router-endpoint", endpoint, home=home)
    assert up.returncode == 0, up.stdout + up.stderr
    services = list(lab.lab_services(yaml.safe_load((REPO / "compose.yaml").read_text())))
    assert f"{len(services)} services alive" in up.stdout
    assert (home / "logs" / "router.log").exists() and (home / "logs" / "analysis.log").exists()
    assert (home / "sessions").is_dir()  # the compose volume, as a local folder

    again = fixlab("up", "--router-endpoint", endpoint, home=home)
    assert again.returncode == 0 and "already up" in again.stdout

    status = fixlab("status", home=home)
    assert status.returncode == 0, status.stdout
    assert f"{len(services)} of {len(services)} services alive" in status.stdout

    bounds = fixlab("bounds", "--focal-mm", "24.5", "--freq-hz", "1", home=home)
    assert bounds.returncode == 0, bounds.stderr
    assert "from the running lab at " + endpoint in bounds.stdout
    assert "10.558 deg" in bounds.stdout
    zoom = fixlab("zoom", "--amplitude-deg", "5", "--freq-hz", "1", "--json", home=home)
    assert zoom.returncode == 0 and '"focal_mm"' in zoom.stdout
    bad = fixlab("bounds", "--focal-mm", "500", "--freq-hz", "1", home=home)
    assert bad.returncode == 2 and "focal_mm" in bad.stderr and "[12.5, 125]" in bad.stderr

    down = fixlab("down", home=home)
    assert down.returncode == 0, down.stderr
    for name in services:
        assert f"{name:<16} stopped" in down.stdout
    assert fixlab_processes(endpoint) == []

    gone = fixlab("status", "--connect", endpoint, home=home)
    assert gone.returncode == 1 and "the lab is down" in gone.stdout
    nothing = fixlab("down", home=home)
    assert nothing.returncode == 0 and "not up" in nothing.stdout
    local = fixlab("bounds", "--focal-mm", "24.5", "--freq-hz", "1", "--connect", endpoint,
                   home=home)
    assert local.returncode == 0 and "computed locally" in local.stdout
    assert "10.558 deg" in local.stdout


def test_up_names_the_service_that_failed_and_stops_the_rest(
    home: Path, endpoint: str, tmp_path: Path
) -> None:
    compose = tmp_path / "compose.yaml"
    compose.write_text(f"""
services:
  router:
    image: eclipse/zenoh
    command: ["--listen", "tcp/0.0.0.0:7447"]
    x-fixlab-local: ["fixlab", "service", "router"]
  analysis:
    image: fixlab
    command: ["fixlab", "service", "analysis", "--connect", "tcp/router:7447",
              "--config", "{tmp_path}/missing.toml"]
""")
    up = fixlab("up", "--compose", str(compose), "--router-endpoint", endpoint, home=home)
    assert up.returncode == 1
    assert "analysis: exited during start-up" in up.stderr
    assert "cannot read config" in up.stderr  # the service's own log, shown
    assert "router stopped" in up.stderr
    assert fixlab_processes(endpoint) == []
    assert not (home / "lab.json").exists()


def test_up_refuses_a_port_someone_else_serves(home: Path, endpoint: str,
                                               start_service: StartService) -> None:
    other = start_service("router", "--listen", endpoint)
    open_client(endpoint, timeout_s=15).close()
    up = fixlab("up", "--router-endpoint", endpoint, home=home)
    assert up.returncode == 1 and "already answers" in up.stderr
    assert other.stop() == 0
