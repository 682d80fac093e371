"""Write the secure three-host files: router-<host>.json5 (mutual TLS + access control) and
client-<identity>.json5 (one certificate per service and role), from weaksight/ops/acl.py.

    python deploy/multi-host/generate.py

Edit HOSTS for your addresses (and the launch files' [router] listen/connect to match).
tests/weaksight/test_ops_acl.py checks that the shipped files are what this writes.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from weaksight.ops.acl import write_deploy_files  # noqa: E402

HUB = "tls/10.0.0.20:7447"
HOSTS = {  # host: (listen, connect)
    "camera-pc": (["tls/10.0.0.10:7447", "tls/127.0.0.1:7447"], [HUB]),
    "gpu-box": ([HUB, "tls/127.0.0.1:7447"], []),
    "workstation": (["tls/127.0.0.1:7447"], [HUB]),
}

if __name__ == "__main__":
    for p in write_deploy_files(HERE, HOSTS):
        print(p.relative_to(HERE.parents[1]))
