"""Expectation Propagation for GP classification, batched over C independent binary problems.

GPML (Rasmussen and Williams 2006) Algorithm 3.5 in its *parallel* form: every site is updated from its
cavity at once, then the posterior is recomputed through the Cholesky factor of B = I + S^1/2 K S^1/2
(S = diag(tau_site)), which has eigenvalues >= 1 and so never needs jitter in float64. All tensors carry a
leading task axis: K is (C, n, n), sites are (C, n). The C one-vs-rest problems share n but not K (each has
its own hyper-parameters), so one batched Cholesky serves all of them.

Parallel updates converge to the same fixed point as the sequential sweep; for log-concave sites like the
probit they are usually as fast, and a per-task damping kicks in if a task oscillates. Where the prior is large
and nearly constant (ML-II drives alpha up on well-separated classes: K ~ 7e5 everywhere) they converge slowly
and monotonically, along one direction (measured: each sweep shrinks the error by 0.85, the error direction the
same to a cosine of 0.99999; 90 sweeps to 1e-9). ``accel`` > 0 applies Anderson acceleration (type II, that
many past sweeps) to the site update, which extrapolates along such a direction: the same fixed point in half to
a third of the sweeps there, about as many where plain EP is already fast (tests).

log Z_EP is GPML eq. 3.65 written as in Algorithm 3.5 (terms 3.73/3.74), with no term that diverges when a
site precision tends to zero. Its gradient is GPML eq. 5.27,
    d log Z_EP / d theta = 1/2 tr((b b^T - S^1/2 B^-1 S^1/2) dK/dtheta),  b = nu - S^1/2 B^-1 S^1/2 K nu,
exact at convergence because log Z_EP is stationary in the site parameters there.
Prediction is Algorithm 3.6: mean k*^T b, variance k** - ||L^-1 S^1/2 k*||^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import lapack
from .likelihoods import Probit

MIN_SITE_PRECISION = 1e-12  # probit sites are positive in exact arithmetic; guard round-off
DAMPING_SHRINK = 0.5  # a task whose site change grows is damped by this factor...
MIN_DAMPING = 0.1  # ...down to this
MAX_RATE = 0.99  # estimated contraction per sweep is capped here (distance <= 100 x the change)
WEAK_SITE = 1e-2  # tau_i var_i below this: var_i by the triangular solve (1 - (B^-1)_ii would cancel)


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
    max_change: torch.Tensor  # (C,) last relative site change / (1 - rate): distance to the fixed point
    converged: torch.Tensor  # (C,) bool
    rate: torch.Tensor | None = None  # (C,) contraction of a plain sweep as last measured (0: not measured)
    Linv: torch.Tensor | None = None  # (C, n, n) L^-1 where the posterior formed it (posterior(inverse=True))

    _TENSORS = ("tau", "nu", "tau_cav", "nu_cav", "L", "mu", "var", "log_Z", "max_change", "converged")

    @staticmethod
    def cat(states: list[EPState]) -> EPState:
        """Join states of disjoint task shards (in order) into one; n_iter is the slowest shard's."""
        if len(states) == 1:
            return states[0]
        kw = {k: torch.cat([getattr(s, k) for s in states]) for k in EPState._TENSORS}
        for opt in ("rate", "Linv"):
            if all(getattr(s, opt) is not None for s in states):
                kw[opt] = torch.cat([getattr(s, opt) for s in states])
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


def posterior(K: torch.Tensor, tau: torch.Tensor, nu: torch.Tensor, inverse: bool = False):
    """Posterior marginals of N(f | 0, K) times the Gaussian sites: (L, mu, var), and L^-1 as a fourth value
    when ``inverse`` (None where it was not formed).

    On the CPU in float64 the variances come from diag(B^-1) (``lapack.py``: a Cholesky and a triangular
    inverse, 2/3 n^3, instead of a Cholesky and a full triangular solve, 4/3 n^3), with the textbook form for
    the sites where that subtraction would cancel (``WEAK_SITE``); elsewhere, and if that Cholesky fails, the
    textbook form throughout (torch, with jitter when needed).
    """
    if lapack.usable(K):
        out = _posterior_from_inverse(K, tau, nu)
        if out is not None:
            return out if inverse else out[:3]
    L, mu, var = _posterior_solve(K, tau, nu)
    return (L, mu, var, None) if inverse else (L, mu, var)


