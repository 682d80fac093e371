"""GPC with EP: against GPy's EP, analytic gradient vs finite differences, ML-II, streaming, persistence."""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import pytest
import torch

from services.labeler.gpc import BinaryGPC, OneVsRestGPC, ProductRBF, run_ep
from services.labeler.gpc.ep import log_marginal_grad_matrix

GPy = pytest.importorskip("GPy")
from GPy.inference.latent_function_inference.expectation_propagation import EP as GPyEP  # noqa: E402

D1, D2 = 3, 2  # two feature blocks, like [fc7_RGB, fc7_D]


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # the machine's cores are shared: thread synchronisation on small tensors costs more than it saves
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _data(n=40, m=25, seed=0, classes=3):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, D1 + D2))
    score = np.stack([X[:, 0] + 0.5 * X[:, 3], -X[:, 0] + X[:, 1], X[:, 4] - 0.5 * X[:, 2]][:classes], 1)
    y = np.argmax(score + 0.4 * rng.normal(size=score.shape), 1)
    return X, y, rng.normal(size=(m, D1 + D2))


def _gpy_model(X, y01, a1, b1, a2, b2):
    k = GPy.kern.RBF(D1, variance=a1**2, lengthscale=b1, active_dims=list(range(D1))) * GPy.kern.RBF(
        D2, variance=a2**2, lengthscale=b2, active_dims=list(range(D1, D1 + D2))
    )
    # nested: EP is rerun at every hyper-parameter value; a tiny epsilon runs it to convergence
    ep = GPyEP(ep_mode="nested", epsilon=1e-20, max_iters=500)
    return GPy.models.GPClassification(X, y01[:, None].astype(float), kernel=k, inference_method=ep)


def _fixed_theta(gpc, theta):
    t = torch.tensor(theta, dtype=torch.float64)
    gpc.init_theta = lambda D: t.clone()  # fit(optimize=False) then keeps these hyper-parameters


def test_ep_matches_gpy_log_marginal_likelihood_and_predictions():
    X, y, Xs = _data()
    hyp = [
        (1.3, 1.7, 0.9, 1.1),
        (0.7, 2.5, 1.6, 0.8),
        (2.0, 1.0, 1.0, 3.0),
    ]  # (alpha_I, beta_I, alpha_D, beta_D)
    gpc = OneVsRestGPC(3, (D1, D2))
    _fixed_theta(gpc, [[np.log(a1), np.log(a2), np.log(b1), np.log(b2)] for a1, b1, a2, b2 in hyp])
    info = gpc.fit(X, y, optimize=False)
    P64 = gpc.predict_proba(Xs, dtype=torch.float64)
    P32 = gpc.predict_proba(Xs)  # the default float32 streaming path
    for c, (a1, b1, a2, b2) in enumerate(hyp):
        m = _gpy_model(X, (y == c).astype(int), a1, b1, a2, b2)
        assert info["log_marginal_likelihood_after"][c] == pytest.approx(m.log_likelihood(), abs=1e-4)
        p_gpy = m.predict(Xs)[0][:, 0]
        np.testing.assert_allclose(P64[:, c], p_gpy, atol=1e-4)
        np.testing.assert_allclose(P32[:, c], p_gpy, atol=1e-4)
        assert np.ptp(p_gpy) > 0.3  # the comparison is not between two flat answers


def test_analytic_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    n = 30
    X = torch.tensor(rng.normal(size=(n, D1 + D2)))
    kern = ProductRBF((D1, D2))
    D = kern.sqdists(X)
    Y = torch.tensor(np.where(rng.normal(size=(2, n)) + X[:, 0].numpy() > 0, 1.0, -1.0))
    theta = torch.tensor([[0.3, -0.2, 0.5, 0.1], [0.8, 0.4, -0.3, 0.2]], dtype=torch.float64)
    K = kern.K(theta, D)
    st = run_ep(K, Y, tol=1e-12, max_iter=1000)
    assert bool(st.converged.all())
    g = 0.5 * kern.grad_contract(theta, D, K, log_marginal_grad_matrix(K, st))
    h = 1e-5
    fd = torch.zeros_like(g)
    for p in range(theta.shape[1]):
        tp, tm = theta.clone(), theta.clone()
        tp[:, p] += h
        tm[:, p] -= h
        fp = run_ep(kern.K(tp, D), Y, tol=1e-12, max_iter=1000).log_Z
        fm = run_ep(kern.K(tm, D), Y, tol=1e-12, max_iter=1000).log_Z
        fd[:, p] = (fp - fm) / (2 * h)
    torch.testing.assert_close(g, fd, atol=1e-6, rtol=1e-5)


