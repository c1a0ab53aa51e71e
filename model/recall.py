"""Recall of query runs against a database run (PointNetVLAD / MinkLoc++ protocol), in-process.

Used for the per-epoch validation recall and for the offline variant table in docs/MODEL.md; the
HTTP evaluation harness (evaluation/) measures the served model with the same definitions.
"""

from __future__ import annotations

import numpy as np


def _ranked_hits(
    db_desc: np.ndarray, db_xy: np.ndarray, q_desc: np.ndarray, q_xy: np.ndarray, threshold_m: float, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Q×n: whether each query's k-th nearest database descriptor lies within ``threshold_m``; and Q:
    whether the query has any database frame that close (queries without one are not scored)."""
    place = np.linalg.norm(q_xy[:, None, :2] - db_xy[None, :, :2], axis=-1)
    has_positive = (place <= threshold_m).any(axis=1)
    d = np.linalg.norm(q_desc[:, None, :] - db_desc[None, :, :], axis=-1)
    ranked = np.argsort(d, axis=1, kind="stable")[:, : min(n, len(db_desc))]
    return np.take_along_axis(place, ranked, axis=1) <= threshold_m, has_positive


def recall_curve(hits: np.ndarray, evaluable: np.ndarray) -> np.ndarray:
    """R@1..K (percent) from Q×K ranked true-positive flags, over the ``evaluable`` queries (those with a
    database frame within the threshold; NaN when there are none). The one definition of the curve:
    in-process (`recall_at_n`) and over HTTP (`evaluation.metrics.evaluate_run`)."""
    if not evaluable.any():
        return np.full(hits.shape[1], np.nan)
    found_by = np.cumsum(hits, axis=1) > 0  # Q×K: a true positive within the top n
    return 100.0 * found_by[evaluable].mean(axis=0)


def recall_at_n(
    db_desc: np.ndarray,
    db_xy: np.ndarray,
    q_desc: np.ndarray,
    q_xy: np.ndarray,
    threshold_m: float = 25.0,
    max_n: int = 25,
) -> tuple[np.ndarray, int]:
    """Recall@1..max_n (percent) over queries that have a database frame within ``threshold_m``,
    and how many such queries there were."""
    hit, has_positive = _ranked_hits(db_desc, db_xy, q_desc, q_xy, threshold_m, max_n)
    hit = np.pad(hit, ((0, 0), (0, max_n - hit.shape[1])))  # a database smaller than max_n: no more hits
    return recall_curve(hit, has_positive), int(has_positive.sum())


def top1_hits(
    db_desc: np.ndarray, db_xy: np.ndarray, q_desc: np.ndarray, q_xy: np.ndarray, threshold_m: float = 25.0
) -> tuple[np.ndarray, np.ndarray]:
    """Per query: whether its top-1 lies within ``threshold_m``, and whether it has a database frame that
    close at all (Recall@1 scores only those); the raw material of a paired test between two models."""
    hit, has_positive = _ranked_hits(db_desc, db_xy, q_desc, q_xy, threshold_m, 1)
    return hit[:, 0] & has_positive, has_positive


def one_percent_n(db_size: int) -> int:
    """N of Recall@1%: max(round(|db| / 100), 1) (Python round, half to even, as PointNetVLAD); the one
    definition, which the HTTP evaluation (evaluation.metrics) uses too."""
    return max(round(db_size / 100), 1)
