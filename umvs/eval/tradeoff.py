"""Two models' fused clouds compared at matched accuracy.

A fusion setting is an operating point: a stricter confidence test gives a smaller,
more accurate cloud. Two models whose confidences rank their pixels differently (a
post-trained model and the pre-trained one it came from) land at different points of
their trade-offs under one setting, so comparing their clouds at that setting mixes
how good each model is with where the setting put it. :func:`match` compares them at
equal accuracy instead: for each point of the reference model's curve (its clouds at
:func:`umvs.eval.fusion.sweep_config`'s drops), the candidate's most complete cloud
that is no less accurate.

Example:
    >>> box, points = Measure("inside_box"), Measure("num_points")
    >>> before = [{"drop": 0.6, "num_points": 100, "inside_box": 0.92}]
    >>> after = [{"drop": 0.6, "num_points": 90, "inside_box": 0.97},
    ...          {"drop": 0.4, "num_points": 120, "inside_box": 0.95},
    ...          {"drop": 0.0, "num_points": 150, "inside_box": 0.90}]
    >>> [(row["candidate"]["drop"], row["as_complete"]) for row in match(before, after, box, points)]
    [(0.4, True)]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

__all__ = ["Measure", "match", "most_complete"]


@dataclass(frozen=True)
class Measure:
    """A score of a cloud: its key in the score dicts and which way is better (DTU's
    accuracy and completeness are distances: lower is better)."""

    key: str
    higher_is_better: bool = True

    def at_least_as_good(self, value: float, than: float) -> bool:
        return value >= than if self.higher_is_better else value <= than


def most_complete(curve: Sequence[Mapping], accuracy: Measure, completeness: Measure, no_less_accurate_than: float) -> Mapping | None:
    """The entry of ``curve`` (one score dict per fusion setting) with the best
    ``completeness`` among those whose ``accuracy`` is at least as good as
    ``no_less_accurate_than``; ``None`` where no entry is that accurate."""
    eligible = [entry for entry in curve if accuracy.at_least_as_good(entry[accuracy.key], no_less_accurate_than)]
    if not eligible:
        return None
    sign = 1.0 if completeness.higher_is_better else -1.0
    return max(eligible, key=lambda entry: sign * entry[completeness.key])


def match(reference: Sequence[Mapping], candidate: Sequence[Mapping], accuracy: Measure, completeness: Measure) -> list[dict]:
    """For each entry of the ``reference`` curve: ``reference`` (that entry),
    ``candidate`` (:func:`most_complete` of the ``candidate`` curve at its accuracy, or
    ``None``) and ``as_complete`` (whether that cloud is at least as complete; ``False``
    where the candidate has no cloud that accurate)."""
    rows = []
    for entry in reference:
        best = most_complete(candidate, accuracy, completeness, entry[accuracy.key])
        as_complete = best is not None and completeness.at_least_as_good(best[completeness.key], entry[completeness.key])
        rows.append({"reference": dict(entry), "candidate": None if best is None else dict(best), "as_complete": as_complete})
    return rows
