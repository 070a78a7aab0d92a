"""Access control: the daemon on zenoh TLS with mutual certificates and the shipped ACL.

The daemon runs as a subprocess (NDI emulator over TCP, emulated USB probe) with
systemd/zenoh-tls-acl.json5, only its /etc/seedloc/tls/ paths and listen endpoint substituted; the CA and
every certificate are made here. Real zenoh sessions over TLS then play the roles: `operator` commands,
`viewer` watches, and clients with an unlisted CN, a certificate from another CA, no certificate, or
plain TCP get nothing.

What zenoh 1.10 does with a denied command (measured here): the query ends at once with no reply at all,
neither an answer nor an error reply; it does not wait for its timeout.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from seedloc.service.recording import read_recording
from testkit.processes import ndi_emulator, spawn_daemon, wait_ready
from tests.hil.support import SCENE, free_port, stop, wait_for, wait_port, write_config

EXAMPLE = Path(__file__).resolve().parents[2] / "systemd" / "zenoh-tls-acl.json5"
EXAMPLE_TLS_DIR = '"/etc/seedloc/tls/'  # the quoted values, not the comments
EXAMPLE_LISTEN = "tls/0.0.0.0:7447"
NODE = "acl"
PREFIX = f"seedloc/{NODE}"
QUERY_TIMEOUT_S = 10.0
SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


# ----- certificates --------------------------------------------------------------------------------------
class Authority:
    """A CA that signs leaf certificates, written as <stem>.pem and <stem>.key (PKCS#8, mode 0600)."""

    def __init__(self, cn: str) -> None:
        self.key = ec.generate_private_key(ec.SECP256R1())
        self.name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])
        signs = dict.fromkeys(
            (
                "content_commitment",
                "key_encipherment",
                "data_encipherment",
                "key_agreement",
                "encipher_only",
                "decipher_only",
            ),
            False,
        )
        usage = x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, **signs)
        self.cert = (
            self._builder(self.name, self.key.public_key())
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(usage, critical=True)
            .sign(self.key, hashes.SHA256())
        )

    def _builder(self, subject: x509.Name, public_key: Any) -> x509.CertificateBuilder:
        now = datetime.datetime.now(datetime.UTC)
        return (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(self.name)
            .public_key(public_key)
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=1))
        )

    def write_ca(self, path: Path) -> Path:
        path.write_bytes(self.cert.public_bytes(serialization.Encoding.PEM))
        return path

    def issue(self, cn: str, folder: Path, stem: str, server: bool = False) -> tuple[Path, Path]:
        """A leaf certificate with CN = cn: a server one names 127.0.0.1 and localhost, which the clients
        check (zenoh's verify_name_on_connect is on by default)."""
        key = ec.generate_private_key(ec.SECP256R1())
        usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
        b = (
            self._builder(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]), key.public_key())
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        )
        if server:
            san = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            b = b.add_extension(x509.SubjectAlternativeName(san), critical=False)
        cert_path, key_path = folder / f"{stem}.pem", folder / f"{stem}.key"
        cert_path.write_bytes(b.sign(self.key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM))
        key_path.write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            )
        )
        key_path.chmod(0o600)
        return cert_path, key_path


def daemon_zenoh_config(tls_dir: Path, endpoint: str) -> str:
    """The shipped example with this test's certificate folder and endpoint, nothing else changed."""
    text = EXAMPLE.read_text()
    assert text.count(EXAMPLE_LISTEN) == 1 and text.count(EXAMPLE_TLS_DIR) == 3
    return text.replace(EXAMPLE_TLS_DIR, f'"{tls_dir}/').replace(EXAMPLE_LISTEN, endpoint)


def client_config(endpoint: str, tls: dict[str, Any] | None) -> zenoh.Config:
    d: dict[str, Any] = {
        "mode": "peer",
        "connect": {"endpoints": [endpoint]},
        "listen": {"endpoints": []},
        "scouting": SCOUTING,
    }
    if tls is not None:
        d["transport"] = {"link": {"tls": tls}}
    return zenoh.Config.from_json5(json.dumps(d))


def mtls(ca: Path, cert: Path | None = None, key: Path | None = None) -> dict[str, Any]:
    tls: dict[str, Any] = {"root_ca_certificate": str(ca)}
    if cert is not None and key is not None:
        tls.update(enable_mtls=True, connect_certificate=str(cert), connect_private_key=str(key))
    return tls


# ----- the daemon -----------------------------------------------------------------------------------------


