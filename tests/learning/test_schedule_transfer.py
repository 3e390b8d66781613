"""Step 15: carrying searched schedules from sources to a target (app/learning/schedule_transfer.py)."""

import numpy as np
import pytest

from app.control.schedule import PARAMETERS, GainSchedule, ScheduleBounds
from app.learning import schedule_transfer as tr
from app.learning.schedule_search import ParameterSpace

WIDE = ScheduleBounds(scale_min=0.01, scale_max=2.0)


def _source(name, limit, scales, threshold=0.3, width=0.05):
    return tr.SourceSchedule(name, GainSchedule.from_vector([*scales, threshold, width], WIDE), limit)


A = _source("a", 1.0, [0.9, 0.2, 0.8, 0.3, 0.9, 0.1])
B = _source("b", 0.5, [0.5, 0.05, 0.4, 0.2, 0.45, 0.05], threshold=0.2)


def test_parameter_weights_follow_the_dimension_groups_and_sum_to_one():
    W = np.array([[1.0, 0.0, 0.25, 0.5, 0.5, 1.0], [0.0, 1.0, 0.75, 0.5, 0.5, 0.0]])
    w = tr.parameter_weights(W)
    assert w.shape == (2, len(PARAMETERS)) and np.allclose(w.sum(axis=0), 1.0)
    assert np.allclose(w[:, PARAMETERS.index("contact_lateral")], [0.5, 0.5])  # mean of x and y
    assert np.allclose(w[:, PARAMETERS.index("free_axial")], [0.25, 0.75])  # z alone
    with pytest.raises(ValueError, match="weights"):
        tr.parameter_weights([[0.5] * 5])


def test_one_source_carries_over_in_units_of_the_stable_limit():
    w = tr.parameter_weights(tr.one_source_weights(2, 1))
    carried = tr.mixture([A, B], w, WIDE, target_limit=0.8)
    v, src = carried.vector(), B.schedule.vector()
    assert np.allclose(v[:6], src[:6] / 0.5 * 0.8) and np.allclose(v[6:], src[6:])  # forces as they are
    etcl = tr.mixture([A, B], w, WIDE, unit="etcl")
    assert np.allclose(etcl.vector(), src)


def test_the_mixture_is_geometric_and_stays_inside_the_target_bounds():
    w = tr.parameter_weights(tr.equal_weights(2))
    mixed = tr.mixed_vector([A, B], w)
    assert np.allclose(mixed, np.sqrt(A.relative() * B.relative()))
    tight = ScheduleBounds(scale_min=0.05, scale_max=0.6)
    s = tr.mixture([A, B], w, tight, target_limit=0.6)
    lo, hi = tight.low_high()
    assert np.all(s.vector() >= lo) and np.all(s.vector() <= hi) and s.bounds == tight


def test_the_spread_is_narrow_when_sources_agree_and_capped_at_the_cold_step():
    space = ParameterSpace(WIDE)
    same = [A, tr.SourceSchedule("a2", A.schedule, A.stable_limit)]
    assert tr.spread(same, tr.parameter_weights(tr.equal_weights(2)), space, 1.0, 0.2) == tr.SIGMA_MIN
    far = _source("far", 1.0, [0.02] * 6, threshold=2.5, width=0.9)
    assert tr.spread([A, far], tr.parameter_weights(tr.equal_weights(2)), space, 1.0, 0.2) == 0.2
