"""The secure lab without a network: certificates, the router's rules, the secure and plain
plans of compose.yaml, the container user, and the replays that must not reach the live lab."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID

from protocol.codec import encode
from protocol.keys import KEY_TABLE, Keys
from protocol.messages import ArcSetpoint, RecordEnvelope, SessionInfo, TargetPose
from services import lab, security
from services.recorder.store import SessionWriter
from services.replay import ReplayRefused, check_target, plan_replay
from tests.conftest import REPO, fixlab

KEYS = Keys()
COMPOSE = REPO / "compose.yaml"


def test_certs_one_per_identity_signed_by_the_lab_ca(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    written = security.make_certs(out, hosts=["lab.example", "10.0.0.7"])
    assert len(written) == 2 + 2 * len(security.IDENTITIES)
    ca = x509.load_pem_x509_certificate((out / "ca.crt").read_bytes())
    for name in security.IDENTITIES:
        identity = security.Identity.in_folder(out, name)
        assert identity.missing() == []
        assert security.common_name(identity.cert) == name
        assert identity.key.stat().st_mode & 0o777 == 0o600
        cert = x509.load_pem_x509_certificate(identity.cert.read_bytes())
        cert.verify_directly_issued_by(ca)
        usages = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in usages
    assert (out / "ca.key").stat().st_mode & 0o777 == 0o600
    router = x509.load_pem_x509_certificate((out / "router.crt").read_bytes())
    sans = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(ip) for ip in sans.get_values_for_type(x509.IPAddress)} == {"127.0.0.1",
                                                                           "10.0.0.7"}
    assert set(sans.get_values_for_type(x509.DNSName)) == {"localhost", "router", "lab.example"}
    assert ExtendedKeyUsageOID.SERVER_AUTH in router.extensions.get_extension_for_class(
        x509.ExtendedKeyUsage).value

    before = (out / "world.key").read_bytes()
    with pytest.raises(security.CertError, match="--force"):
        security.make_certs(out)
    assert (out / "world.key").read_bytes() == before  # nothing overwritten
    security.make_certs(out, force=True)
    assert (out / "world.key").read_bytes() != before


def test_fixlab_certs_command(tmp_path: Path) -> None:
    home = tmp_path / "home"
    made = fixlab("certs", "--hosts", "lab.example", home=home, timeout_s=60)
    assert made.returncode == 0, made.stderr
    assert (home / "certs" / "admin.crt").is_file() and "lab.example" in made.stdout
    again = fixlab("certs", home=home, timeout_s=60)
    assert again.returncode == 1 and "--force" in again.stderr
    other = fixlab("certs", "--out", str(tmp_path / "other"), home=home, timeout_s=60)
    assert other.returncode == 0 and (tmp_path / "other" / "router.key").is_file()


def test_every_key_has_an_owner() -> None:
    assert security.unowned_keys() == []
    assert set(security.KEY_OWNERS) <= {spec.name for spec in KEY_TABLE}
    assert set(security.KEY_OWNERS.values()) <= set(security.IDENTITIES)


def _allowed(acl: dict[str, object], identity: str, message: str, flow: str) -> set[str]:
    """The key expressions `identity` is allowed `message` on, in `flow`."""
    rules = {r["id"]: r for r in acl["rules"]}  # type: ignore[attr-defined]
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}  # type: ignore[attr-defined]
    keys: set[str] = set()
    for policy in acl["policies"]:  # type: ignore[attr-defined]
        if any(identity in subjects[s] for s in policy["subjects"]):
            for rule_id in policy["rules"]:
                rule = rules[rule_id]
                if message in rule["messages"] and flow in rule["flows"]:
                    keys |= set(rule["key_exprs"])
    return keys


def test_only_the_owners_may_command() -> None:
    acl = security.access_control("fixlab")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    expected = {
        KEYS.world_cmd_pan: {"head-controller"}, KEYS.world_cmd_zoom: {"head-controller"},
        KEYS.world_cmd_arc: {"target-robot"}, KEYS.world_encoder: {"world"},
        KEYS.world_field: {"world"}, KEYS.world_truth: {"world"},
        KEYS.world_events: {"world"}, KEYS.world_status: {"world"},
        KEYS.vision_error: {"vision"},
    }
    for key, owners in expected.items():
        may = {i for i in security.IDENTITIES if key in _allowed(acl, i, "put", "ingress")}
        assert may == owners, key
    for key in (KEYS.analysis_load, KEYS.recorder_stop, KEYS.recorder_start,
                KEYS.target_motion, KEYS.zoom_auto):
        may = {i for i in security.IDENTITIES if key in _allowed(acl, i, "query", "ingress")}
        assert may == {"admin"}, key
    # The zoom controller zooms through the head, and commands nothing else.
    assert {i for i in security.IDENTITIES
            if KEYS.head_zoom in _allowed(acl, i, "query", "ingress")} == {
        "admin", "zoom-controller"}
    assert _allowed(acl, "zoom-controller", "put", "ingress") == {KEYS.zoom_status}
    for key in (KEYS.analysis_bounds, KEYS.recorder_sessions, KEYS.config_all):
        assert all(key in _allowed(acl, i, "query", "ingress") for i in security.IDENTITIES)
    # Each service may declare only its own liveliness token.
    for name in security.SERVICES:
        assert _allowed(acl, name, "liveliness_token", "ingress") == {KEYS.alive(name)}
    # A certificate of the lab CA with a name the rules do not know gets nothing.
    assert _allowed(acl, "intruder", "put", "ingress") == set()
    # No wildcard in anyone's publish rights on the live prefix.
    for identity in security.IDENTITIES:
        for key in _allowed(acl, identity, "put", "ingress"):
            assert "*" not in key or key.startswith("fixlab-replay/"), (identity, key)


def test_the_secure_plan_keeps_tls_and_the_plain_plan_drops_it(tmp_path: Path) -> None:
    compose = lab.load_compose(COMPOSE)
    certs = tmp_path / "certs"
    secure = lab.plan_local_services(compose, home=tmp_path, certs=certs,
                                     router_endpoint="tls/127.0.0.1:17002")
    for service in secure:
        joined = " ".join(service.argv)
        assert f"--tls-dir {certs}" in joined and "/run/secrets" not in joined, joined
        assert "tcp/" not in joined and "tls/127.0.0.1:17002" in joined
    plain = lab.plan_local_services(compose, home=tmp_path,
                                    router_endpoint="tcp/127.0.0.1:17003")
    for service in plain:
        joined = " ".join(service.argv)
        assert "--tls-dir" not in joined and "tls/" not in joined, joined
        assert "tcp/127.0.0.1:17003" in joined
    no_tls = {"services": {"router": {"command": ["fixlab", "service", "router", "--listen",
                                                  "tcp/0.0.0.0:7447"]}}}
    with pytest.raises(lab.LabError, match="--tls-dir"):
        lab.plan_local_services(no_tls, home=tmp_path, certs=certs)


def test_compose_is_tls_only_with_each_service_given_only_its_own_key() -> None:
    data = yaml.safe_load(COMPOSE.read_text())
    for name, spec in lab.lab_services(data).items():
        command = spec["command"]
        assert command[command.index("--tls-dir") + 1] == lab.SECRETS_PATH, name
        assert not any(re.match(r"(tcp|udp)/", str(a)) for a in command), name
        targets = {secret["target"] for secret in spec["secrets"]}
        assert targets == {"ca.crt", f"{name}.crt", f"{name}.key"}, name
        for secret in spec["secrets"]:
            assert data["secrets"][secret["source"]]["file"] == f"./certs/{secret['target']}"
    # Published on the host's loopback only (and over TLS).
    assert all(str(port).startswith("127.0.0.1:") for port in data["services"]["router"]["ports"])


def test_containers_run_as_a_user_that_owns_the_sessions_folder() -> None:
    lines = [line.strip() for line in (REPO / "Dockerfile").read_text().splitlines()]
    users = [line.split()[1] for line in lines if line.startswith("USER ")]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    text = "\n".join(lines)
    assert "chown fixlab:fixlab /data/sessions" in text
    assert "--uid 10001" in text and users[-1].startswith("10001")


def _session(path: Path) -> Path:
    info = SessionInfo(name=path.stem, path=str(path), experiment={"kind": "test"},
                       started_at="2026-12-16T00:00:00Z", state="recording")
    writer = SessionWriter(path, KEYS, info)
    for i in range(5):
        arc = ArcSetpoint(stamp_s=i * 0.02, seq=i, arc_deg=0.1 * i, radius_m=1.34)
        writer.write(KEYS.world_cmd_arc, encode(arc), RecordEnvelope(
            received_s=10 + i * 0.02, sender_stamp_s=arc.stamp_s, sender_seq=i))
        pose = TargetPose(stamp_s=i * 0.02, seq=i, target_deg=0.1 * i, radius_m=1.34)
        writer.write(KEYS.target_pose, encode(pose), RecordEnvelope(
            received_s=10 + i * 0.02, sender_stamp_s=pose.stamp_s, sender_seq=i))
    writer.close(info)
    return path


def test_replays_never_reach_the_live_lab_by_accident(tmp_path: Path) -> None:
    path = _session(tmp_path / "s.mcap")
    with pytest.raises(ReplayRefused, match="--live"):
        plan_replay(path, prefix="fixlab", topics=["world/cmd/arc"], live_prefix="fixlab")
    with pytest.raises(ReplayRefused, match=r"world/cmd/arc.*--allow-commands"):
        plan_replay(path, prefix="fixlab", live=True, live_prefix="fixlab")
    assert len(plan_replay(path, prefix="fixlab", topics=["target/pose"], live=True,
                           live_prefix="fixlab").messages) == 5
    assert len(plan_replay(path, prefix="fixlab", live=True, allow_commands=True,
                           live_prefix="fixlab").messages) == 10
    assert len(plan_replay(path, prefix="fixlab-replay", live_prefix="fixlab").messages) == 10
    for name in ("vision/error", "world/encoder", "world/cmd/pan", "world/@field"):
        with pytest.raises(ReplayRefused):
            check_target(KEYS, [f"fixlab/{name}"], "fixlab", live_prefix="fixlab", live=True,
                         allow_commands=False)


def test_fixlab_replay_refuses_before_it_connects(tmp_path: Path) -> None:
    home = tmp_path / "home"
    path = _session(tmp_path / "s.mcap")
    # The command of the issue: no lab is up, so a replay that got past the check would say
    # "no router"; it is refused first.
    forged = fixlab("replay", str(path), "--topics", "world/cmd/arc", "--to-prefix", "fixlab",
                    "--connect", "tcp/127.0.0.1:9", home=home, timeout_s=60)
    assert forged.returncode == 2, forged.stderr
    assert "refused" in forged.stderr and "--live" in forged.stderr
    live = fixlab("replay", str(path), "--live", "--connect", "tcp/127.0.0.1:9", home=home,
                  timeout_s=60)
    assert live.returncode == 2 and "--allow-commands" in live.stderr, live.stderr
    allowed = fixlab("replay", str(path), "--live", "--topics", "target/pose", "--connect",
                     "tcp/127.0.0.1:9", home=home, timeout_s=60)
    assert allowed.returncode == 1 and "no router" in allowed.stderr, allowed.stderr


def test_zenoh_config_refuses_plain_endpoints_with_tls(tmp_path: Path) -> None:
    from protocol.config import ServiceConfig
    from services.runner import zenoh_config

    security.make_certs(tmp_path)
    config = ServiceConfig(connect=("tcp/127.0.0.1:7447",), tls_dir=str(tmp_path))
    with pytest.raises(security.CertError, match="tls/"):
        zenoh_config(config, "client", "world")
    missing = ServiceConfig(connect=("tls/127.0.0.1:7447",), tls_dir=str(tmp_path / "none"))
    with pytest.raises(security.CertError, match="fixlab certs"):
        zenoh_config(missing, "client", "world")
