"""GPC fit and prediction split over worker threads (issue 16): same answers as one batch on one thread."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.labeler.gpc import GPCConfig, OneVsRestGPC, run_ep
from services.labeler.gpc.ep import EPState


@pytest.fixture(autouse=True)
def _two_torch_threads():
    # the default worker count follows torch's thread count: pin it so the tests mean the same everywhere
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(old)


def _data(n=60, m=700, d=(6, 4), classes=4, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, sum(d)))
    W = rng.normal(size=(sum(d), classes))
    y = np.argmax(X @ W + 0.5 * rng.normal(size=(n, classes)), 1)
    return X, y, rng.normal(size=(m, sum(d))).astype(np.float16)


def test_sharded_fit_equals_one_batch():
    X, y, Xs = _data()
    # at fixed hyper-parameters 1, 2 or 3 workers (each task's EP on its own) give the same EP
    fixed = []
    for workers in (1, 2, 3):
        gpc = OneVsRestGPC(4, (6, 4), config=GPCConfig(fit_workers=workers, predict_workers=1))
        info = gpc.fit(X, y, optimize=False)
        fixed.append((np.array(info["log_marginal_likelihood_after"]), gpc.predict_proba(Xs)))
        assert torch.get_num_threads() == 2  # the fit's one-thread setting does not leak out
    for lz, p in fixed[1:]:
        np.testing.assert_allclose(lz, fixed[0][0], atol=1e-9)
        np.testing.assert_allclose(p, fixed[0][1], atol=1e-6)
    # with ML-II too: each task is fitted whole in one thread (ml2.py), the same computation whichever thread
    opt = []
    for workers in (1, 2):
        gpc = OneVsRestGPC(4, (6, 4), config=GPCConfig(fit_workers=workers))
        info = gpc.fit(X, y, optimize=True)
        opt.append(np.array(info["log_marginal_likelihood_after"]))
        assert (opt[-1] > np.array(info["log_marginal_likelihood_before"]) + 0.1).all()
    np.testing.assert_array_equal(opt[1], opt[0])


def test_default_workers_follow_torch_threads_for_large_problems_only():
    X, y, _ = _data(n=40)
    small = OneVsRestGPC(4, (6, 4))
    small.fit(X, y, optimize=False)
    assert small._workers == 1  # 4 x 60^2 is below small_problem: one thread
    big = OneVsRestGPC(4, (6, 4), config=GPCConfig(small_problem=1))
    big.fit(X, y, optimize=False)
    assert big._workers == 2


@pytest.mark.parametrize("workers,chunk", [(2, 128), (3, 250), (4, 700), (2, 10_000)])
def test_parallel_prediction_equals_sequential_in_row_order(tmp_path, workers, chunk):
    X, y, Xs = _data()
    gpc = OneVsRestGPC(4, (6, 4), config=GPCConfig(predict_workers=1))
    gpc.fit(X, y, optimize=False)
    path = tmp_path / "x.f16"
    Xs.tofile(path)
    mm = np.memmap(path, dtype=np.float16, mode="r", shape=Xs.shape)
    ref = gpc.predict_proba(Xs, chunk_size=chunk)
    gpc.config.predict_workers = workers
    got = gpc.predict_proba(mm, chunk_size=chunk)  # ragged last chunk, memmap pages released per chunk
    np.testing.assert_allclose(got, ref, atol=1e-6)
    mean1, var1 = gpc.predict_latent(Xs, chunk_size=chunk)
    assert mean1.shape == var1.shape == (Xs.shape[0], 4) and (var1 >= 0).all()


def test_ep_state_cat_joins_shards_and_warm_start_reaches_the_cold_fixed_point():
    X, y, _ = _data(n=50)
    gpc = OneVsRestGPC(4, (6, 4))
    gpc.fit(X, y, optimize=False)
    D = gpc.kernel.sqdists(torch.from_numpy(X))
    K = gpc.kernel.K(gpc.theta, D)
    Y = torch.from_numpy(np.where(y[None] == np.arange(4)[:, None], 1.0, -1.0))
    whole = run_ep(K, Y, tol=1e-10)
    parts = [run_ep(K[s], Y[s], tol=1e-10) for s in (slice(0, 1), slice(1, 4))]
    joined = EPState.cat(parts)
    torch.testing.assert_close(joined.tau, whole.tau, atol=1e-8, rtol=1e-7)
    torch.testing.assert_close(joined.log_Z, whole.log_Z, atol=1e-9, rtol=0)
    assert joined.task_iters == sum(p.task_iters for p in parts) and joined.n_iter == max(
        p.n_iter for p in parts
    )
    # warm-started from sites at other hyper-parameters, EP lands on the same fixed point as from zero
    other = run_ep(gpc.kernel.K(gpc.theta + 0.3, D), Y, tol=1e-4)
    warm = run_ep(K, Y, None, other.tau, other.nu, tol=1e-10)
    torch.testing.assert_close(warm.log_Z, whole.log_Z, atol=1e-8, rtol=0)
    torch.testing.assert_close(warm.nu, whole.nu, atol=1e-6, rtol=1e-6)
    assert warm.converged.all()


def test_bench_drops_the_memmaps_page_cache(tmp_path):
    from bench.gpc import drop_page_cache

    path = tmp_path / "f.bin"
    np.arange(4096, dtype=np.float16).tofile(path)
    assert drop_page_cache(path) is True
    assert np.fromfile(path, dtype=np.float16)[4095] == np.float16(4095)  # still readable, now from disk


def test_prediction_shares_the_chunk_among_workers_and_converts_in_panels(tmp_path, monkeypatch):
    from services.labeler.gpc import predict as gp

    X, y, Xs = _data(m=1000)
    gpc = OneVsRestGPC(4, (6, 4), config=GPCConfig(predict_workers=1))
    gpc.fit(X, y, optimize=False)
    # one panel per chunk on one worker is the path before the split (the whole chunk converted at once)
    monkeypatch.setattr(gp, "CONVERT_PANEL_ROWS", 10**9)
    ref = gpc.predict_proba(Xs, chunk_size=1000)
    path = tmp_path / "x.f16"
    Xs.tofile(path)
    mm = np.memmap(path, dtype=np.float16, mode="r", shape=Xs.shape)
    shapes, released = [], []
    buffers, release = gp.ChunkPredictor.buffers, gp.release_pages
    monkeypatch.setattr(gp.ChunkPredictor, "buffers", lambda s, *a: shapes.append(a) or buffers(s, *a))
    monkeypatch.setattr(gp, "release_pages", lambda X, a, b: released.append((a, b)) or release(X, a, b))
    monkeypatch.setattr(gp, "CONVERT_PANEL_ROWS", 7)  # ragged panels inside ragged chunks
    gpc.config.predict_workers = 2
    got = gpc.predict_proba(mm, chunk_size=250)
    np.testing.assert_allclose(got, ref, atol=1e-6)
    assert shapes == [(125, 10), (125, 10)]  # 250 rows in flight, not 250 per worker
    # every row's memmap pages are released once, panel by panel, as soon as that panel is converted
    assert sorted(released)[0] == (0, 7) and max(b - a for a, b in released) == 7
    assert sum(b - a for a, b in released) == 1000 and len(set(released)) == len(released)


def test_fit_and_prediction_hand_the_free_heap_back(monkeypatch):
    import platform

    from services.labeler.gpc import chunks

    # on glibc the real malloc_trim is found and called
    if platform.libc_ver()[0] == "glibc":
        assert chunks._MALLOC_TRIM is not None and chunks.release_free_heap() is True
    calls = []
    monkeypatch.setattr(chunks, "_MALLOC_TRIM", lambda pad: calls.append(pad.value))
    X, y, Xs = _data()
    gpc = OneVsRestGPC(4, (6, 4), config=GPCConfig(fit_workers=2, predict_workers=2))
    gpc.fit(X, y, optimize=False)
    assert calls == [0]  # once the fit's worker threads are done, whole free heap (pad 0)
    gpc.predict_proba(Xs, chunk_size=128)
    assert calls == [0, 0]  # and once the prediction's buffers are gone
    with pytest.raises(RuntimeError), chunks.heap_released_after():
        raise RuntimeError("a failed fit still hands it back")
    assert calls == [0, 0, 0]
