"""`weaksight bench gpc`: GPC label propagation at the paper's scale, and GPy's EP beside ours.

The paper labels 524 proposals by hand and propagates to 163,000 with [fc7_RGB, fc7_D] features (2 x 4096),
10 categories. Here the features are synthetic with class structure (ReLU-like, non-negative): per class and
block a sparse non-negative prototype, each sample a random mix of its class prototype with another class's
plus Gaussian noise, through a ReLU; a share of the unlabelled proposals is background (no category).
The unlabelled features are written to a float16 file once and streamed from an np.memmap in chunks.

Measured: time to fit and ML-II-optimise all one-vs-rest GPCs, time to predict every unlabelled proposal,
each over ``repeats`` runs from scratch (min/median/max), with the process CPU seconds and the machine's load
average at the start and end of every phase (the machine may be shared: CPU seconds do not depend on the
load, wall times do), peak resident memory of each phase, GP-label counts and precision at tau, and GPy's
EP (nested mode, L-BFGS-B) against ours on the same labelled data with a smaller per-block feature size (GPy recomputes the kernel and
runs a Python-loop EP per objective evaluation, so 2 x 4096 would take it far longer).
"""

from __future__ import annotations

import hashlib
import os
import platform
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

PAPER_N_LABELLED = 524
PAPER_N_UNLABELLED = 163_000
PAPER_DIM_PER_BLOCK = 4096  # fc7
PAPER_CLASSES = 10
GPY_LBFGS_FTOL = 1e7 * np.finfo(float).eps  # scipy's factr=1e7 default, which GPy's lbfgsb optimiser uses
GPY_LBFGS_PGTOL = 1e-5  # scipy fmin_l_bfgs_b default pgtol, also GPy's


@dataclass
class SynthSpec:
    classes: int
    dim_per_block: int
    blocks: int = 2
    active_fraction: float = 0.3  # share of prototype dimensions that fire
    noise: float = 1.0  # per-dimension noise std (prototype entries are |N(0, 1)|)
    min_mix: float = 0.45  # a sample's own-class weight is U(min_mix, 1); the rest is another class
    background_fraction: float = 0.1  # unlabelled proposals that belong to no category
    seed: int = 0

    def prototypes(self) -> np.ndarray:
        rng = np.random.default_rng(self.seed)
        d = self.dim_per_block * self.blocks
        protos = np.abs(rng.standard_normal((self.classes, d), dtype=np.float32))
        protos *= rng.random((self.classes, d), dtype=np.float32) < self.active_fraction
        return protos * 2.0

    def sample(self, rng: np.random.Generator, protos: np.ndarray, labels: np.ndarray) -> np.ndarray:
        m = labels.shape[0]
        other = (labels + rng.integers(1, self.classes, m)) % self.classes
        w = rng.uniform(self.min_mix, 1.0, (m, 1)).astype(np.float32)
        x = rng.standard_normal((m, protos.shape[1]), dtype=np.float32)
        x *= self.noise
        fg = labels >= 0
        x[fg] += w[fg] * protos[labels[fg]] + (1.0 - w[fg]) * protos[other[fg]]
        x[~fg] += 0.3 * protos.mean(0)  # background: weak, unspecific structure
        np.maximum(x, 0.0, out=x)
        return x


