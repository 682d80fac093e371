"""The paper's R-CNN-style baseline: a linear SVM per category on the same [fc7_RGB, fc7_D] features, trained
on the manual labels only (no propagation). The eval issue compares the GPC-propagated training set with it.

scikit-learn's LinearSVC (one-vs-rest, squared hinge, L2 penalty). As in R-CNN, each feature block is
L2-normalised first so the two blocks weigh alike whatever the nets' activation scales.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

SVM_C = 1.0  # LinearSVC regularisation (R-CNN's default)
NORMALISE_EPS = 1e-12


@dataclass
class LinearSVMBaseline:
    num_classes: int
    block_dims: Sequence[int] | None = None  # None: one block (whole vector)
    C: float = SVM_C
    normalise_blocks: bool = True
    max_iter: int = 5000
    chunk_size: int = 16384

    def __post_init__(self):
        if int(self.num_classes) < 2:
            raise ValueError(f"num_classes: need at least 2, got {self.num_classes}")
        self._clf = None
        self._classes: np.ndarray | None = None

    def _prep(self, X: Any, name: str) -> np.ndarray:
        if not isinstance(X, np.ndarray) or X.ndim != 2:
            raise ValueError(
                f"{name}: expected a 2-D numpy array, got {getattr(X, 'shape', type(X).__name__)}"
            )
        dims = tuple(self.block_dims) if self.block_dims is not None else (X.shape[1],)
        if sum(dims) != X.shape[1]:
            raise ValueError(f"{name}: expected {sum(dims)} columns (block_dims {dims}), got {X.shape[1]}")
        X = np.asarray(X, dtype=np.float32)
        if not self.normalise_blocks:
            return X
        out = np.empty_like(X)
        s = 0
        for d in dims:
            blk = X[:, s : s + d]
            out[:, s : s + d] = blk / (np.linalg.norm(blk, axis=1, keepdims=True) + NORMALISE_EPS)
            s += d
        return out

    def fit(self, X: np.ndarray, y: np.ndarray) -> LinearSVMBaseline:
        from sklearn.svm import LinearSVC

        Xp = self._prep(X, "X")
        y = np.asarray(y)
        if y.shape != (Xp.shape[0],):
            raise ValueError(f"y: expected shape ({Xp.shape[0]},), got {y.shape}")
        if y.dtype.kind not in "iu" or ((y < 0) | (y >= self.num_classes)).any():
            raise ValueError(f"y: expected integer class indices in [0, {self.num_classes})")
        classes = np.unique(y)
        if classes.size < 2:
            raise ValueError(
                f"y: a linear SVM needs labels of at least 2 classes, got only {classes.tolist()}"
            )
        self._clf = LinearSVC(C=self.C, max_iter=self.max_iter, dual="auto").fit(Xp, y)
        self._classes = classes
        return self

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        """Scores (N, num_classes) float32; categories absent from the training labels score -inf."""
        if self._clf is None:
            raise RuntimeError("LinearSVMBaseline: call fit() first")
        out = np.full((X.shape[0], self.num_classes), -np.inf, dtype=np.float32)
        for i in range(0, X.shape[0], self.chunk_size):
            s = self._clf.decision_function(self._prep(X[i : i + self.chunk_size], "X"))
            if s.ndim == 1:  # two classes: sklearn returns the score of classes[1]
                s = np.stack([-s, s], axis=1)
            out[i : i + s.shape[0], self._classes] = s
        return out

    def predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Labels (N,) int64 and their scores (N,) float32."""
        S = self.decision_function(X)
        lab = S.argmax(1)
        return lab.astype(np.int64), S[np.arange(S.shape[0]), lab]
