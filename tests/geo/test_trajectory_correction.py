"""TrajectoryCorrection: the time function of a strip's trajectory errors and its JSON."""

import numpy as np
import pytest

from plugin.core.geo.trajectory_correction import TrajectoryCorrection


def test_linear_between_knots_constant_beyond():
    c = TrajectoryCorrection([10.0, 20.0], [[0.0, 0.0, 0.0], [1.0, -2.0, 4.0]],
                             np.radians([[0.0, 0.0, 0.0], [0.01, 0.02, -0.03]]))
    dpos, datt = c.at([5.0, 10.0, 15.0, 20.0, 99.0])
    assert dpos[:, 0] == pytest.approx([0.0, 0.0, 0.5, 1.0, 1.0])
    assert dpos[2] == pytest.approx([0.5, -1.0, 2.0])
    assert np.degrees(datt[2]) == pytest.approx([0.005, 0.01, -0.015])
    assert not c.is_constant and not c.is_zero


def test_constant_and_json_round_trip():
    c = TrajectoryCorrection.constant([0.1, 0.2, -0.3], np.radians([0.001, 0.0, 0.002]))
    dpos, datt = c.at(np.arange(4.0))
    assert dpos.shape == (4, 3) and (dpos == [0.1, 0.2, -0.3]).all() and c.is_constant
    back = TrajectoryCorrection.from_json(c.to_json())
    assert back.at([7.0])[1] == pytest.approx(c.at([7.0])[1], abs=1e-15)
    assert TrajectoryCorrection.constant().is_zero


@pytest.mark.parametrize("knots, pos", [([], np.zeros((0, 3))), ([1.0, 1.0], np.zeros((2, 3))),
                                        ([0.0], [[np.nan, 0, 0]])])
def test_malformed_corrections_are_refused(knots, pos):
    with pytest.raises(ValueError):
        TrajectoryCorrection(knots, pos, np.zeros((len(knots), 3)))
