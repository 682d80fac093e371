"""Expectation Propagation for GP classification, batched over C independent binary problems.

GPML (Rasmussen and Williams 2006) Algorithm 3.5 in its *parallel* form: every site is updated from its
cavity at once, then the posterior is recomputed through the Cholesky factor of B = I + S^1/2 K S^1/2
(S = diag(tau_site)), which has eigenvalues >= 1 and so never needs jitter in float64. All tensors carry a
leading task axis: K is (C, n, n), sites are (C, n). The C one-vs-rest problems share n but not K (each has
its own hyper-parameters), so one batched Cholesky serves all of them.

Parallel updates converge to the same fixed point as the sequential sweep; for log-concave sites like the
probit they are usually as fast, and a per-task damping kicks in if a task oscillates.

log Z_EP is GPML eq. 3.65 written as in Algorithm 3.5 (terms 3.73/3.74), with no term that diverges when a
site precision tends to zero. Its gradient is GPML eq. 5.27,
    d log Z_EP / d theta = 1/2 tr((b b^T - S^1/2 B^-1 S^1/2) dK/dtheta),  b = nu - S^1/2 B^-1 S^1/2 K nu,
exact at convergence because log Z_EP is stationary in the site parameters there.
Prediction is Algorithm 3.6: mean k*^T b, variance k** - ||L^-1 S^1/2 k*||^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .likelihoods import Probit

MIN_SITE_PRECISION = 1e-12  # probit sites are positive in exact arithmetic; guard round-off
DAMPING_SHRINK = 0.5  # a task whose site change grows is damped by this factor...
MIN_DAMPING = 0.1  # ...down to this


class EPError(RuntimeError):
    """EP could not produce a valid posterior (non-finite values or failed Cholesky)."""


@dataclass
class EPState:
    """A converged (or stopped) EP approximation for C tasks."""

    tau: torch.Tensor  # (C, n) site precisions, S = diag(tau)
    nu: torch.Tensor  # (C, n) site natural means
    tau_cav: torch.Tensor  # (C, n) cavity precisions
    nu_cav: torch.Tensor  # (C, n) cavity natural means
    L: torch.Tensor  # (C, n, n) lower Cholesky factor of B
    mu: torch.Tensor  # (C, n) posterior marginal means
    var: torch.Tensor  # (C, n) posterior marginal variances
    log_Z: torch.Tensor  # (C,) log Z_EP
    n_iter: int
    task_iters: int  # posterior recomputations summed over tasks (the cost)
    max_change: torch.Tensor  # (C,) last relative site change
    converged: torch.Tensor  # (C,) bool

    _TENSORS = ("tau", "nu", "tau_cav", "nu_cav", "L", "mu", "var", "log_Z", "max_change", "converged")

    @staticmethod
    def cat(states: list[EPState]) -> EPState:
        """Join states of disjoint task shards (in order) into one; n_iter is the slowest shard's."""
        if len(states) == 1:
            return states[0]
        kw = {k: torch.cat([getattr(s, k) for s in states]) for k in EPState._TENSORS}
        return EPState(
            **kw, n_iter=max(s.n_iter for s in states), task_iters=sum(s.task_iters for s in states)
        )


def _cholesky(B: torch.Tensor) -> torch.Tensor:
    L, info = torch.linalg.cholesky_ex(B)
    if bool((info == 0).all()):
        return L
    eye = torch.eye(B.shape[-1], dtype=B.dtype, device=B.device)
    for jitter in (1e-10, 1e-8, 1e-6):
        L, info = torch.linalg.cholesky_ex(B + jitter * eye)
        if bool((info == 0).all()):
            return L
    raise EPError(
        f"Cholesky of B = I + S^1/2 K S^1/2 failed for tasks {torch.nonzero(info).flatten().tolist()}"
    )


def posterior(K: torch.Tensor, tau: torch.Tensor, nu: torch.Tensor):
    """Posterior marginals of N(f | 0, K) times the Gaussian sites: (L, mu, var)."""
    sS = torch.sqrt(tau)
    B = sS[:, :, None] * K * sS[:, None, :]
    B.diagonal(dim1=-2, dim2=-1).add_(1.0)
    L = _cholesky(B)
    V = torch.linalg.solve_triangular(L, sS[:, :, None] * K, upper=False)  # L^-1 S^1/2 K
    var = K.diagonal(dim1=-2, dim2=-1) - (V * V).sum(-2)
    # Sigma nu = K nu - V^T (V nu): Sigma = K - V^T V
    mu = (K @ nu[:, :, None] - V.transpose(-1, -2) @ (V @ nu[:, :, None]))[..., 0]
    return L, mu, var.clamp_min(torch.finfo(K.dtype).tiny)