def _posterior_from_inverse(K, tau, nu):
    """(L, mu, var, L^-1) from L^-1: tau_i var_i = 1 - (B^-1)_ii (S^1/2 Sigma S^1/2 = I - B^-1 exactly), and
    mu = Sigma nu = K (nu - S^1/2 B^-1 S^1/2 K nu). None when the Cholesky fails."""
    sS = torch.sqrt(tau)
    B = sS[:, :, None] * K * sS[:, None, :]
    B.diagonal(dim1=-2, dim2=-1).add_(1.0)
    factors = lapack.cholesky_and_inverse(B)
    if factors is None:
        return None
    L, Linv = factors
    q = 1.0 - Linv.square().sum(-2)  # tau_i var_i
    var = q / tau
    weak = ~(q >= WEAK_SITE)  # also tau = 0 (0 / 0)
    for c in weak.any(-1).nonzero()[:, 0].tolist():
        if bool((tau[c] == 0).all()):  # no site information at all (a cold start): the prior
            var[c] = K[c].diagonal()
            continue
        J = weak[c].nonzero()[:, 0]
        VJ = Linv[c] @ (sS[c, :, None] * K[c][:, J])  # those columns of L^-1 S^1/2 K
        var[c, J] = K[c].diagonal()[J] - VJ.square().sum(0)
    Knu = K @ nu[:, :, None]
    w = Linv.mT @ (Linv @ (sS[:, :, None] * Knu))  # B^-1 S^1/2 K nu
    mu = (K @ (nu[:, :, None] - sS[:, :, None] * w))[..., 0]
    return L, mu, var.clamp_min(torch.finfo(K.dtype).tiny), Linv