def test_optimisation_raises_marginal_likelihood_and_reaches_gpy_optimum():
    X, y, Xs = _data(n=60, seed=3)
    gpc = OneVsRestGPC(3, (D1, D2))
    info = gpc.fit(X, y, optimize=True)
    before = np.array(info["log_marginal_likelihood_before"])
    after = np.array(info["log_marginal_likelihood_after"])
    assert (after >= before - 1e-9).all() and (after - before).sum() > 1.0
    # GPy's own ML-II (L-BFGS-B, nested EP) from the same start ends at the same marginal likelihood
    th0 = gpc.init_theta(gpc.kernel.sqdists(torch.from_numpy(X)))[0].numpy()
    a1, a2, b1, b2 = np.exp(th0)
    m = _gpy_model(X, (y == 0).astype(int), a1, b1, a2, b2)
    m.optimize("lbfgsb", max_iters=1000)
    assert after[0] == pytest.approx(m.log_likelihood(), abs=2e-3)
    assert after[0] - before[0] > 0.5


def test_predict_from_float16_memmap_in_chunks_equals_in_memory(tmp_path):
    X, y, _ = _data(n=50, seed=4)
    gpc = OneVsRestGPC(3, (D1, D2))
    gpc.fit(X, y, optimize=False)
    rng = np.random.default_rng(5)
    Xu = rng.normal(size=(1003, D1 + D2)).astype(np.float16)
    path = tmp_path / "feat.f16"
    Xu.tofile(path)
    mm = np.memmap(path, dtype=np.float16, mode="r", shape=Xu.shape)
    P_mm = gpc.predict_proba(mm, chunk_size=97)
    P_ram = gpc.predict_proba(Xu.astype(np.float32), chunk_size=5000)
    assert P_mm.shape == (1003, 3) and P_mm.dtype == np.float32
    np.testing.assert_allclose(P_mm, P_ram, atol=1e-6)
    assert ((P_mm >= 0) & (P_mm <= 1)).all()


def test_streamed_prediction_equals_dense_algorithm_3_6():
    # the streamed path (shared distances, reused buffers, triangular-split variance) against the textbook
    # formulas on the whole test set at once, in float64; chunk 7 leaves a partial last chunk
    X, y, Xs = _data(n=300, m=50)
    gpc = OneVsRestGPC(3, (D1, D2))
    gpc.fit(X, y, optimize=False)
    Xt = torch.from_numpy(X.astype(np.float32).astype(np.float64))  # the model keeps float32 training inputs
    Xst = torch.from_numpy(Xs)
    Ks = gpc.kernel.K(gpc.theta, gpc.kernel.sqdists(Xst, Xt))
    mean_ref = (Ks @ gpc._b[:, :, None])[..., 0]
    V = Ks @ gpc._W.transpose(-1, -2)
    var_ref = gpc.kernel.Kdiag(gpc.theta)[:, None] - (V * V).sum(-1)
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 2e-5)):
        mean, var = gpc.predict_latent(Xs, chunk_size=7, dtype=dtype)
        np.testing.assert_allclose(mean, mean_ref.T.numpy(), atol=tol)
        np.testing.assert_allclose(var, var_ref.T.numpy(), atol=tol)


def test_lower_triangular_split_equals_dense_product():
    from services.labeler.gpc.ep import LowerTriangularRight

    g = torch.Generator().manual_seed(0)
    W = torch.tril(torch.randn(3, 37, 37, generator=g, dtype=torch.float64))
    A = torch.randn(3, 11, 37, generator=g, dtype=torch.float64)
    tri = LowerTriangularRight(W, panels=5)  # uneven panels on an odd size
    torch.testing.assert_close(tri.matmul_t(A), A @ W.transpose(-1, -2))
    torch.testing.assert_close(tri.sq_row_norms(A), (A @ W.transpose(-1, -2)).square().sum(-1))