def make_labelled(spec: SynthSpec, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(spec.seed + 1)
    y = np.arange(n) % spec.classes  # balanced, as a person labelling a few of each
    rng.shuffle(y)
    return spec.sample(rng, spec.prototypes(), y).astype(np.float16), y


def write_unlabelled(spec: SynthSpec, n: int, path: Path, chunk: int = 4096) -> np.ndarray:
    """Write n float16 feature rows to ``path`` chunk by chunk (never all in memory); return true labels."""
    rng = np.random.default_rng(spec.seed + 2)
    protos = spec.prototypes()
    y = rng.integers(0, spec.classes, n)
    y[rng.random(n) < spec.background_fraction] = -1
    with open(path, "wb") as f:
        for i in range(0, n, chunk):
            f.write(spec.sample(rng, protos, y[i : i + chunk]).astype(np.float16).tobytes())
        # on disk before anything is timed: otherwise the kernel writes the 2.7 GB of dirty pages back during
        # the first repeat, taking CPU and disk from it (a labeler's features are written long before it runs)
        f.flush()
        os.fsync(f.fileno())
    return y


def drop_page_cache(path: Path) -> bool:
    """Evict the file's pages from the page cache (clean after fsync), so the next read comes from disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        return True
    except (OSError, AttributeError):
        return False
    finally:
        os.close(fd)


def _vm_hwm() -> int | None:
    """The kernel's resident high-water mark of this process (VmHWM), bytes; None where /proc has none."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


class PeakRSS:
    """Peak resident memory over a phase: the kernel's VmHWM reset through /proc/self/clear_refs, with a
    psutil sampler as the fallback (and cross-check).

    Resetting VmHWM also resets what getrusage reports, so the process's lifetime peak is kept here: the
    high-water mark is read before every reset and folded into ``PeakRSS.lifetime`` (see ``lifetime_peak``).
    """

    lifetime = 0  # bytes, the highest VmHWM read before any reset (or at the end of any phase)

    def __init__(self, interval_s: float = 0.05):
        import psutil

        self._proc = psutil.Process()
        self.interval_s = interval_s

    def __enter__(self) -> PeakRSS:
        PeakRSS.lifetime = max(PeakRSS.lifetime, _vm_hwm() or 0)
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self._hwm_ok = True
        except OSError:
            self._hwm_ok = False
        self.start_rss = self.sampled_peak = self._proc.memory_info().rss
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._sample, daemon=True)
        self._t.start()
        return self

    def _sample(self):
        while not self._stop.wait(self.interval_s):
            self.sampled_peak = max(self.sampled_peak, self._proc.memory_info().rss)

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.end_rss = self._proc.memory_info().rss
        self.sampled_peak = max(self.sampled_peak, self.end_rss)
        self.hwm = _vm_hwm() if self._hwm_ok else None
        PeakRSS.lifetime = max(PeakRSS.lifetime, self.peak_bytes)
        return False

    @property
    def peak_bytes(self) -> int:
        return max(self.sampled_peak, self.hwm or 0)

    @classmethod
    def lifetime_peak(cls) -> int:
        """The process's peak resident memory so far, across every phase and reset."""
        import resource

        # ru_maxrss (KiB on Linux) covers a process that never reset VmHWM
        ru = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return max(cls.lifetime, _vm_hwm() or 0, ru)


def _gpy_fit(
    X: np.ndarray, Y01: np.ndarray, theta0: np.ndarray, block_dims, max_iters: int
) -> tuple[float, float]:
    import GPy
    from GPy.inference.latent_function_inference.expectation_propagation import EP

    B = len(block_dims)
    edges = np.cumsum([0, *block_dims])
    kern = None
    for b in range(B):
        k = GPy.kern.RBF(
            block_dims[b],
            variance=float(np.exp(2 * theta0[b])),
            lengthscale=float(np.exp(theta0[B + b])),
            active_dims=list(range(edges[b], edges[b + 1])),
        )
        kern = k if kern is None else kern * k
    # GPy's EP visits the sites in a fresh random order every sweep (np.random.permutation): seeded, so its
    # ML-II path, optimum and time are the same from run to run (unseeded they moved by 2x, see BENCHMARKS.md)
    np.random.seed(0)
    t0 = time.perf_counter()
    m = GPy.models.GPClassification(X, Y01[:, None], kernel=kern, inference_method=EP(ep_mode="nested"))
    m.optimize("lbfgsb", max_iters=max_iters, messages=False)
    return time.perf_counter() - t0, float(m.log_likelihood())


def _versions() -> dict[str, str]:
    import scipy
    import torch

    out = {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__}
    out["scipy"] = scipy.__version__
    try:
        import GPy

        out["GPy"] = GPy.__version__
    except ImportError:
        pass
    return out


