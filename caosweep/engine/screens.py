"""Disk cache of the turbulence phase screens of a job.

Jobs of a sweep that share a seed and an r0 (common random numbers: every job on the same r0
index) use identical screens; generating the 9 layers of 2048^2 px takes ~5 s, loading them
~0.1 s.  The cache key is a hash of everything the screens depend on (the turbulence seed
stream, screen and pupil sampling, r0, L0, layer weights and ``SCREENS_VERSION``, which
names the screen model), not of the wind, which only moves them.  Files are plain ``.npy``
float32 arrays (the padded B-spline coefficient screens) written atomically and read with
``allow_pickle=False``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from caosweep.atomic import atomic_write
from caosweep.config import AtmosphereConfig
from caosweep.keys import content_key
from caosweep.optics.atmosphere import (
    FrozenFlowAtmosphere,
    atmosphere_from_padded_screens,
    make_atmosphere,
)

#: Version of the cached screens' model: 1 = band-limited FFT screens stored as samples
#: (bilinear shifts); 2 = :data:`caosweep.optics.atmosphere.SCREEN_MODEL` (point-sampled,
#: aliased von Karman spectrum, stored as cubic B-spline coefficients).  Also part of the
#: sweep jobs' keys (caosweep.sweep.expand), so no result of another model is reused.
SCREENS_VERSION = 2
#: Screens larger than this [bytes] are not cached (keeps the cache folder bounded).
MAX_CACHED_BYTES = 1 << 30


def screens_key(cfg: AtmosphereConfig, pupil_px: int, pixel_m: float, seed_entropy) -> str:
    doc = {"v": SCREENS_VERSION, "seed": str(seed_entropy), "screen_px": cfg.screen_px,
           "pupil_px": pupil_px, "pixel_m": pixel_m, "r0": cfg.r0_m, "L0": cfg.L0_m,
           "w": list(cfg.layer_weights)}
    return content_key(doc, 20)


def cached_atmosphere(cfg: AtmosphereConfig, pupil_px: int, pixel_m: float,
                      seed_seq: np.random.SeedSequence, cache_dir: Path | None
                      ) -> FrozenFlowAtmosphere:
    """``make_atmosphere`` with its screens drawn from ``seed_seq``, through the cache."""
    if cache_dir is None:
        return make_atmosphere(cfg, pupil_px, pixel_m, np.random.default_rng(seed_seq))
    key = screens_key(cfg, pupil_px, pixel_m, (seed_seq.entropy, seed_seq.spawn_key))
    path = Path(cache_dir) / f"screens-{key}.npy"
    if path.exists():
        try:
            return atmosphere_from_padded_screens(cfg, np.load(path, allow_pickle=False),
                                                  pupil_px, pixel_m)
        except (OSError, ValueError):
            pass                                   # damaged or stale: regenerate
    atm = make_atmosphere(cfg, pupil_px, pixel_m, np.random.default_rng(seed_seq))
    arr = atm.coeffs_padded_opd_m
    if arr.nbytes <= MAX_CACHED_BYTES:
        try:
            atomic_write(path, lambda fh: np.save(fh, np.ascontiguousarray(arr)))
        except OSError:
            pass                                   # a full disk only costs speed
    return atm
