"""The analytic tier: the cascade AO system in the spatial-frequency domain (issue 18).

A Fourier-domain error budget (Rigaut, Veran & Lai 1998; Jolissaint 2006; Males & Guyon
2018 for the coronagraphic image) generalised to the two-stage multi-rate cascade: the
Sec. 2 temporal analysis of the paper (``caosweep.control``) applied at every
spatial frequency of a frozen-flow atmosphere.  One module per term:

* :mod:`.atmosphere` -- von Karman PSD per layer, wind velocities, control regions;
* :mod:`.temporal`   -- the cascade's power transfer of one temporal line per spatial
  frequency (turbulence, stage-1 measurement errors, stage-2 measurement errors);
* :mod:`.aliasing`   -- Shack-Hartmann and pyramid aliasing (Rigaut et al. 1998);
* :mod:`.noise`      -- photon + read-out noise of both WFS and its reconstruction PSD;
* :mod:`.psf`        -- residual PSD -> long-exposure PSF and perfect-coronagraph image,
  contrast curves with a speckle-noise model;
* :mod:`.setup`      -- the per-geometry set-up (grid, pupil, WFS sensitivities; cached);
* :mod:`.model`      -- :func:`simulate`, a configuration to a ``JobResult``.

The model and its limits: ``docs/ANALYTIC.md``.
"""

from caosweep.analytic.model import simulate

__all__ = ["simulate"]
