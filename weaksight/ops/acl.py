"""The secure multi-host deployment: mutual TLS with one certificate per participant, and a Zenoh
`access_control` for every router that lets each identity (certificate CN) do only what it must.

The rules are derived from the ports every service declares (`common.dataflow`): what a service publishes it
may put; what it subscribes to it may declare and receive; what it serves it may declare, answer and be asked;
what it queries it may ask and hear the answers of; its liveliness token it may declare. Everything else is
denied (``default_permission: "deny"``). So only the trainer may put model announcements and serve the
registry, only the labeler may put label events and serve the label API and the job queue, only the trainer
may ask the job queue. Besides the services:

* ``annotator``: asks the labeler's API (label, undo, list, ... ; not ingest) and reads statuses;
* ``operator``: also promotes / rolls back models (registry API) and controls recognizers;
* ``viewer``: read only, `weaksight status` and `weaksight tap` (subscribe to everything, ask only statuses);
* ``weaksight-router``: the routers of the other hosts (the router certificate), allowed everything: each
  router enforces the rules on its own clients.

Zenoh checks a message's key against the rule keys by inclusion, so a wildcard query (``status/*/*``)
reaches a queryable only where the egress rule covers the wildcard: every service may therefore be asked
``<prefix>/status/**`` (it answers with its own status only; the reply key is checked on ingress).

`python deploy/multi-host/generate.py` writes the routers' and the clients' JSON5 from here;
tests/weaksight/test_ops_acl.py checks the shipped files are what this module makes and runs one router with them in
network namespaces.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from common.keys import DEFAULT_PREFIX, Keys

SERVICES = ("bridge", "segmenter", "recognizer", "labeler", "trainer")
ROLES = ("annotator", "operator", "viewer")
IDENTITIES = SERVICES + ROLES
ROUTER_CN = "weaksight-router"  # deploy/tls/make-certs.sh
TLS_DIR = "/etc/weaksight/tls"
ANNOTATOR_VERBS = ("label", "undo", "list", "show", "propagate", "enqueue", "suggest", "report", "jobs")
ANNOTATOR_VERBS += ("capture", "crops")


def _rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": flows,
        "messages": messages,
        "key_exprs": sorted(set(keys)),
    }


def service_ports(service: str, keys: Keys) -> dict[str, list[str]]:
    """{publish|subscribe|serve|query|token: [key expressions]} of a service's declared ports."""
    from common.service import Service
    from weaksight.graph import node_class

    out: dict[str, list[str]] = {k: [] for k in ("publish", "subscribe", "serve", "query", "token")}
    for port in node_class(service).ports + Service.common_ports:
        out[port.kind] += port.resolve(keys, None, "*", service)
    return out


def _identity_rules(ident: str, ports: dict[str, list[str]]) -> list[dict[str, Any]]:
    rules = []
    if ports["publish"]:
        rules.append(_rule(f"{ident}-publish", ["ingress"], ["put", "delete"], ports["publish"]))
    if ports["subscribe"]:
        rules.append(_rule(f"{ident}-subscribe", ["ingress"], ["declare_subscriber"], ports["subscribe"]))
        rules.append(_rule(f"{ident}-receive", ["egress"], ["put", "delete"], ports["subscribe"]))
    if ports["serve"]:
        rules.append(_rule(f"{ident}-serve", ["ingress"], ["declare_queryable", "reply"], ports["serve"]))
        rules.append(_rule(f"{ident}-asked", ["egress"], ["query"], ports["serve"]))
    if ports["query"]:
        rules.append(_rule(f"{ident}-query", ["ingress"], ["query"], ports["query"]))
        rules.append(_rule(f"{ident}-answers", ["egress"], ["reply"], ports["query"]))
    if ports["token"]:
        rules.append(_rule(f"{ident}-token", ["ingress"], ["liveliness_token"], ports["token"]))
    return rules


def role_ports(role: str, keys: Keys) -> dict[str, list[str]]:
    """The annotator's, operator's and viewer's ports (they run tools, not services)."""
    status = [f"{keys.prefix}/status/**"]
    out: dict[str, list[str]] = {
        "publish": [],
        "subscribe": [],
        "serve": [],
        "query": list(status),
        "token": [],
    }
    if role in ("annotator", "operator"):
        out["query"] += [keys.labeler_api(v) for v in ANNOTATOR_VERBS]
    if role == "operator":
        out["query"] += [keys.model_registry_api("*"), keys.recognizer_control("*")]
    if role == "viewer":
        out["subscribe"] = [keys.all()]
    return out


