"""The human-likeness classifier: AUC arithmetic and its behaviour on separable/identical sets."""

import numpy as np
import pytest

from cocarry.eval.humanlike import out_of_fold_probabilities, roc_auc


def test_auc_known_cases():
    assert roc_auc([1, 1, 0, 0], [0.9, 0.8, 0.2, 0.1]) == 1.0
    assert roc_auc([1, 1, 0, 0], [0.1, 0.2, 0.8, 0.9]) == 0.0
    assert roc_auc([1, 0, 1, 0], [0.5, 0.5, 0.5, 0.5]) == 0.5
    # one inversion out of 2 x 2 pairs
    assert roc_auc([1, 1, 0, 0], [0.9, 0.3, 0.5, 0.1]) == pytest.approx(0.75)
    with pytest.raises(ValueError):
        roc_auc([1, 1], [0.1, 0.2])


def test_separable_sets_are_told_apart_and_identical_ones_are_not():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, (60, 5))
    b = rng.normal(0, 1, (60, 5))
    y = np.r_[np.ones(60), np.zeros(60)]
    same = out_of_fold_probabilities(np.r_[a, b], y, np.random.default_rng(1))
    assert abs(roc_auc(y, same) - 0.5) < 0.15
    shifted = out_of_fold_probabilities(np.r_[a + 3, b], y, np.random.default_rng(1))
    assert roc_auc(y, shifted) > 0.97
