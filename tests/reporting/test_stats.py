import math

import pytest

from ttf_vla.reporting.stats import newcombe_paired_interval, sign_test_p, wilson_interval


def test_statistics_against_known_values():
    assert sign_test_p(0, 0) == 1.0
    assert sign_test_p(3, 3) == 1.0
    assert sign_test_p(0, 6) == pytest.approx(2 / 64)
    assert sign_test_p(6, 16) == pytest.approx(2 * sum(math.comb(22, i) for i in range(7)) / 2**22)
    # Cavo et al. 2012 paired table [[59, 6], [16, 80]]: Newcombe interval -0.1186 to -0.0046 (Fagerland et al.).
    low, high = newcombe_paired_interval(59, 6, 16, 80)
    assert (round(low, 4), round(high, 4)) == (-0.1186, -0.0046)
    # All pairs agree: the interval is not degenerate and stays inside [-1, 1].
    low, high = newcombe_paired_interval(5, 0, 0, 5)
    assert -1 <= low < 0 < high <= 1
    assert newcombe_paired_interval(0, 0, 0, 0) is None
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and 0.25 < high < 0.35
