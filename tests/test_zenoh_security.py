"""Zenoh security through the router's own configuration: TLS with mutual TLS, and an ACL.

A throwaway CA, router and client certificates are made with the ``openssl`` CLI; the router is
``gcs router --config router.json5`` in its own process, the clients ``open_session`` with a
``config_file``, as an operator would configure them (``docs/zenoh.md``, Security).  An ACL denial is
silent in Zenoh: the tests show that nothing arrives for the denied subscriber while, on the same
router, an allowed subscriber receives the very same puts and the denied one receives on a key it may.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import zenoh

from adapters.zenoh_session import ENCODING, ZenohError, open_session
from gcs.config import ZenohConfig
from gcs.events import ConflictEvent
from tests import simproc

ROOT = Path(__file__).resolve().parents[1]
OPENSSL = shutil.which("openssl") or "/usr/bin/openssl"
SCHEMA = json.loads((ROOT / "docs" / "schema" / "events.schema.json").read_text())
EVENT = ConflictEvent(1_700_000_465.0, "sys:2", "sys:3", 299.982, 300.0, 380.825, 512.362, True).to_dict()
DEADLINE_S = 20.0

pytestmark = pytest.mark.skipif(not Path(OPENSSL).exists(), reason="needs the openssl CLI")


def _openssl(*args: str, cwd: Path) -> None:
    res = subprocess.run([OPENSSL, *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, f"openssl {' '.join(args)}: {res.stderr}"


def make_ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             cwd=d)


def make_cert(d: Path, name: str, ca: str) -> None:
    """A certificate with common name ``name`` signed by ``ca``, good for server and client auth on loopback."""
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
    (d / f"{name}.ext").write_text("basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                                   "extendedKeyUsage=serverAuth,clientAuth\n"
                                   "subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=d)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """ca: the site's CA (router, station, alice, bob); otherca: a stranger's (mallory)."""
    d = tmp_path_factory.mktemp("pki")
    make_ca(d, "ca")
    make_ca(d, "otherca")
    for name in ("router", "station", "alice", "bob"):
        make_cert(d, name, "ca")
    make_cert(d, "mallory", "otherca")
    return d


def router_json5(pki: Path, port: int, acl: str = "") -> str:
    return f"""{{
  listen: {{ endpoints: ["tls/127.0.0.1:{port}"] }},
  transport: {{ link: {{ tls: {{
    root_ca_certificate: "{pki / 'ca.pem'}",
    listen_certificate: "{pki / 'router.pem'}",
    listen_private_key: "{pki / 'router.key'}",
    enable_mtls: true,
  }} }} }},
  {acl}
}}
"""


#: Deny bob (by his certificate's common name) every station's event stream: his subscriber's declaration
#: and any put on it, both ways.  Everything else is allowed.
ACL_DENY_BOB = """access_control: {
    enabled: true,
    default_permission: "allow",
    rules: [{ id: "no-events", permission: "deny", flows: ["ingress", "egress"],
              messages: ["declare_subscriber", "put"], key_exprs: ["gcs/*/events"] }],
    subjects: [{ id: "bob", cert_common_names: ["bob"] }],
    policies: [{ rules: ["no-events"], subjects: ["bob"] }],
  },"""


def client_config(d: Path, pki: Path, port: int, name: str | None, *, root_ca: str = "ca") -> ZenohConfig:
    """A client's ``[zenoh]`` section whose config_file presents ``name``'s certificate (None: none)."""
    cert = "" if name is None else f"""
    connect_certificate: "{pki / f'{name}.pem'}",
    connect_private_key: "{pki / f'{name}.key'}",
    enable_mtls: true,"""
    path = d / f"{name or 'nocert'}-{port}.json5"
    path.write_text(f"""{{
  transport: {{ link: {{ tls: {{
    root_ca_certificate: "{pki / f'{root_ca}.pem'}",{cert}
  }} }} }},
}}
""")
    return ZenohConfig(enabled=True, mode="client", connect=(f"tls/127.0.0.1:{port}",), config_file=str(path))


@contextlib.contextmanager
def router(d: Path, text: str, port: int) -> Iterator[None]:
    conf = d / f"router-{port}.json5"
    conf.write_text(text)
    with simproc.router_process(port, "--config", str(conf)):
        yield


class Inbox:
    """Samples received by one subscriber: (key, payload text, encoding)."""

    def __init__(self) -> None:
        self.items: list[tuple[str, str, str]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_string(), str(sample.encoding)))

    def on(self, suffix: str) -> list[tuple[str, str, str]]:
        with self.lock:
            return [i for i in self.items if i[0].endswith(suffix)]


def publish_until(pub: zenoh.Session, done: Any) -> None:
    """Put the event (and a health sample after it) again and again until ``done()`` (the subscriptions
    propagate to the router asynchronously); fails after DEADLINE_S."""
    deadline = time.monotonic() + DEADLINE_S
    while not done():
        assert time.monotonic() < deadline, "nothing arrived"
        pub.put("gcs/s1/events", json.dumps(EVENT), encoding=ENCODING)
        pub.put("gcs/s1/health", json.dumps({"event": "health"}), encoding=ENCODING)
        time.sleep(0.1)


def test_mutual_tls_admits_a_ca_signed_client_and_refuses_the_others(tmp_path: Path, pki: Path) -> None:
    port = simproc.free_port()
    with router(tmp_path, router_json5(pki, port), port):
        station = open_session(client_config(tmp_path, pki, port, "station"))
        alice = open_session(client_config(tmp_path, pki, port, "alice"))
        try:
            inbox = Inbox()
            sub = alice.declare_subscriber("gcs/*/events", inbox)
            publish_until(station, lambda: inbox.on("/events"))
            key, text, encoding = inbox.on("/events")[0]
            assert key == "gcs/s1/events" and encoding == ENCODING
            assert json.loads(text) == EVENT
            jsonschema.validate(json.loads(text), SCHEMA)
            sub.undeclare()
            # no client certificate: the router requires one
            with pytest.raises(ZenohError, match="opening Zenoh session"):
                open_session(client_config(tmp_path, pki, port, None)).close()
            # a certificate from another CA (mallory trusts our CA, but we do not trust hers)
            with pytest.raises(ZenohError, match="opening Zenoh session"):
                open_session(client_config(tmp_path, pki, port, "mallory")).close()
            # our own certificate, but not trusting the router's CA: the client refuses the router
            with pytest.raises(ZenohError, match="opening Zenoh session"):
                open_session(client_config(tmp_path, pki, port, "alice", root_ca="otherca")).close()
            # plain TCP to a TLS listener
            with pytest.raises(ZenohError, match="opening Zenoh session"):
                open_session(ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))).close()
        finally:
            alice.close()
            station.close()


def test_acl_denies_one_subscriber_silently(tmp_path: Path, pki: Path) -> None:
    port = simproc.free_port()
    with router(tmp_path, router_json5(pki, port, ACL_DENY_BOB), port):
        sessions = [open_session(client_config(tmp_path, pki, port, n)) for n in ("station", "alice", "bob")]
        station, alice, bob = sessions
        try:
            allowed, denied = Inbox(), Inbox()
            alice.declare_subscriber("gcs/*/events", allowed)
            bob.declare_subscriber("gcs/*/events", denied)
            bob.declare_subscriber("gcs/*/health", denied)  # allowed to him: proves his session is live
            # Until alice has the event and bob a health sample put after it.  The puts come from one
            # session through one router, in order: an event that were delivered to bob would be there.
            publish_until(station, lambda: allowed.on("/events") and denied.on("/health"))
            assert json.loads(allowed.on("/events")[0][1]) == EVENT
            assert denied.on("/events") == []
            assert denied.on("/health")
            # nor can bob publish a phantom event to alice: his health sample, put after it, arrives alone
            alice.declare_subscriber("gcs/*/health", allowed)
            deadline = time.monotonic() + DEADLINE_S
            while not any('"bob"' in t for _, t, _ in allowed.on("/health")):
                assert time.monotonic() < deadline, "bob's health sample never reached alice"
                bob.put("gcs/s1/events", json.dumps({**EVENT, "a": "sys:99"}), encoding=ENCODING)
                bob.put("gcs/s1/health", json.dumps({"event": "health", "from": "bob"}), encoding=ENCODING)
                time.sleep(0.1)
            assert all(json.loads(t)["a"] != "sys:99" for _, t, _ in allowed.on("/events"))
        finally:
            for s in sessions:
                s.close()