def ask(session: zenoh.Session, key: str, payload: Any = None) -> tuple[list[Any], float]:
    """Every reply to one query (ok as dicts, errors as ("error", message)) and how long it took."""
    body = payload if isinstance(payload, bytes | str) else json.dumps(payload or {})
    t0 = time.monotonic()
    out: list[Any] = []
    for r in session.get(key, payload=body, timeout=QUERY_TIMEOUT_S):
        if r.ok is not None:
            out.append(json.loads(r.ok.payload.to_string()))
        else:
            assert r.err is not None
            out.append(("error", json.loads(r.err.payload.to_string())["error"]))
    return out, time.monotonic() - t0


def drain(sub: Any) -> list[dict[str, Any]]:
    out = []
    while (x := sub.try_recv()) is not None:
        out.append(json.loads(x.payload.to_string()))
    return out


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    folder = tmp_path_factory.mktemp("access")
    tls = folder / "tls"  # laid out as /etc/seedloc/tls/ in docs/deploy.md
    tls.mkdir(mode=0o750)
    ca = Authority("seedloc site CA")
    ca.write_ca(tls / "ca.pem")
    ca.issue(f"seedloc-{NODE}", tls, "seedloc", server=True)
    clients = folder / "clients"  # the clients' keys live on the clients, not on the cart
    clients.mkdir()
    certs = {cn: ca.issue(cn, clients, cn) for cn in ("operator", "viewer", "stranger")}
    # The right CN from the wrong CA.
    certs["rogue-operator"] = Authority("rogue CA").issue("operator", clients, "rogue-operator")
    Authority("another CA").write_ca(clients / "other-ca.pem")

    zport, ndi_port = free_port(), free_port()
    endpoint = f"tls/127.0.0.1:{zport}"
    zcfg = folder / "zenoh-tls-acl.json5"
    zcfg.write_text(daemon_zenoh_config(tls, endpoint))
    epoch_ns = time.monotonic_ns() + 1_000_000_000
    cfg = write_config(folder, NODE, {}, ndi_port, epoch_ns)
    procs: list[subprocess.Popen[bytes]] = []
    sessions: list[zenoh.Session] = []
    try:
        with open(folder / "ndi.log", "wb") as f:
            procs.append(ndi_emulator(ndi_port, SCENE, epoch_ns, f))
        wait_port(ndi_port)
        daemon = spawn_daemon(cfg, folder, folder / "daemon.log", "--zenoh-config", str(zcfg))
        procs.append(daemon)
        ready = wait_ready(daemon, folder / "daemon.log")

        def connect(tls_cfg: dict[str, Any] | None, ep: str = endpoint) -> zenoh.Session:
            s = zenoh.open(client_config(ep, tls_cfg))
            sessions.append(s)
            return s

        operator = connect(mtls(tls / "ca.pem", *certs["operator"]))
        viewer = connect(mtls(tls / "ca.pem", *certs["viewer"]))
        for session, key in ((operator, "cmd/status"), (viewer, "status")):  # declarations have arrived
            q = session.declare_querier(f"{PREFIX}/{key}")
            wait_for(lambda q=q: q.matching_status.matching, 10.0, f"{key} announced")
            q.undeclare()
        yield {
            "daemon": daemon,
            "ready": ready,
            "folder": folder,
            "tls": tls,
            "certs": certs,
            "endpoint": endpoint,
            "port": zport,
            "operator": operator,
            "viewer": viewer,
            "connect": connect,
            "acl_text": zcfg.read_text(),
        }
    finally:
        for s in sessions:
            s.close()
        for p in reversed(procs):
            stop(p)