def _textbook_grad_matrix(K, st):
    """The gradient matrix as GPML writes it: b b^T - W^T W with W = L^-1 S^1/2 (the path before B^-1)."""
    from services.labeler.gpc.ep import predictive_factors

    b, W = predictive_factors(K, st)
    return b[:, :, None] * b[:, None, :] - W.transpose(-1, -2) @ W


def test_gradient_matrix_from_b_inverse_equals_textbook_form():
    rng = np.random.default_rng(11)
    X = torch.tensor(rng.normal(size=(45, D1 + D2)))
    kern = ProductRBF((D1, D2))
    D = kern.sqdists(X)
    Y = torch.tensor(np.where(rng.normal(size=(3, 45)) + X[:, 1].numpy() > 0, 1.0, -1.0))
    theta = torch.tensor([[0.3, -0.2, 0.5, 0.1], [0.8, 0.4, -0.3, 0.2], [1.5, 1.0, 0.0, 0.7]])
    K = kern.K(theta.double(), D)
    st = run_ep(K, Y, tol=1e-10, max_iter=1000)
    torch.testing.assert_close(
        log_marginal_grad_matrix(K, st), _textbook_grad_matrix(K, st), rtol=1e-9, atol=1e-11
    )


def test_fast_ml2_matches_the_tightly_converged_reference(monkeypatch):
    # the fast path (warm-started, Anderson-accelerated EP converged to ep_tol per evaluation, the first
    # evaluation reusing the start's EP, the gradient from B^-1) against EP converged to 1e-10 at every
    # evaluation with the textbook gradient;
    # L-BFGS runs to a tight stop in both so that only the fast path's shortcuts can make them differ
    from services.labeler.gpc import GPCConfig
    from services.labeler.gpc import model as gpc_model

    X, y, Xs = _data(n=80, m=40, seed=12)
    stop = {"lbfgs_ftol": 1e-12, "lbfgs_pgtol": 1e-7, "max_iter": 500}
    fast = OneVsRestGPC(3, (D1, D2), config=GPCConfig(**stop))
    f_info = fast.fit(X, y, optimize=True)
    monkeypatch.setattr(gpc_model, "log_marginal_grad_matrix", _textbook_grad_matrix)
    ref = OneVsRestGPC(3, (D1, D2), config=GPCConfig(ep_tol=1e-10, ep_max_iter_ml2=1000, **stop))
    r_info = ref.fit(X, y, optimize=True)
    lz_f = np.array(f_info["log_marginal_likelihood_after"])
    lz_r = np.array(r_info["log_marginal_likelihood_after"])
    np.testing.assert_allclose(lz_f, lz_r, atol=1e-5)
    np.testing.assert_allclose(fast.theta.numpy(), ref.theta.numpy(), atol=1e-2)
    np.testing.assert_allclose(fast.predict_proba(Xs), ref.predict_proba(Xs), atol=1e-3)
    # and it did less EP work for it
    assert f_info["ep_task_iterations_total"] < r_info["ep_task_iterations_total"]


def test_predict_from_a_memmap_view_with_read_ahead_equals_in_memory(tmp_path):
    # a row slice of a memmap (as the labeler's FeatureMatrix hands over) has its own offset into the mapping
    X, y, _ = _data(n=30, seed=13)
    gpc = OneVsRestGPC(3, (D1, D2))
    gpc.fit(X, y, optimize=False)
    Xu = np.random.default_rng(14).normal(size=(5000, D1 + D2)).astype(np.float16)
    Xu.tofile(tmp_path / "f.f16")
    mm = np.memmap(tmp_path / "f.f16", dtype=np.float16, mode="r", shape=Xu.shape)[1234:4321]
    np.testing.assert_allclose(
        gpc.predict_proba(mm, chunk_size=500), gpc.predict_proba(Xu[1234:4321].astype(np.float32)), atol=1e-6
    )


