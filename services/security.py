"""The secure lab: its certificates, the TLS settings of every link, and the router's rules.

- `make_certs` writes a lab CA and one certificate per identity (each service, and `admin`
  for the command line), common name = the identity; the router's carries the addresses
  clients dial (127.0.0.1, localhost, `router` in compose).
- `tls_settings` is the `transport/link/tls` block of one identity: mutual TLS, so the
  router knows each client by its certificate and a client without the lab CA is refused.
- `access_control` is the router's `access_control` block, built from the key table
  (protocol/keys.py) and `KEY_OWNERS`: default deny; only a key's owner may publish on it
  or answer its queries; commands (queryables that change the lab) only from `admin`;
  every lab identity may read. Subjects are matched by certificate common name.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from protocol.keys import ADMIN as ADMIN  # (re-exported: the command line's identity)
from protocol.keys import EVERY_SERVICE, KEY_TABLE, REPLAY_PREFIX, Keys
from services.home import fixlab_home

ROUTER: Final = "router"
# Every identity the lab's CA signs: the services compose.yaml runs, and the CLI's.
SERVICES: Final = ("router", "world", "target-robot", "vision", "head-controller",
                   "recorder", "analysis", "zoom-controller")
IDENTITIES: Final = (*SERVICES, ADMIN)
CA_NAME: Final = "ca"
# Names a client may dial the router by: loopback, and its compose host name.
ROUTER_HOSTS: Final = ("127.0.0.1", "localhost", "router")
CERT_DAYS: Final = 825

# Who may publish on each `pub` key of the key table, serve each queryable, or hold each
# token: its publisher in protocol/keys.py (rows of every service are covered per identity).
KEY_OWNERS: Final[Mapping[str, str]] = {spec.name: spec.publisher for spec in KEY_TABLE
                                        if spec.publisher != EVERY_SERVICE}
# Queryables that only answer; any lab identity may ask them. Every other queryable changes
# the lab, and only `admin` may query it.
READ_ONLY_QUERIES: Final = frozenset({"analysis_bounds", "analysis_zoom", "analysis_model",
                                      "recorder_sessions"})
# Keys per-identity rules do not cover (built from the prefix, not from a table row).
_NOT_OWNED: Final = frozenset(spec.name for spec in KEY_TABLE if spec.publisher == EVERY_SERVICE)


class CertError(RuntimeError):
    """A certificate folder that cannot be made or used as asked (the CLI says so, exit 1)."""


def default_certs_dir() -> Path:
    """$FIXLAB_HOME/certs."""
    return fixlab_home() / "certs"


# --- certificates --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Identity:
    """The files one identity connects with: the lab CA, its certificate and its key."""

    name: str
    ca: Path
    cert: Path
    key: Path

    @classmethod
    def in_folder(cls, folder: Path, name: str) -> Identity:
        """The identity `name` as `fixlab certs` writes it: ca.crt, NAME.crt, NAME.key."""
        return cls(name=name, ca=folder / f"{CA_NAME}.crt", cert=folder / f"{name}.crt",
                   key=folder / f"{name}.key")

    def missing(self) -> list[Path]:
        return [p for p in (self.ca, self.cert, self.key) if not p.is_file()]


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write a file that is `mode` from its first byte (a key is never readable by others)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as out:
        out.write(data)
    os.chmod(path, mode)  # O_CREAT's mode is masked by the umask, and unused on an old file


def make_certs(out: Path, *, hosts: Sequence[str] = (), force: bool = False,
               identities: Iterable[str] = IDENTITIES, days: int = CERT_DAYS) -> list[Path]:
    """Write a lab CA and one certificate and key per identity into `out`; the written paths.

    Keys are mode 0600. An existing folder with any of these files is refused unless
    `force` (a new CA makes every certificate signed by the old one useless).
    """
    names = list(identities)
    planned = [out / f"{CA_NAME}.crt", out / f"{CA_NAME}.key"]
    for name in names:
        planned += [out / f"{name}.crt", out / f"{name}.key"]
    existing = [p for p in planned if p.exists()]
    if existing and not force:
        shown = ", ".join(p.name for p in existing[:3]) + (", ..." if len(existing) > 3 else "")
        raise CertError(f"{out} already holds certificates ({shown}); give --force to replace "
                        "them (every running lab service then needs the new ones)")
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "fixlab"),
                         x509.NameAttribute(NameOID.COMMON_NAME, "fixlab lab CA")])
    ca_cert = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()),
                       critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    written = []
    _write(planned[0], ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
    _write(planned[1], _key_pem(ca_key), 0o600)
    written += planned[:2]
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        # Every identity is a TLS client of the router; the router is also the server.
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
        sans: list[x509.GeneralName] = [x509.DNSName(name)]
        if name == ROUTER:
            usages.append(ExtendedKeyUsageOID.SERVER_AUTH)
            sans = [_san(h) for h in dict.fromkeys((*ROUTER_HOSTS, *hosts))]
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "fixlab"),
                                     x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        crt, pem = out / f"{name}.crt", out / f"{name}.key"
        _write(crt, cert.public_bytes(serialization.Encoding.PEM), 0o644)
        _write(pem, _key_pem(key), 0o600)
        written += [crt, pem]
    return written


def give_service_keys(out: Path, uid: int) -> None:
    """Make the services' keys and certificates `uid`'s (the user compose's containers run
    as reads its secrets with the host's owner and mode); admin's and the CA's stay put."""
    for name in SERVICES:
        for path in (out / f"{name}.crt", out / f"{name}.key"):
            os.chown(path, uid, -1)


def common_name(cert_path: Path) -> str:
    """The common name of a PEM certificate."""
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


# --- Zenoh settings ------------------------------------------------------------------------


def tls_settings(identity: Identity, *, listen: bool) -> dict[str, Any]:
    """The `transport/link/tls` block: mutual TLS with this identity's certificate.

    A router (`listen`) presents its certificate to clients and asks each for theirs; a
    client checks the router's against the lab CA (and its name against the address dialed).
    """
    missing = identity.missing()
    if missing:
        raise CertError(f"no certificate for {identity.name}: missing "
                        + ", ".join(str(p) for p in missing) + " (make them with `fixlab certs`)")
    # (an expired certificate ends its links, not only new connections)
    block: dict[str, Any] = {"root_ca_certificate": str(identity.ca), "enable_mtls": True,
                             "close_link_on_expiration": True}
    if listen:
        block |= {"listen_private_key": str(identity.key),
                  "listen_certificate": str(identity.cert)}
    else:
        block |= {"connect_private_key": str(identity.key),
                  "connect_certificate": str(identity.cert)}
    return block


@dataclass(frozen=True, slots=True)
class Rule:
    """One allow rule of the router: these messages, these flows, these keys."""

    id: str
    messages: tuple[str, ...]
    flows: tuple[str, ...]
    key_exprs: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "messages": list(self.messages), "flows": list(self.flows),
                "permission": "allow", "key_exprs": list(self.key_exprs)}