def _posterior_solve(K, tau, nu):
    """(L, mu, var) the textbook way: V = L^-1 S^1/2 K, var = diag(K) - diag(V^T V)."""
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
    accel: int = 0,
    rate0: torch.Tensor | None = None,
) -> EPState:
    """Parallel EP to convergence: for every task, the largest relative change of a site parameter in one
    sweep, divided by (1 - the measured contraction rate of a plain sweep), below ``tol``.

    The division makes ``tol`` bound the distance to the fixed point rather than the last step: where EP
    contracts by 0.85 a sweep, a change of 1e-4 leaves the sites ~6e-4 away, and at K ~ 7e5 that put the
    ML-II gradient off by ~1 (it is ~1e-3 at the optimum). The rate is measured from two plain sweeps, or
    taken from ``rate0`` (a warm start's ``EPState.rate``) until then; without either it is 0 (the plain test).

    K: (C, n, n) float64 prior covariances; y: (C, n) targets in {-1, +1}; tau0/nu0: warm start (C, n).
    accel: Anderson acceleration over this many past sweeps (0: plain damped updates); see ``_Anderson``.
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
    Linv_out, Linv_ok = None, True  # L^-1 of every task's last posterior, if each one formed it
    change = torch.full((C,), float("inf"), dtype=K.dtype, device=K.device)
    active = torch.arange(C, device=K.device)
    aa = _Anderson(C, n, int(accel), K.dtype, K.device) if accel > 0 else None
    # contraction of a plain sweep, per task (from the warm start's state when given): the distance to the
    # fixed point is about change / (1 - rate), which is what ``tol`` bounds
    rate = torch.zeros(C, dtype=K.dtype, device=K.device) if rate0 is None else rate0.clone()
    plain = torch.zeros(C, dtype=torch.bool, device=K.device)  # the last step was a plain one
    it = work = 0
    while True:
        Ka, ya = (K, y) if active.numel() == C else (K[active], y[active])
        ta, na = tau[active], nu[active]
        L, mu, var, Linv = posterior(Ka, ta, na, inverse=True)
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
        # a plain step that shrank the change measures the contraction
        pa = plain[active] & (ch < prev_change[active])
        rate[active[pa]] = (ch[pa] / prev_change[active[pa]]).clamp_max(MAX_RATE)
        dist = ch / (1.0 - rate[active])
        change[active] = dist
        done = (dist < tol) | (it >= max_iter)
        for k, v in (("tau_cav", tau_cav), ("nu_cav", nu_cav), ("mu", mu), ("var", var), ("log_Zh", log_Zh)):
            out[k][active] = v
        L_out[active] = L
        if Linv is None:
            Linv_ok = False
        elif Linv_ok:
            if Linv_out is None:
                Linv_out = torch.zeros_like(K)
            Linv_out[active] = Linv
        if bool(done.all()):
            break
        keep = ~done
        a = active[keep]
        # a growing change means the parallel update overshoots: damp that task (after an extrapolated step,
        # the extrapolation is what overshot: its history is dropped instead)
        grow = ch[keep] > prev_change[a]
        if aa is not None:
            grow = aa.overshot(a, grow)
        step[a[grow]] = (step[a[grow]] * DAMPING_SHRINK).clamp_min(MIN_DAMPING)
        prev_change[a] = ch[keep]
        if aa is None:
            tau[a] = ta[keep] + step[a] * (tau_new[keep] - ta[keep])
            nu[a] = na[keep] + step[a] * (nu_new[keep] - na[keep])
        else:
            tau[a], nu[a] = aa.step(a, ta[keep], na[keep], tau_new[keep], nu_new[keep], step[a])
        plain[a] = True if aa is None else ~aa.extrapolated[a]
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
        rate,
        Linv_out if Linv_ok else None,
    )


class _Anderson:
    """Anderson acceleration (type II, Walker and Ni 2011) of the parallel EP update, per task.

    x = (tau, nu) are the sites, r = G(x) - x the update EP's moment matching proposes. With the last ``memory``
    differences dX, dR of x and r, gamma = argmin ||r - dR gamma|| (rows scaled by each block's mean |x|, so tau
    and nu weigh alike) and x_next = x + beta r - (dX + beta dR) gamma, beta the task's damping; gamma = 0 (no
    history) is the plain update. Fixed points are unchanged: the update is zero exactly where r is. Safeguards:
    an extrapolated step that would make a site precision non-positive is replaced by the plain one, and a task
    whose change grew after an extrapolated step starts its history again.
    """

    def __init__(self, C: int, n: int, memory: int, dtype, device):
        self.m, self.n = memory, n
        z = {"dtype": dtype, "device": device}
        self.dX = torch.zeros(C, memory, 2 * n, **z)
        self.dR = torch.zeros(C, memory, 2 * n, **z)
        self.last_x = torch.zeros(C, 2 * n, **z)
        self.last_r = torch.zeros(C, 2 * n, **z)
        zi = {"dtype": torch.long, "device": device}
        self.count, self.pos = torch.zeros(C, **zi), torch.zeros(C, **zi)
        self.has_last = torch.zeros(C, dtype=torch.bool, device=device)
        self.extrapolated = torch.zeros(C, dtype=torch.bool, device=device)

    def overshot(self, a: torch.Tensor, grow: torch.Tensor) -> torch.Tensor:
        """Tasks a whose change grew: drop the history of those that took an extrapolated step; the rest
        (plain steps that overshot) are returned to be damped."""
        ex = self.extrapolated[a]
        reset = a[grow & ex]
        self.count[reset] = 0
        self.pos[reset] = 0
        self.has_last[reset] = False
        return grow & ~ex

    def step(self, a, tau, nu, tau_new, nu_new, beta):
        n = self.n
        x = torch.cat([tau, nu], -1)
        r = torch.cat([tau_new - tau, nu_new - nu], -1)
        hl = self.has_last[a]
        if bool(hl.any()):
            u = a[hl]
            p = self.pos[u]
            self.dX[u, p] = x[hl] - self.last_x[u]
            self.dR[u, p] = r[hl] - self.last_r[u]
            self.pos[u] = (p + 1) % self.m
            self.count[u] = (self.count[u] + 1).clamp_max(self.m)
        self.last_x[a], self.last_r[a], self.has_last[a] = x, r, True
        new = x + beta * r
        self.extrapolated[a] = False
        use = self.count[a] > 0
        if bool(use.any()):
            u = a[use]
            cols = (torch.arange(self.m, device=x.device)[None, :] < self.count[u][:, None]).to(x.dtype)
            xs = x[use]
            scale = torch.cat(
                [
                    xs[:, :n].abs().mean(-1, keepdim=True).expand(-1, n),
                    xs[:, n:].abs().mean(-1, keepdim=True).expand(-1, n),
                ],
                -1,
            )
            w = 1.0 / scale.clamp_min(torch.finfo(x.dtype).tiny)
            R = (self.dR[u] * cols[:, :, None] * w[:, None, :]).transpose(-1, -2)  # (A, 2n, m)
            # minimum-norm least squares: unused (zero) history columns get gamma = 0
            gamma = torch.linalg.lstsq(R, (r[use] * w)[:, :, None], driver="gelsd").solution
            b = beta[use]
            corr = ((self.dX[u] + b[:, :, None] * self.dR[u]) * cols[:, :, None]).transpose(-1, -2) @ gamma
            cand = xs + b * r[use] - corr[..., 0]
            ok = (cand[:, :n] > 0).all(-1) & torch.isfinite(cand).all(-1)
            new[use.nonzero()[ok, 0]] = cand[ok]
            self.extrapolated[u[ok]] = True
            bad = u[~ok]
            self.count[bad] = 0
            self.pos[bad] = 0
        return new[:, :n], new[:, n:]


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
    if state.Linv is not None:
        W = state.Linv * sS[:, None, :]
        b = state.nu - (W.mT @ (W @ Knu[:, :, None]))[..., 0]  # W^T W = S^1/2 B^-1 S^1/2
        return b, W
    b = state.nu - sS * torch.cholesky_solve((sS * Knu)[:, :, None], state.L)[..., 0]
    W = torch.linalg.solve_triangular(state.L, torch.diag_embed(sS), upper=False)
    return b, W


def log_marginal_grad_matrix(K: torch.Tensor, state: EPState) -> torch.Tensor:
    """A = b b^T - S^1/2 B^-1 S^1/2, so that d log Z_EP / d theta = 1/2 sum(A * dK/dtheta) (GPML eq. 5.27).

    B^-1 comes from the factor EP already has: L^-T L^-1 from its L^-1 (lauum, n^3/3) where the posterior
    formed it, else potri on L (~2/3 n^3); either is cheaper than forming L^-1 S^1/2 with a triangular solve
    and squaring it (n^3 + 2 n^3).
    """
    sS = torch.sqrt(state.tau)
    if state.Linv is not None:
        Binv = lapack.inverse_from_inverse_factor(state.Linv)
    else:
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
