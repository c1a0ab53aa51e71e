"""Place-recognition recall under the PointNetVLAD / MinkLoc++ protocol — pure functions.

Inputs are planar positions and the ranked retrievals of one query run against one database run:
database positions M×2, query positions Q×2, retrieved database indices Q×K (best first; −1 pads a
short list). Definitions, as in PointNetVLAD's evaluation code:

- a retrieval is a *true positive* when it lies within ``threshold`` metres (≤, like a KD-tree radius
  query) of the query's ground-truth position;
- a query with no database frame within the threshold is *skipped* (it counts in neither the
  numerator nor the denominator);
- Recall@N = share (percent, 0–100) of the evaluated queries with a true positive among the top N;
- Recall@1% uses N = max(round(M / 100), 1), with Python's round (half to even), as PointNetVLAD;
- AR@N (and AR@1%) = mean over query runs of their R@N; runs with no evaluable query are left out;
- ties: ranks are the order the retrievals are given in. Metrics never re-sort; `rank_by_distance`
  sorts by descriptor distance stably, so results at equal distance keep the order they came in.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from model.recall import one_percent_n, recall_curve

POSITIVE_THRESHOLD_M = 25.0
NO_RESULT = -1


def _positions(xy: np.ndarray, what: str) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] < 2:
        raise ValueError(f"{what} must be an N×2 (x, y) array, got shape {xy.shape}")
    return xy[:, :2]


def _retrieved(retrieved: np.ndarray, n_queries: int, n_database: int) -> np.ndarray:
    retrieved = np.asarray(retrieved)
    if retrieved.ndim != 2 or retrieved.shape[0] != n_queries:
        raise ValueError(f"retrieved must be Q×K with Q = {n_queries} queries, got shape {retrieved.shape}")
    if not np.issubdtype(retrieved.dtype, np.integer):
        raise ValueError(f"retrieved must hold integer database indices, got {retrieved.dtype}")
    if retrieved.size and (retrieved.max() >= n_database or retrieved.min() < NO_RESULT):
        raise ValueError(f"retrieved indices must be in [0, {n_database}) or {NO_RESULT} for no result")
    return retrieved


def rank_by_distance(distances: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Database indices re-ordered by ascending descriptor distance, ties kept in the given order."""
    distances = np.asarray(distances, dtype=np.float64)
    indices = np.asarray(indices)
    order = np.argsort(distances, axis=1, kind="stable")
    return np.take_along_axis(indices, order, axis=1)


def has_positive(database_xy: np.ndarray, query_xy: np.ndarray, threshold: float = POSITIVE_THRESHOLD_M):
    """Q bools: whether any database frame lies within ``threshold`` metres of each query."""
    database_xy = _positions(database_xy, "database positions")
    query_xy = _positions(query_xy, "query positions")
    if len(database_xy) == 0:
        return np.zeros(len(query_xy), dtype=bool)
    nearest, _ = cKDTree(database_xy).query(query_xy, k=1)
    return np.asarray(nearest) <= threshold


def true_positive_matrix(
    database_xy: np.ndarray,
    query_xy: np.ndarray,
    retrieved: np.ndarray,
    threshold: float = POSITIVE_THRESHOLD_M,
) -> np.ndarray:
    """Q×K bools: whether retrieval k of query q is within ``threshold`` metres (padding is False)."""
    database_xy = _positions(database_xy, "database positions")
    query_xy = _positions(query_xy, "query positions")
    retrieved = _retrieved(retrieved, len(query_xy), len(database_xy))
    present = retrieved != NO_RESULT
    safe = np.where(present, retrieved, 0)
    if len(database_xy) == 0:
        return np.zeros(retrieved.shape, dtype=bool)
    gaps = np.linalg.norm(database_xy[safe] - query_xy[:, None, :], axis=-1)
    return present & (gaps <= threshold)


