"""ROC curve, ROC AUC and average precision of scored windows (numpy only).

Ties are handled as scikit-learn does: one operating point per distinct score,
so the AUC equals the Mann-Whitney probability that a positive window outranks
a negative one (ties counting one half), and the average precision is
sum_n (R_n - R_{n-1}) P_n over those points. ``-inf`` (a window whose pair was
never scored) is an ordinary lowest score.
"""

from __future__ import annotations

import math

import numpy as np


def _operating_points(pos: np.ndarray, neg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative true and false positives at each distinct score, highest first."""
    scores = np.concatenate([np.asarray(pos, np.float64), np.asarray(neg, np.float64)])
    labels = np.concatenate([np.ones(len(pos), np.int64), np.zeros(len(neg), np.int64)])
    order = np.argsort(-scores, kind="stable")
    scores, labels = scores[order], labels[order]
    last_of_score = np.flatnonzero(np.append(scores[1:] != scores[:-1], True))
    tps = np.cumsum(labels)[last_of_score]
    fps = (last_of_score + 1) - tps
    return tps, fps


def roc_curve(pos: np.ndarray, neg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(false-positive rate, true-positive rate), from (0, 0) to (1, 1)."""
    if len(pos) == 0 or len(neg) == 0:
        return np.array([0.0, 1.0]), np.array([0.0, 1.0])
    tps, fps = _operating_points(pos, neg)
    return np.append(0.0, fps / len(neg)), np.append(0.0, tps / len(pos))


def roc_auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """Area under the ROC curve (NaN without positives or negatives)."""
    if len(pos) == 0 or len(neg) == 0:
        return math.nan
    fpr, tpr = roc_curve(pos, neg)
    return float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))


def average_precision(pos: np.ndarray, neg: np.ndarray) -> float:
    """Average precision, sum_n (R_n - R_{n-1}) P_n (NaN without positives)."""
    if len(pos) == 0:
        return math.nan
    tps, fps = _operating_points(pos, neg)
    precision = tps / (tps + fps)
    recall = tps / len(pos)
    return float(np.sum(np.diff(np.append(0.0, recall)) * precision))
