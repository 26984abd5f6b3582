"""Science frames without a stroboscopic bias (issue 15 part 1): the default cadence samples
every stage-2 sub-step of a stage-1 frame equally, so its long exposure equals the
every-step one."""

import math
import warnings

import numpy as np
import pytest

from caosweep.config import ConfigWarning, SystemConfig, apply_overrides
from caosweep.engine.loop import simulate
from caosweep.engine.speckle import science_radius_lambda_d
from caosweep.optics.science import ANNULI_LAMBDA_D, annulus_mask


def test_default_cadences_are_coprime_with_the_rate_ratio():
    cfg = SystemConfig()
    assert math.gcd(cfg.science.psf_every_steps, cfg.rate_ratio) == 1
    assert math.gcd(cfg.fast.psf_every_steps, cfg.rate_ratio) == 1
    assert cfg.science_cadence_bias() == ""


def test_a_cadence_sharing_a_factor_with_the_rate_ratio_warns():
    with pytest.warns(ConfigWarning, match="science.psf_every_steps = 4 shares a factor 4"):
        apply_overrides(SystemConfig(), {"science.psf_every_steps": 4})
    with pytest.warns(ConfigWarning, match="sample 2 of the 4"):
        apply_overrides(SystemConfig(), {"science.psf_every_steps": 6})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        apply_overrides(SystemConfig(), {"science.psf_every_steps": 3})      # co-prime
        apply_overrides(SystemConfig(), {"science.psf_every_steps": 100000})  # no frames
        apply_overrides(SystemConfig(), {"stage2.rate_hz": 1000.0,            # n = 1
                                         "science.psf_every_steps": 4})


class _A1Frames:
    """Per science frame: its step, the A1 mean coronagraphic intensity, its PSF."""

    def __init__(self, mask):
        self.mask, self.steps, self.a1, self.psf = mask, [], [], []

    def science_frame(self, step, psf, coro):
        self.steps.append(step)
        self.a1.append(coro[self.mask].mean())
        self.psf.append(psf)


def test_default_cadence_long_exposure_equals_every_step(small_cfg, cache_dir):
    """Stage 1 alone (where the bias is: DM1 holds its command over the n = 4 sub-steps, so
    the residual depends on the sub-step), small system, 0.25 s at I = 5.

    The every-step run and the default-cadence run see the same turbulence and noise (the
    PSFs draw no random numbers), so the comparison is paired: the relevant noise is the
    sub-sampling noise of a cadence, measured here as the spread of the A1 contrast of the
    5 offsets of a 5-step cadence (0.02 % in this run; all unbiased).  Tolerance: 1 %
    (~50 x that spread, so seeds do not matter).  The run's own statistical error on A1
    (batch means over 20-ms blocks, 3 %) is irrelevant to a paired comparison.  Power
    check: the old cadence (every 4 steps = always the last sub-step) is biased by more
    than 2 % (measured +3.9 %; the four sub-step phases span -3.5 % to +3.9 %)."""
    base = apply_overrides(small_cfg, {"run.stages": 1, "star.mag_I": 5.0,
                                       "run.duration_s": 0.25, "run.burn_in_s": 0.05})
    mask = annulus_mask(science_radius_lambda_d(base), *ANNULI_LAMBDA_D["A1"])
    obs = _A1Frames(mask)
    every = simulate(apply_overrides(base, {"science.psf_every_steps": 1}),
                     cache_dir=cache_dir, observer=obs)
    default = simulate(base, cache_dir=cache_dir)
    assert every.status == default.status == "ok"
    k = np.asarray(obs.steps)
    a1 = np.asarray(obs.a1)
    psf = np.asarray(obs.psf)

    def a1_contrast(sel):          # as the loop computes it: mean A1 / peak of mean PSF
        return a1[sel].mean() / psf[sel].mean(axis=0).max()

    ref = every.annulus_mean_contrast["A1"]
    assert a1_contrast(np.ones(k.size, bool)) == pytest.approx(ref, rel=1e-9)
    e = base.science.psf_every_steps
    offsets = [a1_contrast((k + 1) % e == j) / ref for j in range(e)]
    spread = float(np.std(offsets, ddof=1))
    assert spread < 0.002
    assert default.annulus_mean_contrast["A1"] == pytest.approx(
        a1_contrast((k + 1) % e == 0), rel=1e-9)           # the loop's own cadence
    assert default.annulus_mean_contrast["A1"] == pytest.approx(ref, rel=0.01)
    strobe = a1_contrast((k + 1) % base.rate_ratio == 0) / ref
    assert abs(strobe - 1) > 0.02
