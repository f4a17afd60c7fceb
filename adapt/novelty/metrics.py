"""Out-of-distribution metrics for novelty scores (higher score = more novel, everywhere).

Convention (the usual OOD one): the POSITIVE class is "novel". `auroc` is the probability that a
random novel frame scores above a random known frame; `fpr_at_tpr` is the fraction of KNOWN frames
wrongly flagged when the threshold is set so that `tpr` of the NOVEL frames are caught (FPR@95TPR
for tpr=0.95). The monitor's own operating point is the other way round (its threshold accepts
95 % of known frames), so `evaluate_scores` also reports `detect_at_known_tpr`: the fraction of
novel frames flagged at that operating point, which is what the agent actually experiences.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
from sklearn.metrics import roc_auc_score, roc_curve


def _pair(known_scores, novel_scores) -> tuple[np.ndarray, np.ndarray]:
    known = np.asarray(known_scores, dtype=np.float64).ravel()
    novel = np.asarray(novel_scores, dtype=np.float64).ravel()
    if known.size == 0 or novel.size == 0:
        raise ValueError(f"need known and novel scores, got {known.size} known and {novel.size} novel")
    if not (np.isfinite(known).all() and np.isfinite(novel).all()):
        raise ValueError("novelty scores contain NaN or inf")
    return known, novel


def _labelled(known: np.ndarray, novel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    y = np.r_[np.zeros(known.size, dtype=np.int8), np.ones(novel.size, dtype=np.int8)]
    return y, np.r_[known, novel]


def auroc(known_scores, novel_scores) -> float:
    """Area under the ROC curve with novel frames as positives (0.5 = chance, 1 = perfect)."""
    known, novel = _pair(known_scores, novel_scores)
    y, s = _labelled(known, novel)
    return float(roc_auc_score(y, s))


def fpr_at_tpr(known_scores, novel_scores, tpr: float = 0.95) -> float:
    """Fraction of KNOWN frames flagged (score >= t) at the highest threshold t that flags at least
    `tpr` of the NOVEL frames. Positives = novel, so tpr=0.95 gives the standard FPR@95TPR
    (lower is better; 0 = perfect separation)."""
    if not 0.0 < tpr <= 1.0:
        raise ValueError(f"tpr must be in (0, 1], got {tpr}")
    known, novel = _pair(known_scores, novel_scores)
    y, s = _labelled(known, novel)
    fpr, tprs, _ = roc_curve(y, s, drop_intermediate=False)
    # tprs is non-decreasing; the first point reaching the target is the highest such threshold.
    i = int(np.searchsorted(tprs, tpr - 1e-12, side="left"))
    return float(fpr[min(i, fpr.size - 1)])


def threshold_at_tpr(known_scores, tpr: float = 0.95) -> float:
    """The calibrated threshold: the smallest observed known score t with at least `tpr` of the
    known frames at or below it. A frame is known when score <= t and novel when score > t."""
    if not 0.0 < tpr <= 1.0:
        raise ValueError(f"tpr must be in (0, 1], got {tpr}")
    known = np.asarray(known_scores, dtype=np.float64).ravel()
    if known.size == 0 or not np.isfinite(known).all():
        raise ValueError("threshold needs at least one finite known-frame score")
    idx = max(int(np.ceil(tpr * known.size - 1e-9)) - 1, 0)
    return float(np.sort(known)[idx])


def detect_at_known_tpr(known_scores, novel_scores, tpr: float = 0.95) -> float:
    """Fraction of NOVEL frames flagged when the threshold accepts `tpr` of the KNOWN frames (the
    monitor's calibrated operating point, measured on these same known frames)."""
    known, novel = _pair(known_scores, novel_scores)
    return float(np.mean(novel > threshold_at_tpr(known, tpr)))


def evaluate_scores(
    known: Mapping[str, np.ndarray],
    novel: Mapping[str, np.ndarray],
    tpr: float = 0.95,
) -> dict[str, dict[str, float]]:
    """Per score name: auroc, fpr_at_tpr (key `fpr95` at the default tpr, else `fpr@<tpr>`),
    detect_at_known_tpr and the frame counts. `known`/`novel` map a score name to its per-frame
    scores on known-scene and novel-scene frames; names present in only one side are an error."""
    if set(known) != set(novel):
        raise ValueError(f"score names differ: known {sorted(known)} vs novel {sorted(novel)}")
    key = "fpr95" if abs(tpr - 0.95) < 1e-12 else f"fpr@{tpr:g}"
    out: dict[str, dict[str, float]] = {}
    for name in known:
        k, n = _pair(known[name], novel[name])
        out[name] = {
            "auroc": auroc(k, n),
            key: fpr_at_tpr(k, n, tpr),
            "detect_at_known_tpr": detect_at_known_tpr(k, n, tpr),
            "n_known": int(k.size),
            "n_novel": int(n.size),
        }
    return out
