"""Telescope pupil: an annular aperture on a square grid (paper, Table 1: D = 8 m,
central obstruction 1.16 m)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def pixel_coordinates(n: int, pixel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) coordinates [m] of pixel centres on an ``n x n`` grid centred on the axis.

    ``x`` varies along the last axis (columns), ``y`` along the first (rows).
    """
    c = (np.arange(n) - (n - 1) / 2.0) * pixel_m
    return np.meshgrid(c, c)


@dataclass(frozen=True)
class Pupil:
    """Binary annular pupil.

    Attributes
    ----------
    mask : (n, n) bool array, True inside the aperture.
    diameter_m, obstruction_m : outer and central-obstruction diameters [m].
    pixel_m : pixel size [m].
    """

    mask: np.ndarray
    diameter_m: float
    obstruction_m: float
    pixel_m: float

    @property
    def n(self) -> int:
        return self.mask.shape[0]

    @property
    def n_valid(self) -> int:
        return int(self.mask.sum())

    @property
    def area_m2(self) -> float:
        """Area of the sampled aperture [m^2] (pixel count x pixel area)."""
        return self.n_valid * self.pixel_m ** 2

    @property
    def amplitude(self) -> np.ndarray:
        """Pupil amplitude as float64 (1 inside, 0 outside)."""
        return self.mask.astype(np.float64)


def make_pupil(diameter_m: float, obstruction_m: float, n_px: int) -> Pupil:
    """Annular pupil of outer diameter ``diameter_m`` sampled on ``n_px`` pixels across.

    A pixel is inside when its centre lies at radius r with
    ``obstruction_m / 2 <= r <= diameter_m / 2``.  The grid spans exactly the diameter,
    so ``pixel_m = diameter_m / n_px``.  The sampled area converges to
    ``pi / 4 (D^2 - D_obs^2)`` as the sampling grows.
    """
    pixel_m = diameter_m / n_px
    x, y = pixel_coordinates(n_px, pixel_m)
    r = np.hypot(x, y)
    mask = (r <= diameter_m / 2) & (r >= obstruction_m / 2)
    return Pupil(mask=mask, diameter_m=diameter_m, obstruction_m=obstruction_m,
                 pixel_m=pixel_m)



def sampling_operator(fine: Pupil, coarse: Pupil):
    """Sparse (coarse.n_valid, fine.n_valid) 0/1 matrix sampling an OPD on a coarser grid.

    ``coarse`` samples the same aperture on ``fine.n / b`` pixels (integer ``b``); each lit
    coarse pixel takes the fine pixel at offset ``(b // 2, b // 2)`` of its ``b x b`` block
    (the lit pixel of the block nearest to it if that one is dark; 0 if none is lit).  Used
    by the fast path to feed the pyramid a decimated residual (docs/FASTPATH.md).  Point
    sampling, not the block mean: the mean removes the high-frequency residual that the
    pyramid aliases into its low-order signal (measured: raw contrast inside the stage-2
    control radius 20-30 % below the physical path's with the mean, within 9-19 % sampled).
    """
    import scipy.sparse as sp

    n, nc = fine.n, coarse.n
    if n % nc:
        raise ValueError(f"coarse pupil ({nc} px) must divide the fine one ({n} px)")
    b = n // nc
    fine_index = -np.ones(fine.mask.shape, dtype=np.int64)
    fine_index[fine.mask] = np.arange(fine.n_valid)
    jj, ii = np.mgrid[0:b, 0:b]
    dist = (jj - b // 2) ** 2 + (ii - b // 2) ** 2          # preference order in a block
    rows, cols = [], []
    for row, (yc, xc) in enumerate(zip(*np.nonzero(coarse.mask))):
        block = fine_index[yc * b:(yc + 1) * b, xc * b:(xc + 1) * b]
        lit = block >= 0
        if lit.any():
            rows.append(row)
            cols.append(block[lit][np.argmin(dist[lit])])
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)),
                         shape=(coarse.n_valid, fine.n_valid))
