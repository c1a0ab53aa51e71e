"""evaluation/metrics.py on hand-made cases whose recalls are worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evaluation.metrics import (
    average_recall,
    average_recall_one_percent,
    evaluate_run,
    has_positive,
    rank_by_distance,
    recall_at_1_by_condition,
    recall_at_1_vs_threshold,
    true_positive_matrix,
)
from model.recall import one_percent_n

# five database frames 30 m apart along x
DB = np.array([[0.0, 0.0], [30.0, 0.0], [60.0, 0.0], [90.0, 0.0], [120.0, 0.0]])


def test_skipped_query_and_positive_at_rank_3():
    queries = np.array(
        [
            [1.0, 0.0],  # positive db0, retrieved first
            [59.0, 0.0],  # positive db2, retrieved third
            [500.0, 500.0],  # nothing within 25 m: skipped
            [91.0, 5.0],  # positive db3, never retrieved (db4 is 29.4 m away)
        ]
    )
    retrieved = np.array([[0, 1, 2], [4, 3, 2], [0, 1, 2], [0, 1, 4]])
    run = evaluate_run(DB, queries, retrieved)
    assert (run.evaluated, run.skipped) == (3, 1)
    np.testing.assert_allclose(run.recall, [100 / 3, 100 / 3, 200 / 3])
    assert run.at(1) == pytest.approx(33.333333) and run.at(3) == pytest.approx(66.666667)
    assert run.first_hit_rank.tolist() == [1, 3, 0, 0]
    assert run.one_percent_n == 1 and run.recall_one_percent == pytest.approx(100 / 3)


def test_threshold_is_inclusive():
    queries = np.array([[25.0, 0.0], [-25.001, 0.0]])
    assert has_positive(DB, queries).tolist() == [True, False]
    hits = true_positive_matrix(DB, queries, np.array([[0, 1], [0, 1]]))
    assert hits.tolist() == [[True, True], [False, False]]  # 25 m from db0 and 5 m from db1


def test_ties_keep_the_returned_order():
    # two results at the same descriptor distance: the one returned first ranks first
    distances = np.array([[0.5, 0.5, 0.7]])
    indices = np.array([[4, 0, 1]])  # db4 is a negative for a query at the origin, db0 a positive
    ranked = rank_by_distance(distances, indices)
    np.testing.assert_array_equal(ranked, [[4, 0, 1]])
    run = evaluate_run(DB, np.array([[0.0, 0.0]]), ranked)
    np.testing.assert_allclose(run.recall, [0.0, 100.0, 100.0])
    # out of order input is sorted by distance, equal distances stay as given
    np.testing.assert_array_equal(
        rank_by_distance(np.array([[0.7, 0.5, 0.5]]), np.array([[7, 8, 9]])), [[8, 9, 7]]
    )


def test_one_percent_rule():
    assert [one_percent_n(m) for m in (1, 49, 50, 149, 150, 250, 251, 350, 2549)] == [
        1,
        1,
        1,
        1,
        2,
        2,
        3,
        4,
        25,
    ]
    # |db| = 350 → N = 4: a positive at rank 4 counts, at rank 5 does not
    db = np.column_stack([np.arange(350) * 100.0, np.zeros(350)])
    queries = np.array([[0.0, 0.0], [1000.0, 0.0]])
    retrieved = np.array([[5, 6, 7, 0, 8], [5, 6, 7, 8, 10]])
    run = evaluate_run(db, queries, retrieved)
    assert run.one_percent_n == 4
    assert run.recall_one_percent == pytest.approx(50.0)
    np.testing.assert_allclose(run.recall, [0.0, 0.0, 0.0, 50.0, 100.0])
    with pytest.raises(ValueError, match="top 4"):
        evaluate_run(db, queries, retrieved[:, :3])


def test_padding_and_short_lists():
    run = evaluate_run(DB, np.array([[0.0, 0.0]]), np.array([[-1, 0]]))
    np.testing.assert_allclose(run.recall, [0.0, 100.0])


def test_all_queries_skipped_gives_nan_and_is_left_out_of_averages():
    empty = evaluate_run(DB, np.array([[1000.0, 0.0]]), np.array([[0, 1]]))
    assert empty.evaluated == 0 and math.isnan(empty.at(1))
    good = evaluate_run(DB, np.array([[0.0, 0.0], [30.0, 0.0]]), np.array([[0, 1], [2, 1]]))
    half = evaluate_run(DB, np.array([[60.0, 0.0], [90.0, 0.0]]), np.array([[2, 0], [0, 1]]))
    np.testing.assert_allclose(good.recall, [50.0, 100.0])
    np.testing.assert_allclose(half.recall, [50.0, 50.0])
    np.testing.assert_allclose(average_recall([good, half, empty]), [50.0, 75.0])
    assert average_recall_one_percent([good, half, empty]) == pytest.approx(50.0)
    assert math.isnan(average_recall([empty])[0])


def test_recall_at_1_by_condition():
    r1 = {"q_sun_a": 50.0, "q_sun_b": 100.0, "q_night": 20.0, "q_rain": float("nan")}
    conditions = {"q_sun_a": "sun", "q_sun_b": "sun", "q_night": "night", "q_rain": "rain"}
    got = recall_at_1_by_condition(r1, conditions)
    assert got["sun"] == pytest.approx(75.0) and got["night"] == pytest.approx(20.0)
    assert math.isnan(got["rain"])
    with pytest.raises(KeyError, match="q_snow"):
        recall_at_1_by_condition({"q_snow": 1.0}, conditions)


def test_recall_vs_threshold_changes_the_skipped_set():
    db = np.array([[0.0, 0.0], [100.0, 0.0]])
    queries = np.array([[15.0, 0.0], [104.0, 0.0]])  # q0 right at 15 m; q1 wrongly matched to db0
    retrieved = np.array([[0, 1], [0, 1]])
    # at 10 m q0 has no positive (skipped) and q1 misses → 0 %; at 20 m q0 hits, q1 misses → 50 %
    np.testing.assert_allclose(recall_at_1_vs_threshold(db, queries, retrieved, [10.0, 20.0]), [0.0, 50.0])


def test_input_validation():
    with pytest.raises(ValueError, match=r"\[0, 5\)"):
        evaluate_run(DB, np.array([[0.0, 0.0]]), np.array([[5]]))
    with pytest.raises(ValueError, match="Q×K"):
        evaluate_run(DB, np.array([[0.0, 0.0]]), np.array([0]))
    with pytest.raises(ValueError, match="integer"):
        evaluate_run(DB, np.array([[0.0, 0.0]]), np.array([[0.0]]))
