"""studies/failure_detection.py's metrics: the AUROC by the rank sum, precision and recall (the
tables themselves are pinned by hand in test_report_golden.py)."""
from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "studies"))
import failure_detection  # noqa: E402


def auroc_brute(scores, labels) -> float:
    """P(score of a random positive > score of a random negative), ties counting half."""
    pos = [s for s, y in zip(scores, labels) if y]
    neg = [s for s, y in zip(scores, labels) if not y]
    wins = sum(1.0 if p > n else 0.5 if p == n else 0.0 for p, n in itertools.product(pos, neg))
    return wins / (len(pos) * len(neg))


@given(st.lists(st.tuples(st.integers(0, 5), st.booleans()), min_size=2, max_size=30))
def test_auroc_matches_brute_force(pairs):
    scores, labels = [float(s) for s, _ in pairs], [y for _, y in pairs]
    got = failure_detection.auroc(scores, labels)
    if all(labels) or not any(labels):
        assert np.isnan(got)
    else:
        assert got == pytest.approx(auroc_brute(scores, labels), abs=1e-12)


def test_auroc_of_a_perfect_and_a_reversed_detector():
    assert failure_detection.auroc([0.1, 0.2, 0.9, 1.0], [False, False, True, True]) == 1.0
    assert failure_detection.auroc([0.9, 1.0, 0.1, 0.2], [False, False, True, True]) == 0.0


def test_precision_recall_by_hand():
    p, r = failure_detection.precision_recall([True, True, False, False, True], [True, False, True, False, True])
    assert (p, r) == (pytest.approx(2 / 3), pytest.approx(2 / 3))
