"""GPC fit of issue 16 (seventh session): per-task ML-II, Anderson-accelerated EP, the distance-based EP stop and
the posterior from L^-1 (scipy's LAPACK), each against the path it replaces."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.labeler.gpc import GPCConfig, OneVsRestGPC, lapack, run_ep
from services.labeler.gpc import ep as gpc_ep
from services.labeler.gpc.ml2 import TaskFit, merged_trace


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # small matrices: OpenMP threads would cost more than they save on the shared machine
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _data(n=80, d=(6, 4), classes=4, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, sum(d)))
    W = rng.normal(size=(sum(d), classes))
    y = np.argmax(X @ W + 0.5 * rng.normal(size=(n, classes)), 1)
    return X, y


def _problem(log_alpha=3.0, beta_up=2.0, n=80):
    """K for the four one-vs-rest tasks at large alpha and long lengthscales: the prior is huge and nearly
    constant, where ML-II goes on well-separated classes and plain parallel EP converges slowly."""
    X, y = _data(n=n)
    gpc = OneVsRestGPC(4, (6, 4))
    D = gpc.kernel.sqdists(torch.from_numpy(X))
    th = gpc.init_theta(D)
    th[:, :2] = log_alpha
    th[:, 2:] += beta_up
    Y = torch.from_numpy(np.where(y[None] == np.arange(4)[:, None], 1.0, -1.0))
    return gpc.kernel.K(th, D), Y


def test_anderson_ep_reaches_the_plain_fixed_point_in_fewer_sweeps():
    K, Y = _problem()
    ref = run_ep(K, Y, tol=1e-11, max_iter=2000, accel=5)
    plain = run_ep(K, Y, tol=1e-10, max_iter=5000)
    fast = run_ep(K, Y, tol=1e-10, max_iter=5000, accel=5)
    assert plain.converged.all() and fast.converged.all()
    torch.testing.assert_close(fast.log_Z, ref.log_Z, atol=1e-8, rtol=0)
    torch.testing.assert_close(fast.nu, ref.nu, atol=1e-8, rtol=0)
    torch.testing.assert_close(fast.tau, ref.tau, atol=1e-10, rtol=1e-6)
    # measured 1199 against 237 sweeps summed over the four tasks
    assert fast.task_iters * 3 < plain.task_iters
    # where plain EP is already fast (the initial hyper-parameters) it costs about the same
    K0, _ = _problem(log_alpha=0.0, beta_up=0.0)
    p0, f0 = run_ep(K0, Y, tol=1e-10), run_ep(K0, Y, tol=1e-10, accel=5)
    torch.testing.assert_close(f0.log_Z, p0.log_Z, atol=1e-9, rtol=0)
    assert f0.task_iters <= 1.2 * p0.task_iters


def test_ep_stop_bounds_the_distance_to_the_fixed_point():
    # slow, monotone convergence (0.85-0.95 per sweep): a per-sweep change of tol leaves the sites ~10 tol
    # away; the stop divides the change by (1 - measured rate), so the sites end within tol
    K, Y = _problem()
    ref = run_ep(K, Y, tol=1e-11, max_iter=2000, accel=5)
    tol = 1e-5
    st = run_ep(K, Y, tol=tol, max_iter=5000)
    assert (st.rate > 0.6).all() and st.converged.all()
    dist = ((st.nu - ref.nu).abs() / (1 + ref.nu.abs())).amax(-1)
    assert (dist < tol).all()
    # and a warm start at the same point with the measured rate stops after one sweep, not before it knows
    again = run_ep(K, Y, None, st.tau, st.nu, tol=tol, rate0=st.rate)
    assert again.n_iter <= 2 and again.converged.all()


def test_posterior_from_the_inverse_equals_the_triangular_solve():
    if not lapack.usable(torch.zeros(1, dtype=torch.float64)):
        pytest.skip("scipy's LAPACK is not importable")
    K, Y = _problem(log_alpha=1.0, beta_up=0.5)
    st = run_ep(K, Y, tol=1e-8)
    tau = st.tau.clone()
    tau[1, :10] = 1e-12  # weak sites: 1 - (B^-1)_ii cancels, their variances come from the solve
    tau[2] = 0.0  # a cold start: no site information
    tau[3, ::2] = 0.0
    for t in (st.tau, tau):
        L0, mu0, var0 = gpc_ep._posterior_solve(K, t, st.nu)
        L1, mu1, var1, Linv = gpc_ep.posterior(K, t, st.nu, inverse=True)
        assert Linv is not None
        torch.testing.assert_close(var1, var0, rtol=1e-10, atol=0)
        torch.testing.assert_close(mu1, mu0, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(L1, L0, rtol=0, atol=1e-12)
        torch.testing.assert_close(
            Linv @ L0, torch.eye(K.shape[-1], dtype=K.dtype).expand_as(K), rtol=0, atol=1e-10
        )
    # the prediction factors and the gradient matrix from L^-1 equal those from L
    with_inv = st
    without = gpc_ep.EPState(**{**st.__dict__, "Linv": None})
    b1, W1 = gpc_ep.predictive_factors(K, with_inv)
    b0, W0 = gpc_ep.predictive_factors(K, without)
    torch.testing.assert_close(b1, b0, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(W1, W0, rtol=1e-9, atol=1e-12)
    A1 = gpc_ep.log_marginal_grad_matrix(K, with_inv)
    A0 = gpc_ep.log_marginal_grad_matrix(K, without)
    torch.testing.assert_close(A1, A0, rtol=1e-9, atol=1e-12)


def test_lapack_factors_and_a_failed_factorisation():
    rng = np.random.default_rng(1)
    A = torch.from_numpy(rng.normal(size=(3, 40, 40)))
    B = A @ A.mT / 40 + torch.eye(40, dtype=torch.float64)
    ref = torch.linalg.cholesky(B)
    L, Linv = lapack.cholesky_and_inverse(B.clone())
    torch.testing.assert_close(L, ref, rtol=0, atol=1e-13)
    assert float(Linv.triu(1).abs().max()) == 0.0
    torch.testing.assert_close(
        lapack.inverse_from_inverse_factor(Linv), torch.linalg.inv(B), rtol=0, atol=1e-12
    )
    bad = B.clone()
    bad[1] -= 10 * torch.eye(40, dtype=torch.float64)  # indefinite
    assert lapack.cholesky_and_inverse(bad) is None


def test_per_task_fit_is_the_same_on_any_number_of_workers():
    # each task's whole fit (start EP, L-BFGS-B, final EP) runs in one thread on its own: the workers only
    # decide which thread, so 1, 2 or 3 of them give the same answer to the last bit
    X, y = _data()
    runs = []
    for workers in (1, 2, 3):
        cfg = GPCConfig(fit_workers=workers, num_threads=1, small_problem=1)
        gpc = OneVsRestGPC(4, (6, 4), config=cfg)
        info = gpc.fit(X, y, optimize=True)
        runs.append((gpc.theta.numpy(), np.array(info["log_marginal_likelihood_after"]), info))
        assert gpc._workers == workers
    for theta, lz, _ in runs[1:]:
        np.testing.assert_array_equal(theta, runs[0][0])
        np.testing.assert_array_equal(lz, runs[0][1])
    info = runs[0][2]
    assert info["n_objective_evals"] == sum(info["n_objective_evals_per_task"]) == len(info["ep_iterations"])
    assert info["n_lbfgs_iter"] == sum(info["n_lbfgs_iter_per_task"])
    assert (
        np.array(info["log_marginal_likelihood_after"]) > np.array(info["log_marginal_likelihood_before"])
    ).all()
    # the merged trace ends at the kept optimum (ML-II's best point, before the final EP's tightening)
    trace = info["trace"]
    assert len(trace) == info["n_objective_evals"]
    assert trace[-1][1] == pytest.approx(sum(info["log_marginal_likelihood_after"]), abs=1e-3)


def test_merged_trace_keeps_each_tasks_best_so_far():
    a = TaskFit(None, None, -10.0, 0, trace=[(0.1, -10.0), (0.3, -8.0), (0.5, -9.0)])
    b = TaskFit(None, None, -20.0, 0, trace=[(0.2, -20.0), (0.4, -15.0)])
    assert merged_trace([a, b]) == [(0.1, -30.0), (0.2, -30.0), (0.3, -28.0), (0.4, -23.0), (0.5, -23.0)]


def test_lbfgs_stopped_on_a_small_decrease_with_a_steep_gradient_is_restarted(monkeypatch):
    # the first L-BFGS-B run is cut short and reported as a relative-decrease stop (what a short step after a
    # rejected far trial point does): the task restarts from its best point and reaches the same optimum
    import scipy.optimize

    from services.labeler.gpc import ml2

    X, y = _data()
    ref = OneVsRestGPC(4, (6, 4)).fit(X, y, optimize=True)
    real = scipy.optimize.minimize
    calls = []

    def cut_short(fun, x0, **kw):
        calls.append(x0.copy())
        if len(calls) % 2 == 1:  # every task's first run: two iterations, then "converged"
            res = real(fun, x0, **{**kw, "options": {**kw["options"], "maxiter": 2}})
            res.message = "CONVERGENCE: RELATIVE REDUCTION OF F <= FACTR*EPSMCH"
            return res
        return real(fun, x0, **kw)

    monkeypatch.setattr(scipy.optimize, "minimize", cut_short)
    fits = []
    monkeypatch.setattr(ml2, "TaskFit", lambda *a, **k: fits.append(TaskFit(*a, **k)) or fits[-1])
    got = OneVsRestGPC(4, (6, 4)).fit(X, y, optimize=True)
    assert len(calls) == 8 and all(f.n_restarts == 1 for f in fits)
    np.testing.assert_allclose(
        got["log_marginal_likelihood_after"], ref["log_marginal_likelihood_after"], atol=1e-3
    )
