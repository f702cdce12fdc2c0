"""The scripted teacher's noise models on constructed per-step scores (B-Pref semantics)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import expit

from distalign.errors import UserError
from distalign.preference.teacher import TeacherConfig, myopic_weights, teacher_answers


def _pairs(d: np.ndarray, T: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Segments whose sums differ by d: first = d/T per step, second = 0."""
    first = np.repeat(d[:, None] / T, T, axis=1)
    return first, np.zeros_like(first)


def test_oracle_prefers_the_larger_sum_and_ties_are_equal():
    a, b = _pairs(np.array([1.0, -2.0, 0.0]))
    ans = teacher_answers(TeacherConfig(), a, b, np.random.default_rng(0))
    assert ans.kept.all()
    np.testing.assert_array_equal(ans.label, [1.0, 0.0, 0.5])


def test_bradley_terry_answers_follow_sigmoid_beta_d():
    rng = np.random.default_rng(1)
    n = 20_000
    for d, beta in ((0.5, 2.0), (-1.0, 0.7)):
        a, b = _pairs(np.full(n, d))
        ans = teacher_answers(TeacherConfig(beta=beta), a, b, rng)
        p = expit(beta * d)
        assert abs(ans.label.mean() - p) < 4 * math.sqrt(p * (1 - p) / n)


def test_mistakes_flip_the_oracle_at_rate_eps():
    n = 20_000
    a, b = _pairs(np.ones(n))
    ans = teacher_answers(TeacherConfig(eps_mistake=0.2), a, b, np.random.default_rng(2))
    assert abs((ans.label == 0.0).mean() - 0.2) < 4 * math.sqrt(0.16 / n)


def test_skip_drops_queries_whose_best_segment_is_below_the_threshold():
    a = np.array([[0.1, 0.1], [1.0, 1.0], [0.2, 0.2]])
    b = np.array([[0.0, 0.0], [0.0, 0.0], [0.6, 0.6]])
    ans = teacher_answers(TeacherConfig(skip=0.5), a, b, np.random.default_rng(0), scale=2.0)
    # max sums 0.2, 2.0, 1.2 against skip * scale = 1.0
    np.testing.assert_array_equal(ans.kept, [False, True, True])
    assert np.isnan(ans.label[0])
    np.testing.assert_array_equal(ans.label[1:], [1.0, 0.0])


def test_equal_answers_are_half_and_never_flipped():
    d = np.array([0.05, 3.0] * 500)
    a, b = _pairs(d)
    ans = teacher_answers(TeacherConfig(equal=0.1, eps_mistake=0.5), a, b,
                          np.random.default_rng(3), scale=1.0)
    assert (ans.label[0::2] == 0.5).all()
    assert set(np.unique(ans.label[1::2])) <= {0.0, 1.0}


def test_myopic_teacher_weights_late_steps_more():
    np.testing.assert_allclose(myopic_weights(3, 0.5), [0.25, 0.5, 1.0])
    early = np.array([[1.0, 0.0, 0.0]])  # sum 1.0, myopic 0.25
    late = np.array([[0.0, 0.0, 0.9]])  # sum 0.9, myopic 0.9
    rng = np.random.default_rng(0)
    assert teacher_answers(TeacherConfig(), early, late, rng).label[0] == 1.0
    assert teacher_answers(TeacherConfig(gamma=0.5), early, late, rng).label[0] == 0.0


def test_myopic_teacher_refuses_telescoped_advantage_terms():
    a, b = _pairs(np.ones(2))
    with pytest.raises(UserError, match="telescope"):
        teacher_answers(TeacherConfig(gamma=0.9), a, b, np.random.default_rng(0),
                        telescoped=True)


@pytest.mark.parametrize("kw", [{"beta": 0.0}, {"gamma": 1.5}, {"eps_mistake": 0.7},
                                {"skip": -1.0}, {"equal": math.nan}])
def test_bad_teacher_parameters_are_refused(kw):
    with pytest.raises(UserError):
        TeacherConfig(**kw)
