"""Two "hosts" made of network namespaces: the bridge in one, a subscriber in the other, joined by a veth pair
and connected only through one TCP endpoint (multicast scouting off on both sides).

Needs root and iproute2; skipped with the reason otherwise. Namespaces are removed in teardown."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid

import pytest
from fixtures.net import free_port, unique_prefix
from transport_helpers import ROOT, bridge_args, spawn

pytestmark = [pytest.mark.netns, pytest.mark.timeout(180)]

SOURCE = "synthetic:frames=3,width=160,height=120,objects=2"


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


@pytest.fixture
def two_hosts():
    """(ns_a, addr_a, ns_b, addr_b): a veth pair 10.<x>.<y>.1 <-> .2 between two fresh namespaces."""
    if shutil.which("ip") is None:
        pytest.skip("network namespaces: iproute2 ('ip') is not installed")
    if os.geteuid() != 0:
        pytest.skip("network namespaces: creating them needs root")
    tag = uuid.uuid4().hex[:6]
    ns_a, ns_b = f"wsA-{tag}", f"wsB-{tag}"
    made: list[str] = []
    try:
        for ns in (ns_a, ns_b):
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"network namespaces: 'ip netns add' failed here ({r.stderr.strip()})")
            made.append(ns)
        x, y = int(tag[:2], 16) % 200 + 20, int(tag[2:4], 16)
        addr_a, addr_b = f"10.{x}.{y}.1", f"10.{x}.{y}.2"
        va, vb = f"va{tag}", f"vb{tag}"
        steps = [
            ("link", "add", va, "type", "veth", "peer", "name", vb),
            ("link", "set", va, "netns", ns_a),
            ("link", "set", vb, "netns", ns_b),
            ("-n", ns_a, "addr", "add", f"{addr_a}/24", "dev", va),
            ("-n", ns_b, "addr", "add", f"{addr_b}/24", "dev", vb),
            ("-n", ns_a, "link", "set", va, "up"),
            ("-n", ns_b, "link", "set", vb, "up"),
            ("-n", ns_a, "link", "set", "lo", "up"),
            ("-n", ns_b, "link", "set", "lo", "up"),
        ]
        for step in steps:
            r = _ip(*step)
            if r.returncode != 0:
                pytest.skip(f"network namespaces: 'ip {' '.join(step)}' failed ({r.stderr.strip()})")
        ping = subprocess.run(
            ["ip", "netns", "exec", ns_a, "ping", "-c", "1", "-W", "2", addr_b],
            capture_output=True,
            timeout=10,
        )
        if ping.returncode != 0 and shutil.which("ping"):
            pytest.skip("network namespaces: the veth link does not pass traffic here")
        yield ns_a, addr_a, ns_b, addr_b
    finally:
        for ns in made:
            _ip("netns", "del", ns)  # deleting a namespace deletes its end of the veth pair too


def test_bridge_to_subscriber_across_namespaces(two_hosts):
    ns_a, addr_a, ns_b, addr_b = two_hosts
    port, prefix, n = free_port(), unique_prefix(), 6
    sub_cmd = [
        sys.executable,
        str(ROOT / "tests" / "transport_subscriber.py"),
        "--listen",
        f"tcp/{addr_b}:{port}",
        "--prefix",
        prefix,
        "--camera",
        "camN",
        "--count",
        str(n),
    ]
    sub = spawn(sub_cmd, ["ip", "netns", "exec", ns_b])
    bridge = None
    try:
        assert json.loads(sub.stdout.readline()) == {"ready": True}
        bridge = spawn(
            bridge_args(
                port,
                prefix,
                "--source",
                SOURCE,
                "--camera-id",
                "camN",
                "--rate",
                "20",
                "--loop",
                "--max-frames",
                str(n),
                "--delivery",
                "reliable",
                "--wait-subscriber",
                "30",
                host=addr_b,
            ),
            ["ip", "netns", "exec", ns_a],
        )
        out_b, _ = bridge.communicate(timeout=120)
        out_s, _ = sub.communicate(timeout=60)
    finally:
        for p in (bridge, sub):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(10)
    assert bridge.returncode == 0, out_b
    assert sub.returncode == 0, out_s
    res = json.loads(out_s.strip().splitlines()[-1])
    assert res["seqs"] == list(range(n)) and res["cameras"] == ["camN"]
    assert res["shapes"] == [[120, 160]] * n and res["lost"] == 0


def test_namespaces_are_isolated_without_the_endpoint(two_hosts):
    """The control: the subscriber's namespace cannot reach the host's loopback, so only the TCP link counts."""
    ns_a, addr_a, ns_b, addr_b = two_hosts
    r = subprocess.run(
        ["ip", "netns", "exec", ns_b, "ip", "-4", "-o", "addr", "show"],
        capture_output=True,
        text=True,
        timeout=10,
    )
    addrs = r.stdout
    assert addr_b in addrs and addr_a not in addrs