def run_gpc_bench(
    n_labelled: int = PAPER_N_LABELLED,
    n_unlabelled: int = PAPER_N_UNLABELLED,
    dim_per_block: int = PAPER_DIM_PER_BLOCK,
    classes: int = PAPER_CLASSES,
    gpy_dim: int = 64,
    gpy_classes: int | None = 2,
    quick: bool = False,
    tau: float = 0.7,
    chunk_size: int = 4096,
    workdir: str | os.PathLike | None = None,
    device: str = "cpu",
    seed: int = 0,
    progress: bool = False,
    repeats: int | None = None,
    cold: bool = False,
) -> dict[str, Any]:
    """Fit + optimise, propagate and compare with GPy; returns the figures as a flat-ish dict.

    quick=True shrinks everything (smoke test): 120 labelled, 3,000 unlabelled, 2 x 64 features, 4 classes,
    GPy on 2 classes at 2 x 16. gpy_classes limits how many one-vs-rest problems GPy solves (None: all);
    ours is timed on exactly the same problems for the speed-up. repeats: how many times fit + propagation run
    from scratch (None: 3, or 2 with quick); the summary gives the worst repeat and the min/median/max spread.
    """
    import torch

    from services.labeler.propagation import propagate, propagation_report

    # cold: the memmap's pages are dropped from the page cache before every repeat, so each propagation reads
    # the 2.7 GB from disk, as the first one after a reboot (or after the cache was evicted) would

    if quick:
        n_labelled, n_unlabelled, dim_per_block, classes = 120, 3000, 64, 4
        gpy_dim, gpy_classes = 16, 2 if gpy_classes is None else gpy_classes
    gpy_classes = classes if gpy_classes is None else min(int(gpy_classes), classes)
    repeats = (2 if quick else 3) if repeats is None else int(repeats)
    if repeats < 1:
        raise ValueError(f"run_gpc_bench: repeats must be >= 1, got {repeats}")
    if min(n_labelled, n_unlabelled, dim_per_block, classes) < 1:
        raise ValueError("run_gpc_bench: sizes must be positive")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    spec = SynthSpec(classes=classes, dim_per_block=dim_per_block, seed=seed)
    block_dims = (dim_per_block, dim_per_block)
    res: dict[str, Any] = {
        "settings": {
            "n_labelled": n_labelled,
            "n_unlabelled": n_unlabelled,
            "dim_per_block": dim_per_block,
            "classes": classes,
            "gpy_dim_per_block": gpy_dim,
            "gpy_classes": gpy_classes,
            "tau": tau,
            "chunk_size": chunk_size,
            "device": device,
            "torch_threads": torch.get_num_threads(),
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
            "quick": quick,
            "repeats": repeats,
            "cold_page_cache": cold,
            "synth": spec.__dict__,
        },
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_avg": os.getloadavg()},
        "versions": _versions(),
    }

    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="weaksight-gpc-bench-")
        workdir = tmp.name
    key = hashlib.sha1(repr((spec.__dict__, n_unlabelled)).encode()).hexdigest()[:12]
    path = Path(workdir) / f"unlabelled-{key}.f16"
    t0 = time.perf_counter()
    y_unl_path = path.with_suffix(".labels.npy")
    with PeakRSS() as mem_gen:  # the bench's own data, not the labeler's work: reported apart
        X_lab, y_lab = make_labelled(spec, n_labelled)
        if path.exists() and y_unl_path.exists():
            y_unl = np.load(y_unl_path)
        else:
            y_unl = write_unlabelled(spec, n_unlabelled, path, chunk=chunk_size)
            np.save(y_unl_path, y_unl)
    res["time_generate_s"] = time.perf_counter() - t0
    res["generate_peak_rss_bytes"] = mem_gen.peak_bytes
    X_unl = np.memmap(path, dtype=np.float16, mode="r", shape=(n_unlabelled, 2 * dim_per_block))
    res["unlabelled_file_bytes"] = path.stat().st_size

    try:
        # ---- ours at full size: fit + ML-II, then propagate from the memmap, `repeats` times from scratch
        runs, P = [], None
        for _ in range(repeats):
            dropped = drop_page_cache(path) if cold else False
            fit_r, prop_r, P_r = _fit_and_propagate(
                classes, block_dims, device, X_lab, y_lab, X_unl, chunk_size, progress
            )
            prop_r["page_cache_dropped"] = dropped
            if P is None:
                P, res["fit"], res["propagate"] = P_r, fit_r, prop_r
            else:  # same data, same code: the answer must not move between repeats
                prop_r["max_abs_proba_diff_vs_first"] = float(np.max(np.abs(P_r - P)))
            runs.append({"fit": fit_r, "propagate": prop_r})
            del P_r
        res["repeats"] = runs
        res["spread"] = {
            f"{phase}_{key}": _spread([r[phase][key] for r in runs])
            for phase in ("fit", "propagate")
            for key in ("time_s", "cpu_s", "peak_rss_bytes", "start_rss_bytes")
        }
        decisions = propagate(P, tau=tau)
        rep = propagation_report(decisions, classes, y_true=y_unl)
        res["report"] = {k: rep[k] for k in ("gp_labelled", "precision", "overall_precision", "n_assigned")}
        res["report"]["n_ambiguous"] = rep["n_ambiguous"]

        res["gpy"] = None
        if gpy_classes > 0:
            with PeakRSS() as mem_gpy:
                res["gpy"] = _compare_gpy(X_lab, y_lab, dim_per_block, gpy_dim, gpy_classes, device)
            res["gpy"]["peak_rss_bytes"] = mem_gpy.peak_bytes
    finally:
        del X_unl
        if tmp is not None:
            tmp.cleanup()
    sp, g = res["spread"], res["gpy"] or {}
    res["summary"] = {
        "repeats": repeats,
        # the worst repeat: the targets hold in every one of them
        "fit_optimize_all_s": sp["fit_time_s"]["max"],
        "propagate_s": sp["propagate_time_s"]["max"],
        "fit_optimize_all_s_spread": sp["fit_time_s"],
        "propagate_s_spread": sp["propagate_time_s"],
        "fit_cpu_s_spread": sp["fit_cpu_s"],
        "propagate_cpu_s_spread": sp["propagate_cpu_s"],
        # 1-minute load average at the start of each repeat's phases: figures under load are not the machine's
        "load_avg_1m_spread": _spread(
            [r[ph]["load_avg_start"][0] for r in runs for ph in ("fit", "propagate")]
        ),
        "propagate_per_second_worst": n_unlabelled / sp["propagate_time_s"]["max"],
        # the labeler's work: the highest VmHWM of any fit or propagation phase (each phase resets it)
        "peak_rss_gb": max(sp["fit_peak_rss_bytes"]["max"], sp["propagate_peak_rss_bytes"]["max"]) / 1e9,
        # the whole process, the bench's data generation and the GPy comparison included
        "peak_rss_lifetime_gb": PeakRSS.lifetime_peak() / 1e9,
        "peak_rss_phase_gb": {
            "generate": res["generate_peak_rss_bytes"] / 1e9,
            "fit": sp["fit_peak_rss_bytes"]["max"] / 1e9,
            "propagate": sp["propagate_peak_rss_bytes"]["max"] / 1e9,
            "gpy": g["peak_rss_bytes"] / 1e9 if g else None,
        },
        # resident memory when each fit began (what earlier phases left behind), first and last repeat
        "fit_start_rss_gb": [
            runs[0]["fit"]["start_rss_bytes"] / 1e9,
            runs[-1]["fit"]["start_rss_bytes"] / 1e9,
        ],
        "speedup_vs_gpy": g.get("speedup"),
        "speedup_vs_gpy_at_equal_lml": g.get("speedup_at_equal_lml"),
        "gpy_lml_minus_ours": g["gpy_sum_lml"] - g["ours_sum_lml"] if g else None,
        "gp_label_precision": res["report"]["overall_precision"],
    }
    return res


