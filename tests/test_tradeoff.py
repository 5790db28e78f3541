"""Clouds compared at matched accuracy (umvs.eval.tradeoff)."""

from __future__ import annotations

from umvs.eval.tradeoff import Measure, match, most_complete

#: DTU's scores are distances in mm: lower is better for both.
ACCURACY, COMPLETENESS = Measure("accuracy", higher_is_better=False), Measure("completeness", higher_is_better=False)


def _curve(*pairs):
    return [{"drop": drop, "accuracy": acc, "completeness": comp} for drop, acc, comp in pairs]


def test_distances_pick_the_most_complete_cloud_no_less_accurate():
    curve = _curve((0.8, 1.5, 7.0), (0.6, 1.6, 6.0), (0.4, 1.7, 5.5), (0.0, 2.0, 5.0))
    assert most_complete(curve, ACCURACY, COMPLETENESS, 1.65)["drop"] == 0.6
    assert most_complete(curve, ACCURACY, COMPLETENESS, 1.6)["drop"] == 0.6  # equal accuracy is no worse
    assert most_complete(curve, ACCURACY, COMPLETENESS, 2.5)["drop"] == 0.0
    assert most_complete(curve, ACCURACY, COMPLETENESS, 1.4) is None


def test_match_says_where_the_candidate_is_less_complete_or_never_as_accurate():
    reference = _curve((0.6, 1.60, 5.8), (0.0, 1.90, 5.0))
    candidate = _curve((0.6, 1.68, 5.4), (0.8, 1.62, 6.1), (0.0, 1.95, 4.6))
    rows = match(reference, candidate, ACCURACY, COMPLETENESS)
    assert rows[0]["candidate"] is None and rows[0]["as_complete"] is False  # nothing of the candidate's is 1.60 accurate
    assert rows[1]["candidate"]["drop"] == 0.6 and rows[1]["as_complete"] is False  # 5.4 mm against 5.0
    rows = match(reference[1:], candidate, ACCURACY, Measure("completeness", higher_is_better=True))
    assert rows[0]["candidate"]["drop"] == 0.8 and rows[0]["as_complete"] is True  # a score where higher is better
