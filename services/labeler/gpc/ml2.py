"""ML-II for the labeler's GPCs: each one-vs-rest task fitted on its own, start to tightly converged EP.

The tasks share the inputs but nothing else: sum_c log Z_c has a block-diagonal Hessian, so one L-BFGS-B over
all (C, 2B) hyper-parameters only couples them through its shared line search and stopping test. Each task
therefore runs its own L-BFGS-B over its 2B log hyper-parameters (``fit_task``), and the fit hands whole tasks
to its worker threads: a task stops when it is converged (measured on the paper-scale problem: 14-38
evaluations per task, where the joint search evaluated all ten tasks 25 times), and a worker never waits at a
per-evaluation barrier for another worker's slower EP, only once at the end.

Each objective evaluation warm-starts EP from the sites of the previous one (unless that point was more than
``WARM_FROM_LAST_WITHIN`` nats worse than the best, a rejected line-search step); the first one reuses the start's
EP. The kept model is EP converged to ``ep_tol_final`` at the best point, warm-started from its sites.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .ep import EPError, EPState, run_ep

# nats: warm-start EP from the last point unless it was this much worse than the best
WARM_FROM_LAST_WITHIN = 1.0
# L-BFGS-B stopped on its relative-decrease test with a projected gradient above this is restarted from its
# best point, at most this many times (measured: one task of a 60-label replay stopped at |g| = 1.1, 0.16 nats
# short of the joint optimisation's log Z)
RESTART_ABOVE_PG = 0.05
LBFGS_RESTARTS = 2


@dataclass
class TaskFit:
    """One task's fit: hyper-parameters (1, 2B), the kept (tight) EP, log Z at the start, and the counts.

    Only the kept EP's (n, n) factors are held (4 MB a task at n = 524, until the fit joins them): the start's
    are dropped once its ML-II ends."""

    theta: torch.Tensor
    state: EPState | None
    start_log_Z: float
    start_work: int  # EP posterior recomputations at the start (cold EP at theta0)
    final_work: int = 0  # ... of the kept EP
    n_evals: int = 0
    n_lbfgs: int = 0
    n_restarts: int = 0  # L-BFGS-B restarts from the best point (RESTART_ABOVE_PG)
    ep_iters: list[int] = field(default_factory=list)  # EP sweeps per objective evaluation
    work: int = 0  # EP posterior recomputations of the ML-II evaluations (the start's and final EP's apart)
    trace: list[tuple[float, float]] = field(default_factory=list)  # (s since the fit began, log Z) per eval
    time_optimize_s: float = 0.0  # since the fit began, when this task's ML-II ended


def fit_task(gpc, theta0, D, y, optimize: bool, max_iter: int, t_fit: float) -> TaskFit:
    """EP at theta0 (1, P), optionally ML-II, then EP to ep_tol_final at the result; y is (1, n)."""
    cfg = gpc.config
    K0 = gpc.kernel.K(theta0, D)
    start = gpc._ep_ml2(K0, y, (None, None), cfg.ep_max_iter)
    if start is None:
        raise EPError("EP failed at the initial hyper-parameters")
    fit = TaskFit(theta0, None, float(start.log_Z.sum()), start.task_iters)
    warm, rate = (start.tau, start.nu), start.rate
    if optimize:
        warm, rate = _lbfgs(gpc, fit, D, y, (K0, start), max_iter, t_fit)
    del K0, start
    fit.time_optimize_s = time.perf_counter() - t_fit
    K = gpc.kernel.K(fit.theta, D)
    fit.state = run_ep(
        K,
        y,
        gpc.likelihood,
        *warm,
        tol=cfg.ep_tol_final,
        max_iter=cfg.ep_max_iter,
        accel=cfg.ep_accel,
        rate0=rate,
    )
    fit.final_work = fit.state.task_iters
    return fit


def _lbfgs(gpc, fit: TaskFit, D, y, first, max_iter, t_fit):
    """L-BFGS-B on -log Z over the task's log hyper-parameters from fit.theta, whose kernel and EP are
    ``first``; sets fit.theta (the best point) and the counts, returns the best point's EP sites and rate
    (the final EP's warm start)."""
    from scipy.optimize import minimize

    cfg = gpc.config
    theta0, start = fit.theta, first[1]
    T, P = theta0.shape
    B = gpc.kernel.num_blocks
    lo, hi = theta0.clone(), theta0.clone()
    lo[:, :B], hi[:, :B] = -cfg.log_alpha_bound, cfg.log_alpha_bound
    lo[:, B:] -= cfg.log_beta_span
    hi[:, B:] += cfg.log_beta_span
    bounds = list(zip(lo.flatten().tolist(), hi.flatten().tolist(), strict=True))
    sites0 = (start.tau, start.nu)
    cache = {"warm": sites0, "rate": start.rate, "first": first, "best": (-np.inf, theta0, sites0, None)}
    del first, start

    def objective(x: np.ndarray) -> tuple[float, np.ndarray]:
        fit.n_evals += 1
        theta = torch.from_numpy(x.reshape(T, P)).to(gpc.device, torch.float64)
        first, cache["first"] = cache["first"], None
        if first is not None and torch.equal(theta, theta0):
            K, st = first  # EP at theta0 is already converged (its sweeps are counted as the start's)
        else:
            K = gpc.kernel.K(theta, D)
            st = gpc._ep_ml2(K, y, cache["warm"], cfg.ep_max_iter_ml2, cache["rate"])
            if st is None:
                return 1e300, np.zeros_like(x)
            fit.work += st.task_iters
        fit.ep_iters.append(st.n_iter)
        total = float(st.log_Z.sum())
        if not np.isfinite(total):
            return 1e300, np.zeros_like(x)
        g = gpc._grad(theta, D, K, st)
        if total > cache["best"][0] - WARM_FROM_LAST_WITHIN:
            cache["warm"] = (st.tau, st.nu)  # else keep the sites of a better point (a rejected step)
            cache["rate"] = st.rate
        fit.trace.append((time.perf_counter() - t_fit, total))
        gx = -g.flatten().cpu().numpy()
        if total > cache["best"][0]:
            cache["best"] = (total, theta, cache["warm"], cache["rate"])
            cache["best_grad"] = gx
        return -total, gx

    x, left = theta0.flatten().cpu().numpy(), int(max_iter)
    lo_x, hi_x = lo.flatten().cpu().numpy(), hi.flatten().cpu().numpy()
    for _ in range(1 + LBFGS_RESTARTS):
        res = minimize(
            objective,
            x,
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": left, "gtol": cfg.lbfgs_pgtol, "ftol": cfg.lbfgs_ftol},
        )
        fit.n_lbfgs += int(res.nit)
        left -= int(res.nit)
        # a stop on a small decrease right after a rejected far trial point can leave a steep gradient: the
        # short step's curvature pair misleads the next direction. Start afresh from the best point then.
        x = cache["best"][1].flatten().cpu().numpy()
        pg = np.abs(np.clip(x - cache.get("best_grad", 0.0), lo_x, hi_x) - x).max()
        if left <= 0 or pg <= RESTART_ABOVE_PG or "REDUCTION" not in str(res.message).upper():
            break
        fit.n_restarts += 1
    _, fit.theta, warm, rate = cache["best"]
    return warm, rate


def merged_trace(fits: list[TaskFit]) -> list[tuple[float, float]]:
    """(seconds, sum over tasks of each task's best log Z so far) after every evaluation of any task, in time
    order: what the fit would have kept had it stopped then (tasks not yet started count at their start)."""
    best = [f.start_log_Z for f in fits]
    events = sorted((t, i, v) for i, f in enumerate(fits) for t, v in f.trace)
    out = []
    for t, i, v in events:
        best[i] = max(best[i], v)
        out.append((t, float(sum(best))))
    return out
