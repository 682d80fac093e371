"""Two "hosts" made of network namespaces: the bridge in one, a subscriber in the other, joined by a veth pair
and connected only through one TCP endpoint (multicast scouting off on both sides).

Needs root and iproute2; skipped with the reason otherwise. Namespaces are removed in teardown."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from fixtures.net import free_port, unique_prefix
from transport_helpers import ROOT, bridge_args, spawn

pytestmark = [pytest.mark.netns, pytest.mark.timeout(180)]

SOURCE = "synthetic:frames=3,width=160,height=120,objects=2"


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