_PLACEHOLDER: Final = re.compile(r"<[^>]*>")


def _key_expr(prefix: str, suffix: str) -> str:
    """A key table row as a key expression (`recorder/client/<id>` -> `recorder/client/*`)."""
    return f"{prefix}/{_PLACEHOLDER.sub('*', suffix)}"


def unowned_keys() -> list[str]:
    """Rows of the key table nobody may publish or serve (KEY_OWNERS lacks them): the router
    denies them, and says so."""
    return sorted({spec.name for spec in KEY_TABLE} - set(KEY_OWNERS) - _NOT_OWNED)


def identity_rules(prefix: str) -> dict[str, list[Rule]]:
    """Identity -> the rules that apply to it (beyond the read rules every identity has)."""
    keys = Keys(prefix)
    rows = [spec for spec in KEY_TABLE if spec.name in KEY_OWNERS]
    rules: dict[str, list[Rule]] = {name: [] for name in IDENTITIES}
    for identity in IDENTITIES:
        mine = [spec for spec in rows if KEY_OWNERS[spec.name] == identity]
        published = [_key_expr(prefix, s.suffix) for s in mine if s.kind == "pub"]
        served = [_key_expr(prefix, s.suffix) for s in mine if s.kind == "queryable"]
        tokens = [_key_expr(prefix, s.suffix) for s in mine if s.kind == "liveliness"]
        own = rules[identity]
        if published:
            own.append(Rule(f"{identity}-publishes", ("put", "delete"), ("ingress",),
                            tuple(published)))
        if tokens:
            own.append(Rule(f"{identity}-tokens", ("liveliness_token",), ("ingress",),
                            tuple(tokens)))
        # Each service answers its own config/<name> and declares its own liveliness token.
        if identity != ADMIN:
            served.append(keys.config(identity))
            own.append(Rule(f"{identity}-alive", ("liveliness_token",), ("ingress",),
                            (keys.alive(identity),)))
        if served:
            own.append(Rule(f"{identity}-serves", ("declare_queryable", "reply"), ("ingress",),
                            tuple(served)))
    commands = [_key_expr(prefix, spec.suffix) for spec in rows
                if spec.kind == "queryable" and spec.name not in READ_ONLY_QUERIES]
    rules[ADMIN].append(Rule("admin-commands", ("query",), ("ingress",), tuple(commands)))
    # The zoom controller zooms through the head, as a run does (and commands nothing else).
    rules["zoom-controller"].append(Rule("zoom-controller-zooms", ("query",), ("ingress",),
                                         (keys.head_zoom,)))
    # The CLI replays sessions under the replay prefix (never the live one unless --live,
    # which the rules above then still limit to what admin may send).
    rules[ADMIN].append(Rule("admin-replays", ("put", "delete"), ("ingress",),
                             (f"{REPLAY_PREFIX}/**", f"{REPLAY_PREFIX}/world/@field")))
    return rules


