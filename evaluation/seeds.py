"""Mean and spread over world seeds of per-seed summaries (`weaksight demo --seeds N`, `eval semantic --seeds`).

Each seed is a new synthetic world (other instances, other scenes) trained and scored end to end, so the
spread over seeds is the run-to-run variation a user sees; the bootstrap interval of one seed is the test
set's sampling error only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common.report import print_table


def seed_summary(per_seed: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """{seeds, per_seed, mean, std (sample, ddof=1), min, max} of every numeric figure present in all seeds."""
    seeds = sorted(per_seed)
    keys = list(dict.fromkeys(k for s in seeds for k in per_seed[s]))
    stats: dict[str, dict[str, float | None]] = {"mean": {}, "std": {}, "min": {}, "max": {}}
    for k in keys:
        vals = [per_seed[s].get(k) for s in seeds]
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
            continue
        a = np.asarray(vals, np.float64)
        stats["mean"][k] = float(a.mean())
        stats["std"][k] = float(a.std(ddof=1)) if len(a) > 1 else None
        stats["min"][k] = float(a.min())
        stats["max"][k] = float(a.max())
    return {"seeds": seeds, "per_seed": {str(s): per_seed[s] for s in seeds}, **stats}


def print_seed_table(res: dict[str, Any], keys: tuple[str, ...] | None = None) -> None:
    keys = keys or tuple(res["mean"])
    rows = []
    for k in keys:
        if k not in res["mean"]:
            continue
        frac = all(abs(v) <= 1 for v in (res["min"][k], res["max"][k]))
        fmt = (
            (lambda v: "-" if v is None else f"{100 * v:.1f}%")
            if frac
            else (lambda v: "-" if v is None else f"{v:.1f}")
        )  # noqa: E501
        row = {"figure": k}
        for s in res["seeds"]:
            row[f"seed {s}"] = fmt(res["per_seed"][str(s)][k])
        row["mean"] = fmt(res["mean"][k])
        row["std"] = fmt(res["std"][k])
        rows.append(row)
    print_table(f"over world seeds {res['seeds']}", rows)
