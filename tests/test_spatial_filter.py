"""The Fourier filters of caosweep.optics.spatial_filter: the perfect anti-aliasing filter
(run.anti_aliasing) and the SH focal-plane field stop."""

import numpy as np
import pytest

from caosweep.optics.pupil import make_pupil
from caosweep.optics.spatial_filter import make_field_stop, make_phase_lowpass


@pytest.fixture(scope="module")
def pupil():
    return make_pupil(8.0, 1.16, 72)          # 12 px per 0.667-m pitch below


def _wave(pupil, fx, fy, phase=0.3):
    n = pupil.n
    x = (np.arange(n) - n / 2 + 0.5) * pupil.pixel_m
    return np.cos(2 * np.pi * (fx * x[None, :] + fy * x[:, None]) + phase)


def test_lowpass_keeps_the_dm_band_and_removes_the_rest(pupil):
    """A wave well inside |f| < 1/(2 pitch) passes (to 20 % RMS of the wave: measured 16 %,
    the edge of the truncated pupil); one well above the cutoff is removed to < 10 % of its
    RMS (measured 7 %: the pupil edge's diffraction of it)."""
    pitch = 8.0 / 12
    lp = make_phase_lowpass(pupil.mask, pupil.pixel_m, pitch)
    fc = 1 / (2 * pitch)
    low = _wave(pupil, 0.3 * fc, 0.2 * fc)[pupil.mask]
    high = _wave(pupil, 1.6 * fc, 0.1 * fc)[pupil.mask]
    out_low = lp.filter_pupil(low)
    out_high = lp.filter_pupil(high)
    assert np.std(out_low - low) < 0.20 * np.std(low)
    assert np.std(out_high - out_high.mean()) < 0.10 * np.std(high)
    # linear, piston preserved
    out_sum = lp.filter_pupil(low + high + 2.0)
    np.testing.assert_allclose(out_sum, out_low + out_high - low.mean() - high.mean()
                               + (low + high + 2.0).mean(), atol=1e-9)


def test_field_stop_flux_loss_and_pass_band(pupil):
    """A flat field through a 1 lambda/d stop loses the light diffracted by the pupil
    outside |f| < 1/(2 d) (measured 4.2 % for this pupil and d = D/12; 2-10 % accepted),
    0.5 lambda/d more (9.9 %), a wide stop (20 lambda/d) < 1 %."""
    field = pupil.amplitude.astype(complex)
    e0 = np.sum(np.abs(field) ** 2)
    d = 8.0 / 12
    narrow = make_field_stop(pupil.n, pupil.pixel_m, d, 1.0).filter_field(field)
    wide = make_field_stop(pupil.n, pupil.pixel_m, d, 20.0).filter_field(field)
    loss_narrow = 1 - np.sum(np.abs(narrow) ** 2) / e0
    loss_wide = 1 - np.sum(np.abs(wide) ** 2) / e0
    half = make_field_stop(pupil.n, pupil.pixel_m, d, 0.5).filter_field(field)
    loss_half = 1 - np.sum(np.abs(half) ** 2) / e0
    assert 0.02 < loss_narrow < 0.10
    assert loss_half > loss_narrow
    assert -1e-12 <= loss_wide < 0.01


def test_sh_with_a_wide_stop_is_the_plain_sh_and_a_narrow_one_loses_light(pupil):
    """A 30 lambda/d stop passes all that matters: spots equal to the plain SH's to 2e-3 of
    the peak; a 1 lambda/d stop keeps a centred reference for the fully illuminated
    subapertures (symmetry).  (Its flux loss is in the field, test above; inside the
    3 lambda/d field of view the smoothed spot may even hold more light than the plain
    sinc^2 spot, whose wings fall outside.)"""
    from caosweep.optics.shack_hartmann import make_shack_hartmann

    plain = make_shack_hartmann(pupil, 12, 790e-9)
    wide = make_shack_hartmann(pupil, 12, 790e-9, spatial_filter_lambda_d=30.0)
    narrow = make_shack_hartmann(pupil, 12, 790e-9, spatial_filter_lambda_d=1.0)
    rng = np.random.default_rng(1)
    opd = np.zeros(pupil.mask.shape)
    opd[pupil.mask] = 50e-9 * rng.standard_normal(pupil.n_valid)
    a, b = plain.spots(opd), wide.spots(opd)
    assert np.max(np.abs(a - b)) < 2e-3 * a.max()
    full = plain.illumination[plain.valid] > 0.999
    ref = narrow.reference_slopes.reshape(2, -1)[:, full]
    assert np.abs(ref).max() < 0.2
