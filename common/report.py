"""Shared output of every `weaksight bench ...` and `weaksight eval ...`: a rich table and a JSON report
that records the machine, the versions and the settings the figures came from."""

from __future__ import annotations

import json
import os
import platform
import socket
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

console = Console()


def machine_info() -> dict[str, Any]:
    import numpy

    info: dict[str, Any] = {
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "numpy": numpy.__version__,
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "env": {k: os.environ[k] for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS") if k in os.environ},
    }
    try:
        import psutil

        info["memory_gb"] = round(psutil.virtual_memory().total / 2**30, 1)
    except Exception:
        pass
    from importlib.metadata import PackageNotFoundError, version

    for name, dist in (
        ("torch", "torch"),
        ("zenoh", "eclipse-zenoh"),
        ("open3d", "open3d"),
        ("cv2", "opencv-python-headless"),
    ):
        try:
            info[name] = version(dist)
        except PackageNotFoundError:
            info[name] = None
    try:
        import torch

        info["torch_threads"] = torch.get_num_threads()
        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except Exception:
        pass
    return info


def fmt(v: Any) -> str:
    if isinstance(v, float):
        if v != v:
            return "nan"
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return str(v)


def print_table(title: str, rows: Iterable[Mapping[str, Any]], columns: list[str] | None = None) -> None:
    rows = list(rows)
    if not rows:
        console.print(f"[yellow]{title}: no rows[/yellow]")
        return
    cols = columns or list(dict.fromkeys(k for r in rows for k in r))
    t = Table(title=title)
    for c in cols:
        t.add_column(c, justify="right" if isinstance(rows[0].get(c), int | float) else "left")
    for r in rows:
        t.add_row(*[fmt(r.get(c, "")) for c in cols])
    console.print(t)


def write_report(path: str | Path | None, name: str, figures: Any, settings: Mapping[str, Any]) -> dict:
    report = {"benchmark": name, "machine": machine_info(), "settings": dict(settings), "figures": figures}
    if path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(report, indent=1, default=str))
        console.print(f"wrote {p}")
    return report