def access_control(prefix: str = DEFAULT_PREFIX) -> dict[str, Any]:
    """The `access_control` section every router of the secure deployment carries."""
    keys = Keys(prefix)
    everything = [keys.all()]
    rules: list[dict[str, Any]] = [
        # declarations may flow to everyone: publishers learn there are subscribers (writer-side filtering)
        _rule("declarations-out", ["egress"], ["declare_subscriber", "declare_queryable"], everything),
        # `weaksight status` asks status/*/*: every service may be asked, and answers on its own key only
        _rule("status-asked", ["egress"], ["query"], [f"{prefix}/status/**"]),
        # who is alive: anyone may look (liveliness queries and subscribers), tokens and answers flow back
        _rule(
            "liveliness-in", ["ingress"], ["liveliness_query", "declare_liveliness_subscriber"], everything
        ),
        _rule("liveliness-out", ["egress"], ["liveliness_token", "reply"], [f"{prefix}/alive/**"]),
        {
            "id": "routers",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": [
                "put",
                "delete",
                "declare_subscriber",
                "query",
                "reply",
                "declare_queryable",
                "liveliness_token",
                "liveliness_query",
                "declare_liveliness_subscriber",
            ],
            "key_exprs": ["**", "@/**"],
        },
    ]
    shared = ["declarations-out", "status-asked", "liveliness-in", "liveliness-out"]
    subjects: list[dict[str, Any]] = [{"id": "routers", "cert_common_names": [ROUTER_CN]}]
    policies: list[dict[str, Any]] = [{"id": "routers", "rules": ["routers"], "subjects": ["routers"]}]
    for ident in IDENTITIES:
        ports = service_ports(ident, keys) if ident in SERVICES else role_ports(ident, keys)
        own = _identity_rules(ident, ports)
        rules += own
        subjects.append({"id": ident, "cert_common_names": [ident]})
        policies.append({"id": ident, "rules": [r["id"] for r in own] + shared, "subjects": [ident]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_config(listen: list[str], connect: list[str], prefix: str = DEFAULT_PREFIX) -> dict[str, Any]:
    """A router of the secure deployment: TLS only, client certificates required, access control on."""
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "listen_certificate": f"{TLS_DIR}/router.pem",
                    "listen_private_key": f"{TLS_DIR}/router.key",
                    # towards the hub this router is a client too, with the same certificate
                    "connect_certificate": f"{TLS_DIR}/router.pem",
                    "connect_private_key": f"{TLS_DIR}/router.key",
                    "root_ca_certificate": f"{TLS_DIR}/ca.pem",
                    "enable_mtls": True,
                },
                "tx": {"batch_size": 65535},
            },
        },
        "access_control": access_control(prefix),
    }


def client_config(identity: str) -> dict[str, Any]:
    """A participant's session config: our CA, its own certificate (CN = `identity`)."""
    return {
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": f"{TLS_DIR}/ca.pem",
                    "enable_mtls": True,
                    "connect_certificate": f"{TLS_DIR}/{identity}.pem",
                    "connect_private_key": f"{TLS_DIR}/{identity}.key",
                },
            },
        },
    }


def render(obj: dict[str, Any], header: str) -> str:
    """JSON5 file text: a comment header and the object as (valid JSON5) JSON."""
    lines = "".join(f"// {line}\n" if line else "//\n" for line in header.splitlines())
    return lines + json.dumps(obj, indent=2) + "\n"


def deploy_files(hosts: dict[str, tuple[list[str], list[str]]]) -> dict[str, str]:
    """{file name: text} of the secure multi-host files: router-<host>.json5 and client-<identity>.json5."""
    out = {}
    gen = "Generated by deploy/multi-host/generate.py from weaksight/ops/acl.py; edit those, not this file."
    for host, (listen, connect) in hosts.items():
        out[f"router-{host}.json5"] = render(
            router_config(listen, connect),
            f"Router of the {host} host (deploy/multi-host/README.md): mutual TLS + access control.\n"
            f"  weaksight router --config /etc/weaksight/router.json5   (weaksight-router.service)\n"
            f"Certificates: deploy/tls/make-certs.sh {TLS_DIR} <names/IPs> (router + one per identity).\n{gen}",
        )
    for ident in IDENTITIES:
        out[f"client-{ident}.json5"] = render(
            client_config(ident),
            f"The '{ident}' identity: its certificate's CN is what the routers' access control allows.\n"
            f"  [bus] zenoh_config = /etc/weaksight/client-{ident}.json5, connect = tls/localhost:7447\n{gen}",
        )
    return out


def write_deploy_files(out_dir: Path, hosts: dict[str, tuple[list[str], list[str]]]) -> list[Path]:
    written = []
    for name, text in deploy_files(hosts).items():
        p = out_dir / name
        p.write_text(text)
        written.append(p)
    return written