def run_ep(
    K: torch.Tensor,
    y: torch.Tensor,
    likelihood: Probit | None = None,
    tau0: torch.Tensor | None = None,
    nu0: torch.Tensor | None = None,
    tol: float = 1e-6,
    max_iter: int = 200,
    damping: float = 1.0,
) -> EPState:
    """Parallel EP to convergence: max relative change of any site parameter below ``tol`` for every task.

    K: (C, n, n) float64 prior covariances; y: (C, n) targets in {-1, +1}; tau0/nu0: warm start (C, n).
    """
    if K.ndim != 3 or K.shape[-1] != K.shape[-2]:
        raise ValueError(f"K: expected (C, n, n), got {tuple(K.shape)}")
    if y.shape != K.shape[:2]:
        raise ValueError(f"y: expected shape {tuple(K.shape[:2])}, got {tuple(y.shape)}")
    lik = likelihood or Probit()
    C, n = y.shape
    tau = torch.zeros(C, n, dtype=K.dtype, device=K.device) if tau0 is None else tau0.clone()
    nu = torch.zeros_like(tau) if nu0 is None else nu0.clone()
    step = torch.full((C, 1), float(damping), dtype=K.dtype, device=K.device)
    prev_change = torch.full((C,), float("inf"), dtype=K.dtype, device=K.device)
    # final quantities of each task, filled in as tasks converge; only unconverged tasks are recomputed
    out = {k: torch.empty_like(tau) for k in ("tau_cav", "nu_cav", "mu", "var", "log_Zh")}
    L_out = torch.empty_like(K)
    change = torch.full((C,), float("inf"), dtype=K.dtype, device=K.device)
    active = torch.arange(C, device=K.device)
    it = work = 0
    while True:
        Ka, ya = (K, y) if active.numel() == C else (K[active], y[active])
        ta, na = tau[active], nu[active]
        L, mu, var = posterior(Ka, ta, na)
        work += int(active.numel())
        tau_cav = (1.0 / var - ta).clamp_min(MIN_SITE_PRECISION)
        nu_cav = mu / var - na
        log_Zh, mu_hat, var_hat = lik.moments(ya, nu_cav / tau_cav, 1.0 / tau_cav)
        tau_new = (1.0 / var_hat - tau_cav).clamp_min(MIN_SITE_PRECISION)
        nu_new = mu_hat / var_hat - nu_cav
        ch = torch.maximum(
            ((tau_new - ta).abs() / (1.0 + ta.abs())).amax(-1),
            ((nu_new - na).abs() / (1.0 + na.abs())).amax(-1),
        )
        if not bool(torch.isfinite(ch).all()):
            raise EPError("EP produced non-finite site parameters")
        change[active] = ch
        done = (ch < tol) | (it >= max_iter)
        for k, v in (("tau_cav", tau_cav), ("nu_cav", nu_cav), ("mu", mu), ("var", var), ("log_Zh", log_Zh)):
            out[k][active] = v
        L_out[active] = L
        if bool(done.all()):
            break
        keep = ~done
        a = active[keep]
        # a growing change means the parallel update overshoots: damp that task
        grow = ch[keep] > prev_change[a]
        step[a[grow]] = (step[a[grow]] * DAMPING_SHRINK).clamp_min(MIN_DAMPING)
        prev_change[a] = ch[keep]
        tau[a] = ta[keep] + step[a] * (tau_new[keep] - ta[keep])
        nu[a] = na[keep] + step[a] * (nu_new[keep] - na[keep])
        active = a
        it += 1
    log_Z = log_marginal(tau, nu, out["tau_cav"], out["nu_cav"], L_out, out["mu"], out["log_Zh"])
    return EPState(
        tau,
        nu,
        out["tau_cav"],
        out["nu_cav"],
        L_out,
        out["mu"],
        out["var"],
        log_Z,
        it,
        work,
        change,
        change < tol,
    )