def read_rule(prefix: str) -> Rule:
    """What every lab identity may do: subscribe, query what only answers, watch liveliness,
    and be sent anything under the lab's prefixes (a reply reaches only who asked, a query
    only who may serve it)."""
    keys = Keys(prefix)
    lab = (keys.all, keys.world_field, f"{REPLAY_PREFIX}/**", f"{REPLAY_PREFIX}/world/@field")
    return Rule("lab-reads", ("declare_subscriber", "declare_liveliness_subscriber",
                              "liveliness_query"), ("ingress",), lab)


def _queries_that_answer(prefix: str) -> Rule:
    asks = [_key_expr(prefix, spec.suffix) for spec in KEY_TABLE
            if spec.name in READ_ONLY_QUERIES or spec.name == "config"]
    return Rule("lab-asks", ("query",), ("ingress",), tuple(asks))


def _delivered(prefix: str) -> Rule:
    keys = Keys(prefix)
    lab = (keys.all, keys.world_field, f"{REPLAY_PREFIX}/**", f"{REPLAY_PREFIX}/world/@field")
    return Rule("lab-delivered", ("put", "delete", "query", "reply", "declare_subscriber",
                                  "declare_queryable", "liveliness_token"), ("egress",), lab)


def access_control(prefix: str) -> dict[str, Any]:
    """The router's `access_control` block for a lab under `prefix`."""
    per_identity = identity_rules(prefix)
    shared = [read_rule(prefix), _queries_that_answer(prefix), _delivered(prefix)]
    rules = [r.to_json() for r in shared]
    policies = [{"rules": [r.id for r in shared], "subjects": [f"cn-{n}" for n in IDENTITIES]}]
    for identity, own in per_identity.items():
        rules += [r.to_json() for r in own]
        if own:
            policies.append({"rules": [r.id for r in own], "subjects": [f"cn-{identity}"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": f"cn-{n}", "cert_common_names": [n]} for n in IDENTITIES],
        "policies": policies,
    }
