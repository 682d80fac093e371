"""Zenoh user/password authentication and TLS, configured with the deploy/tls/ snippets (zenoh-python 1.10).

What zenoh does, as measured here: a client whose user/password is missing or not in the router's dictionary
is refused at open (`zenoh.open` raises, so `ZenohBus` raises BusError); a peer is not refused at open, it just
never gets a session to the router. Over TLS, a client without our CA cannot connect, and with mTLS on, one
without a client certificate cannot either.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest
from fixtures.net import free_port, wait_until
from ops_helpers import ROOT

from common.bus import BusError, ZenohBus
from common.messages import Ack
from weaksight.ops import bus_config

TLS = ROOT / "deploy" / "tls"


def _snippet(name: str, etc: Path, out: Path, **replace: str) -> Path:
    """A deploy/tls snippet with /etc/weaksight/ pointed at a temporary folder (and other replacements)."""
    text = (TLS / name).read_text().replace("/etc/weaksight/", f"{etc}/")
    for old, new in replace.items():
        assert old in text, f"{name} no longer contains {old!r}"
        text = text.replace(old, new)
    out.write_text(text)
    return out


@pytest.fixture
def etc(tmp_path: Path) -> Path:
    (tmp_path / "credentials.txt").write_text((TLS / "credentials.txt.example").read_text())
    return tmp_path


def _router(cfg_file: Path, listen: str) -> ZenohBus:
    return ZenohBus(bus_config(listen=[listen], mode="router", zenoh_cfg=cfg_file, default_mode="router"))


def _client(cfg_file: Path | None, connect: str, mode: str = "client") -> ZenohBus:
    return ZenohBus(bus_config(connect=[connect], mode=mode, no_multicast=True, zenoh_cfg=cfg_file))


def test_user_password_wrong_credentials_refused(etc: Path, tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = _router(_snippet("router.json5", etc, tmp_path / "router.json5"), ep)
    try:
        right = _snippet("client.json5", etc, tmp_path / "right.json5")
        wrong = _snippet("client.json5", etc, tmp_path / "wrong.json5", **{'"change-me"': '"guess"'})
        stranger = _snippet(
            "client.json5", etc, tmp_path / "who.json5", **{'user: "weaksight"': 'user: "mallory"'}
        )
        for bad in (wrong, stranger, None):
            with pytest.raises(BusError, match="could not open a zenoh session"):
                _client(bad, ep)
        # a peer with wrong credentials opens, but never reaches the router: nothing flows
        peer = _client(wrong, ep, mode="peer")
        try:
            time.sleep(1.0)
            assert list(peer.session.info.routers_zid()) == []
        finally:
            peer.close()
        # the right credentials connect, and data flows through the router
        a, b = _client(right, ep), _client(right, ep)
        try:
            assert [str(z) for z in a.session.info.routers_zid()] == [str(router.session.info.zid())]
            sub = b.subscribe("weaksight/test/auth", Ack)
            pub = a.publisher("weaksight/test/auth", Ack)
            wait_until(lambda: pub.matching(), what="subscriber matched")
            pub.put(Ack(ok=True, detail="through an authenticated router"))
            assert sub.recv(10).detail == "through an authenticated router"
        finally:
            a.close()
            b.close()
    finally:
        router.close()


@pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl is not installed: cannot make test certificates"
)
def test_tls_with_generated_certs(etc: Path, tmp_path: Path) -> None:
    certs = etc / "tls"
    subprocess.run(
        ["bash", str(TLS / "make-certs.sh"), str(certs)], check=True, capture_output=True, timeout=60
    )
    assert all(
        (certs / f).is_file() for f in ("ca.pem", "router.pem", "router.key", "client.pem", "client.key")
    )
    port = free_port()
    router_cfg = _snippet(
        "router.json5", etc, tmp_path / "router.json5", **{"enable_mtls: false": "enable_mtls: true"}
    )
    router = _router(router_cfg, f"tls/127.0.0.1:{port}")
    try:
        mtls = {
            "// enable_mtls: true,": "enable_mtls: true,",
            "// connect_certificate": "connect_certificate",
            "// connect_private_key": "connect_private_key",
        }
        full = _snippet("client.json5", etc, tmp_path / "full.json5", **mtls)
        no_cert = _snippet("client.json5", etc, tmp_path / "nocert.json5")
        no_ca = _snippet(
            "client.json5", etc, tmp_path / "noca.json5", **mtls, **{"root_ca_certificate": "// root_ca"}
        )
        bad_pw = _snippet("client.json5", etc, tmp_path / "badpw.json5", **mtls, **{'"change-me"': '"guess"'})
        for host in ("localhost", "127.0.0.1"):  # both are names in the generated router certificate
            c = _client(full, f"tls/{host}:{port}")
            try:
                assert [str(z) for z in c.session.info.routers_zid()] == [str(router.session.info.zid())]
            finally:
                c.close()
        for bad in (no_cert, no_ca, bad_pw):
            with pytest.raises(BusError):
                _client(bad, f"tls/localhost:{port}")
    finally:
        router.close()


@pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl is not installed: cannot make test certificates"
)
def test_status_through_a_tls_password_router(etc: Path, tmp_path: Path) -> None:
    """The operator's path: `weaksight status --zenoh-config client.json5 --connect tls/...` against a secured
    router sees a service that joined with the same snippet; a wrong password exits with a clear error."""
    import json

    import typer
    from typer.testing import CliRunner

    from common.config import ServiceConfig
    from common.service import Service
    from weaksight import ops

    subprocess.run(
        ["bash", str(TLS / "make-certs.sh"), str(etc / "tls")], check=True, capture_output=True, timeout=60
    )
    ep = f"tls/localhost:{free_port()}"
    router = _router(
        _snippet("router.json5", etc, tmp_path / "router.json5"), ep.replace("localhost", "127.0.0.1")
    )
    client_cfg = _snippet("client.json5", etc, tmp_path / "client.json5")
    bad_cfg = _snippet("client.json5", etc, tmp_path / "bad.json5", **{'"change-me"': '"guess"'})
    svc_bus = _client(client_cfg, ep)
    try:
        svc = Service(svc_bus, ServiceConfig(instance="secured"))
        svc.run_in_thread()
        app = typer.Typer()
        ops.register(app)
        args = ["status", "--connect", ep, "--mode", "client", "--json", "--timeout", "2"]

        def seen():
            res = CliRunner().invoke(app, [*args, "--zenoh-config", str(client_cfg)])
            assert res.exit_code == 0, res.output
            return [r for r in json.loads(res.stdout) if r["instance"] == "secured" and r.get("pid")]

        rows = wait_until(seen, what="the secured service in status")
        assert rows[0]["state"] == "running"
        res = CliRunner().invoke(app, [*args, "--zenoh-config", str(bad_cfg)])
        assert res.exit_code == 2 and "could not open a zenoh session" in res.output
        svc.stop()
    finally:
        svc_bus.close()
        router.close()
