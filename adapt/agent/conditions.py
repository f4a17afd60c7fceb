"""Split a buffer of unknown frames into conditions, so each new condition gets its own candidate.

Why: a drive can leave the known scenes twice in different ways (fog, then snow); one fusion set
trained on both would fit neither. The buffer is clustered on its pooled features; a split is
kept only when it is clearly supported, because splitting one condition in two halves the frames
each adaptation job gets.

Method: L2-normalise, PCA to at most `pca_dims` components (not whitened, so noise directions do
not weigh like the separating one), a full-covariance Gaussian mixture for K = 1..max_clusters;
the K with the lowest BIC wins, provided every cluster has at least `min_size` frames and (for
K > 1) the silhouette is at least `min_silhouette`; otherwise the next-best K by BIC, down to
K = 1. BIC alone over-splits one heavy-tailed blob (synthetic 32-d data, seed 0: silhouette
0.18-0.25 there vs 0.37 for two unit blobs 6 sigma apart), hence the silhouette guard at 0.3.
The defaults are conservative: over 10 seeds of such data, two blobs 6 sigma apart split every
time, 4-5 sigma apart never (pca_dims=4 splits those but also over-splits heavy-tailed blobs).
Labels are numbered by first appearance in time (label 0 = the
condition seen first). Times are not a clustering feature (the same fog met twice in a drive is
one condition), but they check the split: a weather or a light lasts minutes, so a piece whose
frames come and go among another's within a stream (runs of fewer than `min_run` buffered frames
on average) is a kind of street or traffic inside one condition, not a condition. Such a piece is
merged into the piece it alternates with most, until every piece persists. Why: on one scene's
600-frame buffer of 16 drives the GMM found 2-3 pieces in four scenes of five, the small ones a
few frames of every drive (runs of about 2 frames), while two scenes met one after the other
form runs of hundreds (docs/results/conditions.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.decomposition import PCA
from sklearn.metrics import silhouette_score
from sklearn.mixture import GaussianMixture


@dataclass
class ConditionSplit:
    """labels (frames,) int64 in 0..n_conditions-1; bic per K tried; silhouette of the chosen
    split (None for one condition); spans: (first time, last time) per condition; reason: why
    this K was chosen."""

    labels: np.ndarray
    n_conditions: int
    bic: dict[int, float]
    silhouette: float | None
    spans: list[tuple[float, float]]
    reason: str


def find_conditions(
    features,
    times=None,
    *,
    max_clusters: int = 3,
    min_size: int = 10,
    min_silhouette: float = 0.3,
    pca_dims: int = 8,
    normalize: bool = True,
    seed: int = 0,
    streams=None,
    min_run: float = 10.0,
) -> ConditionSplit:
    """``streams``: the drive (or car) of each frame; runs are counted in time order within each,
    so two cars' frames merged into one store do not look like alternating conditions. None: one
    stream. ``min_run``: the mean run length (buffered frames) a piece needs to stay a condition."""
    x = np.asarray(features, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"split_conditions needs features of shape (frames, dims), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("split_conditions: features contain NaN or inf")
    n = x.shape[0]
    t = np.arange(n, dtype=np.float64) if times is None else np.asarray(times, dtype=np.float64).ravel()
    if t.shape[0] != n:
        raise ValueError(f"split_conditions: {n} feature rows but {t.shape[0]} times")
    if max_clusters < 1 or min_size < 1:
        raise ValueError(f"need max_clusters >= 1 and min_size >= 1, got {max_clusters}, {min_size}")
    order = _stream_order(t, streams, n)

    def result(labels, bic, sil, reason) -> ConditionSplit:
        labels = _order_by_time(labels, t)
        k = int(labels.max()) + 1
        spans = [(float(t[labels == c].min()), float(t[labels == c].max())) for c in range(k)]
        return ConditionSplit(labels, k, bic, sil, spans, reason)

    one = np.zeros(n, dtype=np.int64)
    k_max = min(max_clusters, n // min_size)
    if k_max < 2:
        return result(one, {}, None, f"{n} frames cannot hold two conditions of >= {min_size}")
    if normalize:
        x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    dims = min(pca_dims, x.shape[1], n - 1)
    z = PCA(n_components=dims, random_state=seed).fit_transform(x)
    scale = float(z.std())
    if not np.isfinite(scale) or scale < 1e-12:
        return result(one, {}, None, "features do not vary")
    z /= scale  # one global scale: keeps variance ratios (silhouette needs them), fixes reg_covar's units

    bic: dict[int, float] = {}
    fitted: dict[int, np.ndarray] = {}
    for k in range(1, k_max + 1):
        gm = GaussianMixture(k, covariance_type="full", n_init=3, reg_covar=1e-3, random_state=seed).fit(z)
        bic[k] = float(gm.bic(z))
        fitted[k] = gm.predict(z)
    for k in sorted(bic, key=bic.get):
        if k == 1:
            best = min(bic, key=bic.get) == 1
            return result(one, bic, None, "K=1 has the lowest BIC" if best else
                          f"no split with lower BIC has clusters >= {min_size} and silhouette >= {min_silhouette}")
        sizes = np.bincount(fitted[k], minlength=k)
        if sizes.min() < min_size:
            continue
        sil = float(silhouette_score(z, fitted[k]))
        if sil >= min_silhouette:
            why = f"K={k} has the lowest BIC with clusters >= {min_size} and silhouette {sil:.2f} >= {min_silhouette}"
            labels, merged = _merge_transient(fitted[k], order, min_run)
            if merged:
                kept = int(np.unique(labels).size)
                why += (f"; {merged} piece(s) whose frames alternate with another's (mean run < {min_run:g} "
                        f"frames) merged: {kept} condition(s)")
                if kept == 1:
                    return result(one, bic, None, why)
                sil = float(silhouette_score(z, labels))
            return result(labels, bic, sil, why)
    raise AssertionError("unreachable: K=1 is always a candidate")


def split_conditions(features, times=None, max_clusters: int = 3, min_size: int = 10, **kw) -> np.ndarray:
    """Condition label per buffered frame (all zeros when the buffer holds one condition).
    Keywords as `find_conditions`, which also returns the BIC/silhouette evidence."""
    return find_conditions(features, times, max_clusters=max_clusters, min_size=min_size, **kw).labels


def _stream_order(t: np.ndarray, streams, n: int) -> list[np.ndarray]:
    """Frame indices of each stream in time order."""
    if streams is None:
        return [np.argsort(t, kind="stable")]
    s = np.asarray(streams, dtype=object).ravel()
    if s.shape[0] != n:
        raise ValueError(f"split_conditions: {n} feature rows but {s.shape[0]} stream names")
    return [idx[np.argsort(t[idx], kind="stable")] for idx in
            (np.flatnonzero(s == name) for name in dict.fromkeys(s.tolist()))]


def _merge_transient(labels: np.ndarray, order: list[np.ndarray], min_run: float) -> tuple[np.ndarray, int]:
    """Merge, one at a time, the piece with the shortest mean run (below ``min_run``) into the
    piece it borders most often in time; (labels, pieces merged)."""
    labels = np.asarray(labels, dtype=np.int64).copy()
    merged = 0
    while np.unique(labels).size > 1:
        runs: dict[int, int] = {}
        borders: dict[tuple[int, int], int] = {}
        for idx in order:
            seq = labels[idx]
            for c in seq[np.r_[True, seq[1:] != seq[:-1]]]:
                runs[int(c)] = runs.get(int(c), 0) + 1
            for a, b in zip(seq[:-1], seq[1:]):
                if a != b:
                    key = (int(min(a, b)), int(max(a, b)))
                    borders[key] = borders.get(key, 0) + 1
        sizes = {c: int((labels == c).sum()) for c in runs}
        worst = min(runs, key=lambda c: (sizes[c] / runs[c], c))
        if sizes[worst] / runs[worst] >= min_run:
            break
        near = [(n, b if a == worst else a) for (a, b), n in borders.items() if worst in (a, b)]
        if not near:  # it never borders another piece in time: nothing shows it is transient
            break
        labels[labels == worst] = max(near)[1]
        merged += 1
    return labels, merged


def _order_by_time(labels: np.ndarray, t: np.ndarray) -> np.ndarray:
    labels = np.asarray(labels, dtype=np.int64)
    present = np.unique(labels)
    first = [t[labels == c].min() for c in present]
    remap = {int(c): i for i, c in enumerate(present[np.argsort(first, kind="stable")])}
    return np.array([remap[int(c)] for c in labels], dtype=np.int64)