def _fit_and_propagate(classes, block_dims, device, X_lab, y_lab, X_unl, chunk_size, progress):
    """One repeat from scratch: fit + ML-II on the labelled set, then predict every unlabelled row."""
    from services.labeler.gpc import OneVsRestGPC

    gpc = OneVsRestGPC(classes, block_dims, device=device)
    probe = _probe_gflops()
    with PeakRSS() as mem_fit:
        c0, load0, ru0 = _cpu_s(), os.getloadavg(), _rusage()
        fit = gpc.fit(X_lab, y_lab, optimize=True)
        cpu_fit, ru_fit = _cpu_s() - c0, _rusage(ru0)
    fit_r = {
        "time_s": fit["time_s"],
        "cpu_s": cpu_fit,  # process CPU time: a load-independent check of the wall time
        **ru_fit,
        # the machine's speed just before: float64 GEMM GFLOP per CPU second of one thread (a vCPU whose host
        # core is shared runs slower per CPU second: the same fit then takes more CPU, not only more wall)
        "probe_gflops_before": probe,
        # the machine is shared: its 1/5/15-minute load averages when the phase started and ended
        "load_avg_start": load0,
        "load_avg_end": os.getloadavg(),
        "ep_task_iterations_total": fit.get("ep_task_iterations_total"),
        "log_marginal_likelihood_before": fit["log_marginal_likelihood_before"],
        "log_marginal_likelihood_after": fit["log_marginal_likelihood_after"],
        "n_objective_evals": fit["n_objective_evals"],  # task evaluations (each task runs its own L-BFGS-B)
        "n_lbfgs_iter": fit["n_lbfgs_iter"],
        "n_objective_evals_per_task": fit.get("n_objective_evals_per_task"),
        "mean_ep_iterations": float(np.mean(fit["ep_iterations"])),  # EP sweeps per task evaluation
        "peak_rss_bytes": mem_fit.peak_bytes,
        "start_rss_bytes": mem_fit.start_rss,
    }
    with PeakRSS() as mem_pred:
        t0, c0, load0, ru0 = time.perf_counter(), _cpu_s(), os.getloadavg(), _rusage()
        P = gpc.predict_proba(X_unl, chunk_size=chunk_size, progress=progress)
        t_pred, cpu_pred, ru_pred = time.perf_counter() - t0, _cpu_s() - c0, _rusage(ru0)
    prop_r = {
        "time_s": t_pred,
        "cpu_s": cpu_pred,
        **ru_pred,
        "load_avg_start": load0,
        "load_avg_end": os.getloadavg(),
        "per_second": X_unl.shape[0] / t_pred,
        "peak_rss_bytes": mem_pred.peak_bytes,
        "peak_rss_sampled_bytes": mem_pred.sampled_peak,
        "start_rss_bytes": mem_pred.start_rss,
    }
    return fit_r, prop_r, P


