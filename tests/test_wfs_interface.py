"""The WavefrontSensor interface (optics.wfs): both sensors implement it, take the OPD over
the pupil pixels, and give exactly the signal of the same OPD on the pupil grid."""

import numpy as np
import pytest

from caosweep.optics.pupil import make_pupil
from caosweep.optics.pyramid import make_pyramid
from caosweep.optics.shack_hartmann import make_shack_hartmann
from caosweep.optics.wfs import WavefrontSensor


@pytest.fixture(scope="module")
def sensors():
    pupil = make_pupil(8.0, 1.16, 72)
    return pupil, {"sh": make_shack_hartmann(pupil, 12, 790e-9),
                   "pyramid": make_pyramid(pupil, 6, 790e-9)}


@pytest.mark.parametrize("name", ["sh", "pyramid"])
def test_sensor_implements_the_interface_on_pupil_pixels(sensors, name):
    pupil, all_ = sensors
    wfs = all_[name]
    assert isinstance(wfs, WavefrontSensor)
    assert np.array_equal(wfs.pupil_mask, pupil.mask)
    opd = np.random.default_rng(3).normal(size=pupil.n_valid) * 20e-9
    grid = np.zeros(pupil.mask.shape)
    grid[pupil.mask] = opd
    sig = wfs.measure(opd, 300.0, np.random.default_rng(1), 0.5)
    frame = wfs.frame(grid, 300.0, np.random.default_rng(1), 0.5)
    ref = wfs.slopes(frame, 300.0) if name == "sh" else wfs.signal(frame)
    np.testing.assert_array_equal(sig, ref)           # bit for bit
    assert sig.shape == (wfs.n_meas,)
    with pytest.raises(ValueError, match="pupil pixels"):
        wfs.measure(grid, 300.0)                      # a map is not the interface
