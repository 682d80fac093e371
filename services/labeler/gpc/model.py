"""GP classifiers for label propagation: batched binary GPCs and the one-vs-rest wrapper the labeler uses.

Inference is EP (``ep.py``), the kernel the product of per-block RBFs (``kernels.py``), the likelihood probit
(``likelihoods.py``). ML-II maximises each task's log Z_EP,c over its 2B log hyper-parameters with its own
L-BFGS-B (scipy) on the analytic gradient (``ml2.py``: the tasks share nothing but the inputs), each evaluation's
EP warm-started from the previous one's sites and Anderson-accelerated (``ep.py``).

Training runs in float64 (EP needs it). Prediction streams the inputs in sequential chunks into reused buffers;
the test-train distances (float32 matmuls, the cost at 163K x 8192) are computed once per block and shared by
every task. A memmap has the pages of finished chunks released, so resident memory stays at a few chunks.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from .chunks import heap_released_after, torch_threads
from .ep import EPError, EPState, log_marginal_grad_matrix, posterior, predictive_factors, run_ep
from .kernels import ProductRBF
from .lapack import single_threaded_blas
from .likelihoods import Probit
from .ml2 import TaskFit, fit_task, merged_trace
from .predict import ChunkPredictor

STATE_VERSION = 1


@dataclass
class GPCConfig:
    ep_tol: float = 1e-6  # EP convergence during ML-II (estimated distance to the fixed point, run_ep)
    ep_tol_final: float = 1e-9  # EP convergence of the model that is kept
    ep_max_iter: int = 300
    max_iter: int = 60  # L-BFGS iterations of ML-II
    lbfgs_pgtol: float = 1e-4  # stop when every |d log Z / d theta| is below this...
    lbfgs_ftol: float = 2e-5  # ...or when a task's log Z improves by less than this fraction in an iteration
    ep_max_iter_ml2: int = 40  # far line-search points need not converge fully
    ep_accel: int = 5  # Anderson acceleration of EP over this many past sweeps (ep.py); 0: plain updates
    log_alpha_init: float = 0.0  # alpha_b = 1, prior variance 1
    log_alpha_bound: float = 4.6  # each alpha_b within [1/100, 100]
    log_beta_span: float = 4.6  # each beta_b within the median-distance init x/÷ 100
    chunk_size: int = 4096  # test points per prediction chunk
    num_threads: int | None = None  # torch CPU threads while fitting; None: 1 (see fit_workers)
    # tasks * n^2 below which one thread fits (a second one saves little on small matrices)
    small_problem: int = 1_000_000
    # CPU: whole tasks (start EP, ML-II, final EP: ml2.fit_task) are handed out to this many Python threads
    # with one torch thread each. None: torch's thread count for problems above small_problem, else 1. Faster
    # than 2 OpenMP threads on one batch, and far steadier on a loaded machine: OpenMP's per-call barriers wait
    # for a descheduled thread (cholesky_inverse took 30x its 1-thread CPU).
    fit_workers: int | None = None
    # the same for prediction: chunks computed by this many threads (predict.py); None: torch's thread count
    predict_workers: int | None = None


def _as_features(X: Any, name: str, dim: int) -> np.ndarray:
    if not isinstance(X, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array (or memmap), got {type(X).__name__}")
    if X.ndim != 2 or X.shape[1] != dim:
        raise ValueError(f"{name}: expected shape (N, {dim}) (sum of block_dims), got {X.shape}")
    if X.dtype.kind != "f":
        raise ValueError(f"{name}: expected a float dtype (float16/32/64), got {X.dtype}")
    return X


class BinaryGPC:
    """T independent binary GP classifiers on the same inputs (one (T, n, n) batch), probit likelihood, EP."""

    def __init__(
        self,
        block_dims: Sequence[int],
        num_tasks: int = 1,
        device: str | torch.device = "cpu",
        config: GPCConfig | None = None,
    ):
        if int(num_tasks) < 1:
            raise ValueError(f"num_tasks: need at least 1, got {num_tasks}")
        self.kernel = ProductRBF(block_dims)
        self.num_tasks = int(num_tasks)
        self.device = torch.device(device)
        self.config = config or GPCConfig()
        self.likelihood = Probit()
        self._fitted = False

    # ----------------------------------------------------------------------------------------------- fitting
    def _targets(self, y: np.ndarray) -> np.ndarray:
        y = np.asarray(y)
        if y.ndim == 1:
            y = y[None, :]
        if y.shape[0] != self.num_tasks:
            raise ValueError(f"y: expected {self.num_tasks} task rows, got shape {y.shape}")
        vals = np.unique(y)
        if not set(vals.tolist()) <= {-1, 0, 1}:
            raise ValueError(f"y: binary targets must be in {{-1, +1}} (or {{0, 1}}), got values {vals[:10]}")
        return np.where(y > 0, 1.0, -1.0)

    def init_theta(self, sqdists: torch.Tensor) -> torch.Tensor:
        """log alpha_b = config value; log beta_b = log of the median pairwise distance within block b."""
        n = sqdists.shape[-1]
        iu = torch.triu_indices(n, n, offset=1, device=sqdists.device)
        med = torch.stack([torch.sqrt(d[iu[0], iu[1]]).median() for d in sqdists])
        med = torch.where(med > 0, med, torch.ones_like(med))
        B = self.kernel.num_blocks
        theta = torch.empty(self.num_tasks, 2 * B, dtype=torch.float64, device=sqdists.device)
        theta[:, :B] = self.config.log_alpha_init
        theta[:, B:] = torch.log(med)[None, :]
        return theta

    def fit(
        self, X: np.ndarray, y: np.ndarray, optimize: bool = True, max_iter: int | None = None
    ) -> dict[str, Any]:
        """Fit EP at initial hyper-parameters, optionally run ML-II, keep a tightly converged EP.

        Returns per-task log marginal likelihoods before/after, hyper-parameters (alpha, beta per block),
        timings and EP/L-BFGS counts.
        """
        X = _as_features(X, "X", self.kernel.input_dim)
        Y = self._targets(y)
        if Y.shape[1] != X.shape[0]:
            raise ValueError(f"y: expected {X.shape[0]} labels (rows of X), got {Y.shape[1]}")
        if X.shape[0] < 2:
            raise ValueError(f"X: need at least 2 labelled examples, got {X.shape[0]}")
        if not np.isfinite(X).all():
            raise ValueError("X: contains NaN or infinite values")
        cfg = self.config
        cpu = self.device.type == "cpu"
        small = self.num_tasks * X.shape[0] ** 2 < cfg.small_problem
        workers = cfg.fit_workers
        if workers is None:
            workers = torch.get_num_threads() if cpu and not small and cfg.num_threads is None else 1
        workers = max(1, min(int(workers), self.num_tasks))
        threads = cfg.num_threads
        if threads is None and cpu and (small or workers > 1):
            threads = 1
        self._workers = workers
        # the EP and gradient temporaries freed by the workers stay in their malloc arenas: handed back after
        # one BLAS thread per worker: the posterior's LAPACK calls go through scipy's OpenBLAS (lapack.py)
        blas = single_threaded_blas() if threads == 1 else contextlib.nullcontext()
        with heap_released_after(), torch_threads(threads), blas:
            if workers == 1:
                self._pool = None
                return self._fit(X, Y, optimize, max_iter)
            from concurrent.futures import ThreadPoolExecutor

            # each worker pins its own OpenMP team to one thread (a new thread starts from the default)
            with ThreadPoolExecutor(workers, initializer=torch.set_num_threads, initargs=(1,)) as pool:
                self._pool = pool
                try:
                    return self._fit(X, Y, optimize, max_iter)
                finally:
                    self._pool = None

    def _fit(self, X: np.ndarray, Y: np.ndarray, optimize: bool, max_iter: int | None) -> dict[str, Any]:
        cfg = self.config
        t0 = time.perf_counter()
        X32 = np.ascontiguousarray(X, dtype=np.float32)
        Xd = torch.from_numpy(X32).to(self.device, torch.float64)
        Yt = torch.from_numpy(Y).to(self.device, torch.float64)
        D = self.kernel.sqdists(Xd)
        del Xd  # 8 bytes a feature: 34 MB at 524 x 8192
        theta0 = self.init_theta(D)
        # float64 throughout: a float32 ML-II was tried, its EP cavities (1/var - tau) lose the site changes
        # in round-off, EP stalls above tol and L-BFGS stops early (sum log Z -421 instead of -397)
        iters = int(max_iter or cfg.max_iter)

        def one(t: int) -> TaskFit:  # a whole task, start to tight EP (ml2.py), in a worker thread if any
            return fit_task(self, theta0[t : t + 1], D, Yt[t : t + 1], optimize, iters, t0)

        if self._pool is None:
            fits = [one(t) for t in range(self.num_tasks)]
        else:  # tasks handed out one at a time: a worker whose task ends early takes the next
            fits = list(self._pool.map(one, range(self.num_tasks)))
        theta = torch.cat([f.theta for f in fits])
        state = EPState.cat([f.state for f in fits])
        for f in fits:
            f.state = None  # joined: not held twice
        K = self.kernel.K(theta, D)
        self._set_posterior(X32, Y, theta, K, state)
        state.Linv = None  # prediction's factors are formed from it: not kept with the model
        B = self.kernel.num_blocks
        th = theta.cpu().numpy()
        work = sum(f.work for f in fits)
        info = {
            "log_marginal_likelihood_before": [f.start_log_Z for f in fits],
            "log_marginal_likelihood_after": state.log_Z.cpu().numpy().tolist(),
            "alpha": np.exp(th[:, :B]).tolist(),
            "beta": np.exp(th[:, B:]).tolist(),
            "optimized": bool(optimize),
            # each task runs its own L-BFGS-B: evaluations and iterations summed over tasks, and per task
            "n_objective_evals": sum(f.n_evals for f in fits),
            "n_lbfgs_iter": sum(f.n_lbfgs for f in fits),
            "n_objective_evals_per_task": [f.n_evals for f in fits],
            "n_lbfgs_iter_per_task": [f.n_lbfgs for f in fits],
            "ep_iterations": [i for f in fits for i in f.ep_iters],  # EP sweeps per task evaluation
            "ep_task_iterations": work,
            # every EP posterior recomputation of the fit, summed over tasks: start, ML-II and the final EP
            "ep_task_iterations_total": sum(f.start_work + f.final_work for f in fits) + work,
            "ep_converged": state.converged.cpu().numpy().tolist(),
            "time_optimize_s": max(f.time_optimize_s for f in fits),
            # (seconds, sum log Z of each task's best point so far) after every task evaluation
            "trace": merged_trace(fits) if optimize else [],
            "time_s": time.perf_counter() - t0,
            "model_id": self.model_id,
        }
        self.fit_info = info
        return info

    def _grad(self, theta, D, K, st) -> torch.Tensor:
        """d sum log Z_EP / d theta (T, P) for the tasks of theta (GPML eq. 5.27), in K's precision."""
        return 0.5 * self.kernel.grad_contract(theta, D, K, log_marginal_grad_matrix(K, st))

    def _ep_ml2(self, K, Yt, warm, max_iter, rate0=None) -> EPState | None:
        """EP for one ML-II evaluation, warm-started (sites, and the contraction rate measured there); None when
        it fails even cold and damped."""
        cfg = self.config
        try:
            return run_ep(
                K,
                Yt,
                self.likelihood,
                *warm,
                tol=cfg.ep_tol,
                max_iter=max_iter,
                accel=cfg.ep_accel,
                rate0=rate0,
            )
        except EPError:  # a bad warm start at a far line-search point: start cold and damped
            try:
                return run_ep(
                    K,
                    Yt,
                    self.likelihood,
                    tol=cfg.ep_tol,
                    max_iter=cfg.ep_max_iter,
                    damping=0.5,
                    accel=cfg.ep_accel,
                )
            except EPError:
                return None

    def _set_posterior(
        self, X32: np.ndarray, Y: np.ndarray, theta: torch.Tensor, K: torch.Tensor, st: EPState
    ):
        self._X32 = X32
        self._Y = Y.astype(np.int8)
        self.theta = theta
        self.state = st
        self._b, self._W = predictive_factors(K, st)
        self._kss = self.kernel.Kdiag(theta)
        xt = torch.from_numpy(X32).to(self.device)
        self._xtrain_blocks = [p.block(xt).contiguous() for p in self.kernel.parts]
        self._model_id = None
        self._fitted = True

    @property
    def log_marginal_likelihood(self) -> np.ndarray:
        self._check_fitted()
        return self.state.log_Z.cpu().numpy()

    def _check_fitted(self):
        if not self._fitted:
            raise RuntimeError(f"{type(self).__name__}: call fit() (or from_state_dict) before predicting")

    # -------------------------------------------------------------------------------------------- prediction
    def predict_latent(
        self, X: np.ndarray, chunk_size: int | None = None, dtype: torch.dtype = torch.float32
    ) -> tuple[np.ndarray, np.ndarray]:
        """Latent mean and variance (N, T), streamed in chunks."""
        mean, var = [], []
        for m, v, _ in self._stream(X, chunk_size, dtype, progress=False):
            mean.append(m)
            var.append(v)
        return np.concatenate(mean), np.concatenate(var)

    def predict_proba(
        self,
        X: np.ndarray,
        chunk_size: int | None = None,
        dtype: torch.dtype = torch.float32,
        progress: bool = False,
    ) -> np.ndarray:
        """p(y_t = +1 | x) for every row of X and task t, (N, T) float32. X may be a memmap larger than RAM."""
        X = _as_features(X, "X", self.kernel.input_dim)
        out = np.empty((X.shape[0], self.num_tasks), dtype=np.float32)
        for _, _, (i, j, p) in self._stream(X, chunk_size, dtype, progress):
            out[i:j] = p
        return out

    def _stream(self, X, chunk_size, dtype, progress):
        self._check_fitted()
        X = _as_features(X, "X", self.kernel.input_dim)
        chunk = int(chunk_size or self.config.chunk_size)
        if chunk < 1:
            raise ValueError(f"chunk_size: need >= 1, got {chunk_size}")
        N = X.shape[0]
        workers = self.config.predict_workers
        if workers is None:
            workers = torch.get_num_threads() if self.device.type == "cpu" else 1
        pred = ChunkPredictor(self, dtype)
        bar = None
        if progress:
            from rich.progress import Progress

            bar = Progress(transient=False)
            bar.start()
            task = bar.add_task("GPC predict", total=N)
        try:
            for out in pred.stream(X, chunk, workers):
                yield out
                if bar is not None:
                    i, j, _ = out[2]
                    bar.update(task, advance=j - i)
        finally:
            if bar is not None:
                bar.stop()

    # ------------------------------------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to predict again: hyper-parameters, training inputs/targets and EP sites."""
        self._check_fitted()
        return {
            "kind": type(self).__name__,
            "version": STATE_VERSION,
            "block_dims": list(self.kernel.block_dims),
            "num_tasks": self.num_tasks,
            "config": asdict(self.config),
            "theta": self.theta.cpu().numpy().copy(),
            "X_train": self._X32,
            "Y_train": self._Y,
            "site_tau": self.state.tau.cpu().numpy().copy(),
            "site_nu": self.state.nu.cpu().numpy().copy(),
            "model_id": self.model_id,
        }

    @classmethod
    def from_state_dict(cls, d: dict[str, Any], device: str | torch.device = "cpu") -> BinaryGPC:
        if d.get("kind") != cls.__name__:
            raise ValueError(f"state_dict kind: expected {cls.__name__!r}, got {d.get('kind')!r}")
        if d.get("version") != STATE_VERSION:
            raise ValueError(f"state_dict version: expected {STATE_VERSION}, got {d.get('version')!r}")
        self = cls._from_state_args(d, device)
        dev = self.device
        X32 = np.ascontiguousarray(d["X_train"], dtype=np.float32)
        theta = torch.as_tensor(np.asarray(d["theta"], dtype=np.float64), device=dev)
        Dm = self.kernel.sqdists(torch.from_numpy(X32).to(dev, torch.float64))
        K = self.kernel.K(theta, Dm)
        tau = torch.as_tensor(np.asarray(d["site_tau"], dtype=np.float64), device=dev)
        nu = torch.as_tensor(np.asarray(d["site_nu"], dtype=np.float64), device=dev)
        L, mu, var, Linv = posterior(K, tau, nu, inverse=True)
        nan = torch.full_like(tau[:, 0], float("nan"))
        ok = torch.ones_like(nan, dtype=torch.bool)
        st = EPState(tau, nu, tau, nu, L, mu, var, nan, 0, 0, nan, ok, Linv=Linv)
        self._set_posterior(X32, np.asarray(d["Y_train"]), theta, K, st)
        if d.get("model_id") and d["model_id"] != self.model_id:
            raise ValueError(
                f"state_dict model_id: {d['model_id']} does not match its contents ({self.model_id})"
            )
        return self

    @classmethod
    def _from_state_args(cls, d, device):
        return cls(d["block_dims"], num_tasks=d["num_tasks"], device=device, config=GPCConfig(**d["config"]))

    def save(self, path: str | os.PathLike) -> None:
        """state_dict() as one .npz file (arrays as arrays, the rest as JSON); no pickle."""
        d = self.state_dict()
        arrays = {k: v for k, v in d.items() if isinstance(v, np.ndarray)}
        meta = {k: v for k, v in d.items() if not isinstance(v, np.ndarray)}
        np.savez(path, __meta__=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> BinaryGPC:
        with np.load(path, allow_pickle=False) as z:
            d = json.loads(str(z["__meta__"]))
            d.update({k: z[k] for k in z.files if k != "__meta__"})
        return cls.from_state_dict(d, device=device)

    @property
    def model_id(self) -> str:
        """Content hash of the fitted model (hyper-parameters, training data, EP sites)."""
        self._check_fitted()
        if self._model_id is None:
            h = hashlib.sha256()
            h.update(
                f"{type(self).__name__}:{STATE_VERSION}:{self.kernel.block_dims}:{self.num_tasks}".encode()
            )
            for a in (self.theta, self._X32, self._Y, self.state.tau, self.state.nu):
                buf = io.BytesIO()
                np.save(buf, a.cpu().numpy() if torch.is_tensor(a) else a, allow_pickle=False)
                h.update(buf.getvalue())
            self._model_id = "gpc-" + h.hexdigest()[:16]
        return self._model_id


class OneVsRestGPC(BinaryGPC):
    """One binary GPC per category (y_c = +1 for category c, -1 otherwise), all fitted as one batch."""

    def __init__(
        self,
        num_classes: int,
        block_dims: Sequence[int],
        device: str | torch.device = "cpu",
        config: GPCConfig | None = None,
    ):
        if int(num_classes) < 1:
            raise ValueError(f"num_classes: need at least 1, got {num_classes}")
        super().__init__(block_dims, num_tasks=int(num_classes), device=device, config=config)

    @property
    def num_classes(self) -> int:
        return self.num_tasks

    def _targets(self, y: np.ndarray) -> np.ndarray:
        y = np.asarray(y)
        if y.ndim != 1:
            raise ValueError(f"y: expected a 1-D array of class indices, got shape {y.shape}")
        if y.dtype.kind not in "iu":
            if y.dtype.kind == "f" and np.all(np.mod(y, 1) == 0):
                y = y.astype(np.int64)
            else:
                raise ValueError(f"y: expected integer class indices, got dtype {y.dtype}")
        bad = (y < 0) | (y >= self.num_classes)
        if bad.any():
            raise ValueError(f"y: class index {int(y[bad][0])} outside [0, {self.num_classes})")
        return np.where(y[None, :] == np.arange(self.num_classes)[:, None], 1.0, -1.0)

    @classmethod
    def _from_state_args(cls, d, device):
        return cls(d["num_tasks"], d["block_dims"], device=device, config=GPCConfig(**d["config"]))