def log_marginal(tau, nu, tau_cav, nu_cav, L, mu, log_Zh) -> torch.Tensor:
    """log Z_EP (GPML eq. 3.65 in the stable form of Algorithm 3.5), per task."""
    t = tau_cav + tau
    return (
        log_Zh.sum(-1)
        + 0.5 * torch.log1p(tau / tau_cav).sum(-1)
        - torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)
        + 0.5 * (nu * mu).sum(-1)  # nu^T Sigma nu
        - 0.5 * (nu * nu / t).sum(-1)
        + 0.5 * (nu_cav * (tau / tau_cav * nu_cav - 2.0 * nu) / t).sum(-1)
    )


def predictive_factors(K: torch.Tensor, state: EPState) -> tuple[torch.Tensor, torch.Tensor]:
    """b = nu - S^1/2 B^-1 S^1/2 K nu (C, n) and W = L^-1 S^1/2 (C, n, n): mean = k*^T b, var = k** - ||W k*||^2."""
    sS = torch.sqrt(state.tau)
    Knu = (K @ state.nu[:, :, None])[..., 0]
    b = state.nu - sS * torch.cholesky_solve((sS * Knu)[:, :, None], state.L)[..., 0]
    W = torch.linalg.solve_triangular(state.L, torch.diag_embed(sS), upper=False)
    return b, W


def log_marginal_grad_matrix(K: torch.Tensor, state: EPState) -> torch.Tensor:
    """A = b b^T - S^1/2 B^-1 S^1/2, so that d log Z_EP / d theta = 1/2 sum(A * dK/dtheta) (GPML eq. 5.27).

    B^-1 comes from the Cholesky factor EP already has (potri, ~2/3 n^3): cheaper than forming L^-1 S^1/2 with a
    triangular solve and squaring it (n^3 + 2 n^3), which only prediction needs.
    """
    sS = torch.sqrt(state.tau)
    Binv = torch.cholesky_inverse(state.L)
    Knu = (K @ state.nu[:, :, None])[..., 0]
    b = state.nu - sS * (Binv @ (sS * Knu)[:, :, None])[..., 0]
    return b[:, :, None] * b[:, None, :] - sS[:, :, None] * Binv * sS[:, None, :]


class LowerTriangularRight:
    """Products A @ W^T with W a batch of lower-triangular matrices (C, n, n), skipping W's zero upper part.

    W is cut into ``panels`` row panels; panel i (rows r_i..r_i+1) only has columns < r_i+1, so row i of the
    product is one GEMM over that prefix of A's columns: (p + 1) / 2p of a full GEMM (9/16 for 8 panels), with
    no recursion and no concatenation in ``sq_row_norms`` (measured ~20% faster than a 2 x 2 recursive split at
    n = 524). The panels are made contiguous once, at construction.
    """

    def __init__(self, W: torch.Tensor, panels: int = 8):
        n = W.shape[-1]
        p = max(1, min(int(panels), n))
        self.edges = [round(n * i / p) for i in range(p + 1)]
        # panel i transposed: (C, stop_i, stop_i - start_i), the prefix of columns that can be non-zero
        self.panels = [W[..., a:b, :b].transpose(-1, -2).contiguous() for a, b in self._ranges()]

    def _ranges(self):
        return zip(self.edges[:-1], self.edges[1:], strict=True)

    def matmul_t(self, A: torch.Tensor) -> torch.Tensor:
        """A @ W^T for A (C, m, n)."""
        return torch.cat([A[..., :b] @ P for (_, b), P in zip(self._ranges(), self.panels, strict=True)], -1)

    def sq_row_norms(self, A: torch.Tensor) -> torch.Tensor:
        """||W a||^2 for every row a of A (C, m, n) -> (C, m)."""
        acc = None
        for (_, b), P in zip(self._ranges(), self.panels, strict=True):
            y = (A[..., :b] @ P).square_().sum(-1)
            acc = y if acc is None else acc.add_(y)
        return acc


def predict_latent(
    Ks: torch.Tensor, kss: torch.Tensor, b: torch.Tensor, W: torch.Tensor | LowerTriangularRight
) -> tuple[torch.Tensor, torch.Tensor]:
    """Latent mean and variance at test points (Algorithm 3.6). Ks: (C, m, n) test-train kernel; kss: (C, m).

    W is lower triangular (L^-1 S^1/2); pass it wrapped in LowerTriangularRight to reuse the split blocks.
    """
    mean = (Ks @ b[:, :, None])[..., 0]
    tri = W if isinstance(W, LowerTriangularRight) else LowerTriangularRight(W)
    var = (kss - tri.sq_row_norms(Ks)).clamp_min(0.0)
    return mean, var
