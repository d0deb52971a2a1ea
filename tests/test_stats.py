"""Student's t-test against published table values."""

from __future__ import annotations

import pytest

from shared.stats import regularized_incomplete_beta, student_t_test, t_two_sided_p


def test_t_tail_matches_tables():
    assert t_two_sided_p(2.228, 10) == pytest.approx(0.05, abs=2e-4)  # the 95% quantile, df 10
    assert t_two_sided_p(12.706, 1) == pytest.approx(0.05, abs=2e-4)
    assert t_two_sided_p(2.0, 10) == pytest.approx(0.07339, abs=1e-4)
    assert t_two_sided_p(0.0, 5) == pytest.approx(1.0)
    assert regularized_incomplete_beta(2.0, 3.0, 0.4) == pytest.approx(0.5248, abs=1e-4)


def test_two_sample_test():
    a = [61, 52, 45, 44, 70, 58, 49, 50]
    b = [83, 79, 65, 61, 90, 77, 84]
    result = student_t_test(a, b)
    assert result.df == 13 and result.t < 0
    assert result.p_two_sided < 0.01
    same = student_t_test([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert same.t == 0.0 and same.p_two_sided == pytest.approx(1.0)
    with pytest.raises(ValueError):
        student_t_test([1.0], [2.0, 3.0])