def test_state_dict_round_trip_and_model_id(tmp_path):
    X, y, Xs = _data(n=40, seed=6)
    gpc = OneVsRestGPC(3, (D1, D2))
    info = gpc.fit(X, y, optimize=True, max_iter=10)
    d = gpc.state_dict()
    assert d["model_id"] == info["model_id"] == gpc.model_id
    g2 = OneVsRestGPC.from_state_dict(d)
    np.testing.assert_allclose(g2.predict_proba(Xs), gpc.predict_proba(Xs), atol=1e-6)
    assert g2.model_id == gpc.model_id
    d_bad = dict(d, site_nu=d["site_nu"] + 0.1)
    with pytest.raises(ValueError, match="model_id"):
        OneVsRestGPC.from_state_dict(d_bad)
    with pytest.raises(ValueError, match="kind"):
        BinaryGPC.from_state_dict(d)
    gpc.save(tmp_path / "gpc.npz")
    g3 = OneVsRestGPC.load(tmp_path / "gpc.npz")
    assert g3.model_id == gpc.model_id
    np.testing.assert_array_equal(g3.predict_proba(Xs), g2.predict_proba(Xs))


def test_feature_scale_does_not_change_the_answer():
    # ReLU fc7 features and lite-net features differ in scale; the median-distance init makes the fit equivariant
    X, y, Xs = _data(n=30, seed=7)
    X, Xs = np.abs(X), np.abs(Xs)
    p1 = OneVsRestGPC(3, (D1, D2))
    p1.fit(X, y, optimize=True, max_iter=5)
    p2 = OneVsRestGPC(3, (D1, D2))
    p2.fit(X * 250.0, y, optimize=True, max_iter=5)
    np.testing.assert_allclose(p1.predict_proba(Xs), p2.predict_proba(Xs * 250.0), atol=1e-3)


def test_bad_input_gets_a_clear_error():
    X, y, _ = _data(n=20)
    gpc = OneVsRestGPC(3, (D1, D2))
    with pytest.raises(ValueError, match=r"X: expected shape \(N, 5\)"):
        gpc.fit(X[:, :4], y)
    with pytest.raises(ValueError, match="y: class index 3 outside"):
        gpc.fit(X, np.where(y == 0, 3, y))
    with pytest.raises(ValueError, match="y: expected 20 labels"):
        gpc.fit(X, y[:-1])
    with pytest.raises(ValueError, match="NaN"):
        gpc.fit(np.where(np.eye(20, 5) > 0, np.nan, X), y)
    with pytest.raises(RuntimeError, match="fit"):
        gpc.predict_proba(X)
    with pytest.raises(ValueError, match="block_dims"):
        OneVsRestGPC(3, (0, 5))


def test_quick_benchmark_runs(tmp_path):
    from bench.gpc import run_gpc_bench

    r = run_gpc_bench(quick=True, workdir=tmp_path, repeats=2)
    s = r["summary"]
    assert s["fit_optimize_all_s"] > 0 and s["propagate_s"] > 0 and s["peak_rss_gb"] > 0
    assert s["repeats"] == 2 and len(r["repeats"]) == 2
    sp = s["propagate_s_spread"]
    assert sp["n"] == 2 and sp["min"] <= sp["median"] <= sp["max"] == s["propagate_s"]
    assert r["repeats"][1]["propagate"]["max_abs_proba_diff_vs_first"] < 1e-6
    fit = r["repeats"][0]["fit"]  # where a phase's CPU goes besides its computation
    assert fit["sys_cpu_s"] >= 0 and fit["minor_faults"] >= 0 and "involuntary_switches" in fit
    assert fit["steal_s"] >= 0 and fit["probe_gflops_before"] > 0
    assert fit["n_objective_evals"] == sum(fit["n_objective_evals_per_task"])
    assert abs(s["gpy_lml_minus_ours"]) < 1e-2 * r["settings"]["gpy_classes"]
    assert r["report"]["n_assigned"] > 0 and s["gp_label_precision"] > 0.5
