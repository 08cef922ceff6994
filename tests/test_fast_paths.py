"""The fast paths of issue 15 give what the slow ones gave: the bound's Halton draws, the recording reader."""

from __future__ import annotations

import numpy as np
import pytest

from benchctl.calib.crlb import halton


@pytest.mark.parametrize("d", [1, 3, 6, 25])
def test_halton_is_scipys_unscrambled_sequence(d):
    from scipy.stats import qmc

    n = 1000
    assert np.array_equal(halton(n, d), qmc.Halton(d=d, scramble=False).random(n))