@dataclass(frozen=True)
class RunRecall:
    """Recall of one query run against the database: ``recall[n - 1]`` is R@n in percent."""

    recall: np.ndarray  # K values, percent; NaN when no query could be evaluated
    recall_one_percent: float  # percent
    one_percent_n: int
    evaluated: int  # queries with a database frame within the threshold
    skipped: int  # queries without one
    first_hit_rank: np.ndarray  # Q ints: 1-based rank of the first true positive, 0 if none in top K

    def at(self, n: int) -> float:
        """R@n in percent."""
        if not 1 <= n <= len(self.recall):
            raise ValueError(f"R@{n} needs 1 ≤ n ≤ K = {len(self.recall)}")
        return float(self.recall[n - 1])


def evaluate_run(
    database_xy: np.ndarray,
    query_xy: np.ndarray,
    retrieved: np.ndarray,
    threshold: float = POSITIVE_THRESHOLD_M,
) -> RunRecall:
    """R@1..K and R@1% of one query run (see the module doc for the protocol)."""
    database_xy = _positions(database_xy, "database positions")
    hits = true_positive_matrix(database_xy, query_xy, retrieved, threshold)
    evaluable = has_positive(database_xy, query_xy, threshold)
    n_top = one_percent_n(len(database_xy))
    k = hits.shape[1]
    if n_top > k:
        raise ValueError(
            f"Recall@1% of a {len(database_xy)}-frame database needs the top {n_top} results; "
            f"only {k} were retrieved (query with k ≥ {n_top})"
        )
    any_hit = hits.any(axis=1)
    first = np.where(any_hit, hits.argmax(axis=1) + 1, 0)
    evaluated = int(evaluable.sum())
    recall = recall_curve(hits, evaluable)
    one_percent = float(recall[n_top - 1])
    return RunRecall(
        recall=recall,
        recall_one_percent=one_percent,
        one_percent_n=n_top,
        evaluated=evaluated,
        skipped=int(len(evaluable) - evaluated),
        first_hit_rank=first,
    )


def average_recall(runs: Sequence[RunRecall]) -> np.ndarray:
    """AR@1..K: the mean over runs of R@n (runs with no evaluable query left out; NaN if none)."""
    usable = [r.recall for r in runs if r.evaluated]
    if not usable:
        k = len(runs[0].recall) if runs else 0
        return np.full(k, np.nan)
    k = min(len(r) for r in usable)
    return np.mean([r[:k] for r in usable], axis=0)


def average_recall_one_percent(runs: Sequence[RunRecall]) -> float:
    """AR@1%: the mean over runs of R@1% (runs with no evaluable query left out)."""
    usable = [r.recall_one_percent for r in runs if r.evaluated]
    return float(np.mean(usable)) if usable else float("nan")


def recall_at_1_by_condition(
    recall_at_1: Mapping[str, float], conditions: Mapping[str, str]
) -> dict[str, float]:
    """Per-condition R@1: the mean R@1 of the query runs of each condition (NaN runs left out)."""
    grouped: dict[str, list[float]] = {}
    for run, value in recall_at_1.items():
        if run not in conditions:
            raise KeyError(f"no condition given for run {run!r}")
        grouped.setdefault(conditions[run], [])
        if not np.isnan(value):
            grouped[conditions[run]].append(float(value))
    return {cond: (float(np.mean(v)) if v else float("nan")) for cond, v in grouped.items()}


def recall_at_1_vs_threshold(
    database_xy: np.ndarray, query_xy: np.ndarray, retrieved: np.ndarray, thresholds: Sequence[float]
) -> np.ndarray:
    """R@1 (percent) of one run for each positive threshold; the skipped set changes with it."""
    top1 = np.asarray(retrieved)[:, :1]
    values = []
    for threshold in thresholds:
        evaluable = has_positive(database_xy, query_xy, threshold)
        hits = true_positive_matrix(database_xy, query_xy, top1, threshold)[:, 0]
        values.append(100.0 * float(hits[evaluable].mean()) if evaluable.any() else float("nan"))
    return np.array(values, dtype=np.float64)