# ----- the shipped file ----------------------------------------------------------------------------------
def test_the_shipped_example_parses_and_is_what_the_daemon_runs(site: dict[str, Any]) -> None:
    example = zenoh.Config.from_file(EXAMPLE)  # zenoh checks keys and ACL names now, files only at open
    tested = zenoh.Config.from_json5(site["acl_text"])
    for key in ("access_control", "scouting", "mode", "transport/link/protocols"):
        assert example.get_json(key) == tested.get_json(key), key
    acl = json.loads(example.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert json.loads(example.get_json("transport/link/protocols")) == ["tls"]
    tls = json.loads(example.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True
    assert {tls[k] for k in ("root_ca_certificate", "listen_certificate", "listen_private_key")} == {
        "/etc/seedloc/tls/ca.pem",
        "/etc/seedloc/tls/seedloc.pem",
        "/etc/seedloc/tls/seedloc.key",
    }
    assert json.loads(tested.get_json("transport/link/tls"))["listen_private_key"] == str(
        site["tls"] / "seedloc.key"
    )
    # Only operators get a rule that lets a query on cmd/* in.
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    rules = {r["id"]: r for r in acl["rules"]}
    cmd_in = {
        rid
        for rid, r in rules.items()
        if "query" in r["messages"] and "ingress" in r["flows"] and any("/cmd/" in k for k in r["key_exprs"])
    }
    assert cmd_in == {"commands"}
    holders = {
        cn for p in acl["policies"] if cmd_in & set(p["rules"]) for s in p["subjects"] for cn in subjects[s]
    }
    assert holders == {"operator"}
    assert all(r["permission"] == "allow" for r in rules.values())
    assert not any("put" in r["messages"] and "ingress" in r["flows"] for r in rules.values())


# ----- the roles -----------------------------------------------------------------------------------------
def test_the_operator_commands_and_commands_are_validated(site: dict[str, Any]) -> None:
    op = site["operator"]
    (st,), _ = ask(op, f"{PREFIX}/cmd/status")
    assert st["schema"] == "seedloc.status/1" and st["state"] == "localizing"
    for verb, payload, needle in [
        ("frobnicate", {}, "unknown command"),
        ("start", {"mode": "localize", "pad": "x" * 5000}, "limit"),
        ("start", {"mode": "dance"}, "mode must be one of"),
    ]:
        replies, _ = ask(op, f"{PREFIX}/cmd/{verb}", payload)
        assert len(replies) == 1 and replies[0][0] == "error" and needle in replies[0][1], (verb, replies)
    replies, _ = ask(op, f"{PREFIX}/cmd/start", {"mode": "tracking"})
    assert replies == [{"ok": True, "state": "tracking"}]
    (st,), _ = ask(op, f"{PREFIX}/status")
    assert st["state"] == "tracking"


def test_the_viewer_watches_but_its_commands_get_no_reply(site: dict[str, Any]) -> None:
    op, viewer = site["operator"], site["viewer"]
    subs = {
        k: viewer.declare_subscriber(f"{PREFIX}/{k}", zenoh.handlers.FifoChannel(1024))
        for k in ("seed", "status", "event")
    }
    seen: dict[str, list[dict[str, Any]]] = {k: [] for k in subs}

    def pump() -> dict[str, list[dict[str, Any]]]:
        for k, sub in subs.items():
            seen[k] += drain(sub)
        return seen

    try:
        wait_for(
            lambda: pump()["status"] and pump()["seed"], 30.0, "seed and status publications at the viewer"
        )
        assert seen["seed"][-1]["schema"] == "seedloc.seed/1" and seen["seed"][-1]["node"] == NODE
        assert seen["status"][-1]["state"] == "tracking"
        alive = [str(r.ok.key_expr) for r in viewer.liveliness().get(f"{PREFIX}/alive", timeout=3) if r.ok]
        assert alive == [f"{PREFIX}/alive"]
        # Read-only queries are allowed.
        (st,), _ = ask(viewer, f"{PREFIX}/status")
        assert st["state"] == "tracking"
        (late,), _ = ask(viewer, f"{PREFIX}/seed")
        assert late["schema"] == "seedloc.seed/1"
        # The cmd/* queryables are not even announced to a viewer (the operator sees them).
        for session, expect in ((viewer, False), (op, True)):
            q = session.declare_querier(f"{PREFIX}/cmd/stop")
            matched = wait_for(lambda q=q, e=expect: q.matching_status.matching == e or None, 5.0, "matching")
            assert matched is True
            q.undeclare()
        # Denied: no reply of any kind, and the query ends by itself rather than at its timeout.
        for verb, payload in [("stop", {}), ("start", {"mode": "localize"}), ("reset", {}), ("status", {})]:
            replies, took_s = ask(viewer, f"{PREFIX}/cmd/{verb}", payload)
            assert replies == [], (verb, replies)
            assert took_s < QUERY_TIMEOUT_S / 2, (verb, took_s)
        # Nothing changed: still tracking, no event from the viewer's attempts, the daemon kept running.
        n_status = len(pump()["status"])
        wait_for(lambda: len(pump()["status"]) > n_status, 5.0, "one more status publication")
        assert seen["status"][-1]["state"] == "tracking"
        (st,), _ = ask(op, f"{PREFIX}/cmd/status")
        assert st["state"] == "tracking"
        assert not [e for e in seen["event"] if e.get("kind") in ("start", "stop", "reset")]
        assert site["daemon"].poll() is None
    finally:
        for sub in subs.values():
            sub.undeclare()


def test_unlisted_foreign_missing_certificates_and_plaintext_see_nothing(site: dict[str, Any]) -> None:
    tls, certs, connect = site["tls"], site["certs"], site["connect"]
    intruders = {
        # Same CA, CN not in the ACL: the TLS link comes up, and the ACL denies everything on it.
        "stranger": (connect(mtls(tls / "ca.pem", *certs["stranger"])), True),
        # CN "operator", signed by another CA: refused in the handshake.
        "rogue-operator": (connect(mtls(tls / "ca.pem", *certs["rogue-operator"])), False),
        # TLS that trusts the site CA but presents no certificate: refused (mutual TLS).
        "no-certificate": (connect(mtls(tls / "ca.pem")), False),
        # A client that does not trust the site CA (it cannot check the daemon's certificate).
        "wrong-root": (connect(mtls(site["folder"] / "clients" / "other-ca.pem", *certs["operator"])), False),
        # Plain TCP on the TLS port: not a TLS handshake, refused.
        "plain-tcp": (connect(None, f"tcp/127.0.0.1:{site['port']}"), False),
    }
    subs = {
        name: s.declare_subscriber("seedloc/**", zenoh.handlers.FifoChannel(1024))
        for name, (s, _) in intruders.items()
    }
    control = site["viewer"].declare_subscriber(f"{PREFIX}/status", zenoh.handlers.FifoChannel(64))
    try:
        # Long enough for the daemon to publish status twice to the (listed) viewer.
        got: list[dict[str, Any]] = []
        wait_for(
            lambda: got.extend(drain(control)) or len(got) >= 2, 10.0, "two status messages at the viewer"
        )
        for name, (s, linked) in intruders.items():
            assert bool(list(s.info.peers_zid())) is linked, name
            assert drain(subs[name]) == [], name
            for key in (f"{PREFIX}/status", f"{PREFIX}/seed", f"{PREFIX}/cmd/status", f"{PREFIX}/cmd/stop"):
                replies, _ = ask(s, key)
                assert replies == [], (name, key, replies)
            assert [r for r in s.liveliness().get("seedloc/**", timeout=1) if r.ok is not None] == [], name
        (st,), _ = ask(site["operator"], f"{PREFIX}/status")
        assert st["state"] == "tracking"
    finally:
        control.undeclare()
        for sub in subs.values():
            sub.undeclare()


def test_the_recording_holds_only_the_operators_commands(site: dict[str, Any]) -> None:
    daemon = site["daemon"]
    assert stop(daemon) == 0
    messages, report = read_recording(Path(site["ready"]["recording"]))
    assert report.complete, report.detail
    commands = [(m.payload["verb"], m.payload["args"]) for m in messages if m.channel == "command"]
    # Every command that reached the daemon, in order: the operator's cmd/status, start tracking and status
    # query; the viewer's status query (allowed: the status queryable records like cmd/status); the
    # operator's cmd/status and status query. The viewer's four cmd/* queries are not there, nor anything
    # from the other clients. The operator's three invalid commands never became commands (events below).
    assert [v for v, _ in commands] == ["status", "start", "status", "status", "status", "status"], commands
    assert commands[1][1] == {"mode": "tracking"}
    events = [m.payload for m in messages if m.channel == "event"]
    assert [e["verb"] for e in events if e["kind"] == "bad-command"] == ["frobnicate", "start", "start"]
    assert not [e for e in events if e["kind"] in ("stop", "reset")]


def test_a_command_query_from_a_viewer_is_dropped_even_if_it_is_routed(site: dict[str, Any]) -> None:
    """Defence in depth, on a stand-in for the daemon (one zenoh session with the same file): even when
    viewers are told about the cmd/* queryable (the egress half granted to them too), the ingress half
    still drops their query; the queryable never sees it and the viewer gets no reply."""
    port = free_port()
    text = site["acl_text"].replace(site["endpoint"], f"tls/127.0.0.1:{port}")
    cfg = zenoh.Config.from_json5(text)
    acl = json.loads(cfg.get_json("access_control"))
    for p in acl["policies"]:
        if "viewers" in p["subjects"]:
            p["rules"].append("command-replies")
    cfg.insert_json5("access_control", json.dumps(acl))
    tls, certs = site["tls"], site["certs"]
    with zenoh.open(cfg) as standin:
        queryable = standin.declare_queryable(f"{PREFIX}/cmd/*", zenoh.handlers.FifoChannel(16))
        ep = f"tls/127.0.0.1:{port}"
        with (
            zenoh.open(client_config(ep, mtls(tls / "ca.pem", *certs["viewer"]))) as viewer,
            zenoh.open(client_config(ep, mtls(tls / "ca.pem", *certs["operator"]))) as operator,
        ):
            for session in (viewer, operator):
                q = session.declare_querier(f"{PREFIX}/cmd/stop")
                assert wait_for(
                    lambda q=q: q.matching_status.matching or None, 5.0, "the queryable announced"
                )
                q.undeclare()
            t0 = time.monotonic()
            assert list(viewer.get(f"{PREFIX}/cmd/stop", timeout=QUERY_TIMEOUT_S)) == []
            assert time.monotonic() - t0 < QUERY_TIMEOUT_S / 2
            assert queryable.try_recv() is None
            replies = operator.get(f"{PREFIX}/cmd/stop", timeout=QUERY_TIMEOUT_S)  # the control
            query = queryable.recv()
            with query:
                query.reply(str(query.key_expr), "{}")
            assert [r.ok is not None for r in replies] == [True]
        queryable.undeclare()
