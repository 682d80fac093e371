"""The secure deployment's access control (weaksight/ops/acl.py, deploy/multi-host/*.json5): the shipped files
are the generated ones, each output belongs to one identity, and a router started with the shipped config in
a network namespace refuses what an unauthorised participant on another "host" tries (label put, label
request, job claim, model announcement, rogue weights) while the authorised ones go through."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fixtures.net import free_port
from fixtures.paths import REPO_ROOT

from common.keys import Keys
from weaksight.ops.acl import IDENTITIES, access_control, deploy_files

ROOT = REPO_ROOT
MULTI = ROOT / "deploy" / "multi-host"


def _generator():
    spec = importlib.util.spec_from_file_location("multi_host_generate", MULTI / "generate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def test_shipped_files_are_the_generated_ones() -> None:
    files = deploy_files(_generator().HOSTS)
    assert {f"client-{i}.json5" for i in IDENTITIES} <= set(files)
    for name, text in files.items():
        assert (MULTI / name).read_text() == text, f"{name}: run python deploy/multi-host/generate.py"


def _who(acl: dict, message: str, flow: str, key: str) -> set[str]:
    """Identities a rule allows `message` on `key` (a rule key equal to it, or '**' of the routers)."""
    rules = {r["id"]: r for r in acl["rules"]}
    out = set()
    for pol in acl["policies"]:
        for rid in pol["rules"]:
            r = rules[rid]
            if message in r["messages"] and flow in r["flows"] and key in r["key_exprs"]:
                out.update(pol["subjects"])
    return out


def test_each_output_belongs_to_one_identity() -> None:
    acl, k = access_control(), Keys()
    assert acl["default_permission"] == "deny"
    assert _who(acl, "put", "ingress", k.model_announce()) == {"trainer"}
    assert _who(acl, "declare_queryable", "ingress", k.model_fetch("*")) == {"trainer"}
    assert _who(acl, "put", "ingress", k.labels()) == {"labeler"}
    assert _who(acl, "declare_queryable", "ingress", k.job_queue("claim")) == {"labeler"}
    assert _who(acl, "query", "ingress", k.job_queue("claim")) == {"trainer"}
    assert _who(acl, "query", "ingress", k.labeler_api("label")) == {"annotator", "operator"}
    # only the segmenter's outbox resends proposal sets the labeler has not acknowledged
    assert _who(acl, "query", "ingress", k.labeler_api("ingest")) == {"segmenter"}
    assert _who(acl, "put", "ingress", k.proposals("*")) == {"segmenter"}
    assert _who(acl, "query", "ingress", k.model_registry_api("*")) == {"operator"}
    assert not any(
        "put" in r["messages"] and "ingress" in r["flows"]
        for r in acl["rules"]
        if r["id"].startswith("viewer")
    )


def _local(text: str, tls: Path) -> str:
    return text.replace("/etc/weaksight/tls", str(tls))


@pytest.mark.netns
@pytest.mark.timeout(120)
def test_the_shipped_router_refuses_unauthorised_participants(two_hosts, tmp_path: Path) -> None:
    ns_a, addr_a, ns_b, _addr_b = two_hosts
    tls, cfg = tmp_path / "tls", tmp_path / "cfg"
    cfg.mkdir()
    subprocess.run(
        ["bash", str(ROOT / "deploy" / "tls" / "make-certs.sh"), str(tls), addr_a],
        check=True,
        capture_output=True,
        timeout=60,
    )
    router_cfg = cfg / "router.json5"
    router_cfg.write_text(_local((MULTI / "router-gpu-box.json5").read_text(), tls))
    for ident in [*IDENTITIES]:
        (cfg / f"client-{ident}.json5").write_text(_local((MULTI / f"client-{ident}.json5").read_text(), tls))
    body = json.loads(re.sub(r"^//.*$", "", (cfg / "client-bridge.json5").read_text(), flags=re.M))
    for k in ("connect_certificate", "connect_private_key"):
        del body["transport"]["link"]["tls"][k]
    (cfg / "client-nocert.json5").write_text(json.dumps(body))  # our CA, but no certificate of its own
    port = free_port()
    ep = f"tls/{addr_a}:{port}"
    router = subprocess.Popen(
        ["ip", "netns", "exec", ns_a, sys.executable, "-m", "weaksight.ops", "router"]
        + ["--config", str(router_cfg), "--listen", ep, "--no-multicast", "--instance", "hub"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert (
            "listening on" in router.stdout.readline() + router.stdout.readline() + router.stdout.readline()
        )
        time.sleep(0.5)
        run = subprocess.run(
            ["ip", "netns", "exec", ns_b, sys.executable, str(ROOT / "tests" / "acl_participants.py")]
            + [ep, str(cfg), str(tmp_path / "store")],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=90,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        res = json.loads(run.stdout.strip().splitlines()[-1])
    finally:
        router.terminate()
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait(10)
    assert res["nocert_joined"] is False  # mutual TLS: no certificate, no session
    assert res["stored"] == 2  # the segmenter's proposals reach the labeler on another host
    assert res["announcements"] == ["v0002"]  # the trainer's; the segmenter's and the viewer's never arrive
    assert res["label_api"] == {"segmenter": "no reply", "viewer": "no reply", "annotator": "1"}
    assert res["label_events"] == ["annotator"] and res["labels_stored"] == ["annotator"]
    assert res["claims"] == {"segmenter": "no reply", "annotator": "no reply", "trainer": "None"}
    assert res["weights"] == ["trainer weights"]  # the rogue registry's answer never reaches the recognizer
    assert res["status_seen_by_viewer"] == ["labeler", "router"]