def _spread(values) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max()), "n": int(v.size)}


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def _probe_gflops(n: int = 384, reps: int = 12) -> float:
    """GFLOP per thread-CPU second of ``reps`` float64 n x n matmuls on one torch thread (~0.1 s)."""
    import torch

    from services.labeler.gpc.chunks import torch_threads

    with torch_threads(1):
        a = torch.rand(n, n, dtype=torch.float64)
        a @ a
        t = time.thread_time()
        for _ in range(reps):
            a @ a
        dt = max(time.thread_time() - t, 1e-9)
    return 2.0 * n**3 * reps / dt / 1e9


def _steal_s() -> float:
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _rusage(since: dict[str, float] | None = None) -> dict[str, float]:
    """The process's system CPU seconds, page faults and context switches (getrusage), or their change since
    an earlier reading: where a phase's CPU goes beyond its own computation (faulting in freed heap pages,
    waiting on a lock or a descheduled thread)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    now = {
        "steal_s": _steal_s(),  # the whole machine's CPU time taken by the hypervisor, all CPUs
        "sys_cpu_s": r.ru_stime,
        "minor_faults": r.ru_minflt,
        "major_faults": r.ru_majflt,
        "voluntary_switches": r.ru_nvcsw,
        "involuntary_switches": r.ru_nivcsw,
    }
    return now if since is None else {k: v - since[k] for k, v in now.items()}


def _compare_gpy(X_lab, y_lab, dim_per_block, gpy_dim, gpy_classes, device) -> dict[str, Any]:
    """GPy's EP with ML-II beside ours on the same labelled data (first gpy_dim columns of each block)."""
    import torch

    from services.labeler.gpc import BinaryGPC, GPCConfig
    from services.labeler.gpc.lapack import single_threaded_blas

    cols = np.r_[0:gpy_dim, dim_per_block : dim_per_block + gpy_dim]
    Xs = np.ascontiguousarray(X_lab[:, cols], dtype=np.float64)
    Y = np.where(y_lab[None, :] == np.arange(gpy_classes)[:, None], 1, -1)
    # same stopping rule as GPy's L-BFGS-B (factr 1e7, i.e. ftol 1e7 * eps) and EP run tighter than our
    # default (GPy's EP stops at a mean squared site change of 1e-6), so both end converged alike
    cfg = GPCConfig(lbfgs_ftol=GPY_LBFGS_FTOL, lbfgs_pgtol=GPY_LBFGS_PGTOL, max_iter=1000, ep_tol=1e-6)
    ours = BinaryGPC((gpy_dim, gpy_dim), num_tasks=gpy_classes, device=device, config=cfg)
    t0, c0 = time.perf_counter(), _cpu_s()
    ofit = ours.fit(Xs, Y, optimize=True)
    t_ours, cpu_ours = time.perf_counter() - t0, _cpu_s() - c0
    c0 = _cpu_s()
    theta0 = ours.init_theta(ours.kernel.sqdists(torch.from_numpy(Xs)))[0].numpy()
    gpy_t, gpy_lml = [], []
    # one BLAS thread, as ours (setting OPENBLAS_NUM_THREADS above comes after numpy has started OpenBLAS):
    # with two, GPy's time and its optimum moved between runs (182 s and 340 s, log Z 0.04 nats apart)
    with single_threaded_blas():
        for c in range(gpy_classes):
            t, lml = _gpy_fit(Xs, (Y[c] > 0).astype(int), theta0, (gpy_dim, gpy_dim), max_iters=1000)
            gpy_t.append(t)
            gpy_lml.append(lml)
    cpu_gpy = _cpu_s() - c0
    ours_lml = ofit["log_marginal_likelihood_after"]
    # ours' first objective evaluation at or above GPy's final sum log Z (the equal-likelihood time)
    target = float(np.sum(gpy_lml))
    reach = next((t for t, v in ofit["trace"] if v >= target), None)
    out = {
        "dim_per_block": gpy_dim,
        "classes": gpy_classes,
        "ours_time_s": t_ours,
        "gpy_time_s": float(sum(gpy_t)),
        "gpy_time_per_class_s": gpy_t,
        "speedup": float(sum(gpy_t)) / t_ours,
        "ours_cpu_s": cpu_ours,
        "gpy_cpu_s": cpu_gpy,
        "speedup_cpu": cpu_gpy / cpu_ours,
        "ours_time_to_reach_gpy_lml_s": reach,
        "ours_n_objective_evals": ofit["n_objective_evals"],
        "ours_ep_task_iterations_total": ofit["ep_task_iterations_total"],
        "speedup_at_equal_lml": None if reach is None else float(sum(gpy_t)) / reach,
        "lbfgs_ftol_both": GPY_LBFGS_FTOL,
        "blas_threads_both": 1,
        "ours_log_marginal_likelihood": ours_lml,
        "gpy_log_marginal_likelihood": gpy_lml,
        "ours_sum_lml": float(np.sum(ours_lml)),
        "gpy_sum_lml": float(np.sum(gpy_lml)),
        "max_abs_lml_diff": float(np.max(np.abs(np.subtract(ours_lml, gpy_lml)))),
    }
    return out


def main() -> None:  # python -m bench.gpc [--quick]
    import argparse
    import json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--gpy-dim", type=int, default=64)
    ap.add_argument("--gpy-classes", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=None, help="fit + propagation runs (default 3; quick 2)")
    ap.add_argument("--gpy-classes-none", action="store_true", help="skip the GPy comparison")
    ap.add_argument(
        "--cold", action="store_true", help="drop the memmap's pages from the page cache per repeat"
    )
    a = ap.parse_args()
    if a.gpy_classes_none:
        a.gpy_classes = 0
    r = run_gpc_bench(
        quick=a.quick,
        workdir=a.workdir,
        gpy_dim=a.gpy_dim,
        gpy_classes=a.gpy_classes,
        progress=True,
        repeats=a.repeats,
        cold=a.cold,
    )
    text = json.dumps(r, indent=1, default=str)
    if a.json:
        Path(a.json).write_text(text)
    print(json.dumps(r["summary"], indent=1))


if __name__ == "__main__":
    main()
