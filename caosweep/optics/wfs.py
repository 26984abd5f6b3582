"""The interface every wavefront sensor implements (the Shack-Hartmann,
:mod:`caosweep.optics.shack_hartmann`, and the pyramid, :mod:`caosweep.optics.pyramid`).

Representation: an OPD crosses this interface as a **pupil-pixel vector**, the values [m]
at the pixels of the sensor's ``pupil_mask`` in row-major order, the representation of the
atmosphere (``FrozenFlowAtmosphere.opd_pupil_m``), the DMs (``DeformableMirror.surface_m``)
and the loop.  A sensor whose optics need the full pupil grid (both do: the lenslet
windows, the pyramid's matrix products) places the vector on its own grid
(:func:`place_on_grid`, zeros outside the pupil), so no caller builds maps.  The
noise-free optical models (``ShackHartmann.spots``, ``Pyramid.images``) and
``frame`` stay on the grid map, the sensor's own representation.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class WavefrontSensor(Protocol):
    """A WFS as the loop, the calibration and the optical-gain estimate use it.

    Attributes
    ----------
    n_subap : subapertures across the pupil.
    valid : (n_subap, n_subap) bool, subapertures used.
    illumination : (n_subap, n_subap) illuminated fraction of each subaperture.
    wavelength_m : WFS wavelength [m].
    pupil_mask : (n, n) bool, the pupil pixels an OPD vector lists (row-major).
    n_valid : valid subapertures; ``n_meas`` : length of the signal (2 n_valid).
    """

    n_subap: int
    valid: np.ndarray
    illumination: np.ndarray
    wavelength_m: float
    pupil_mask: np.ndarray

    @property
    def n_valid(self) -> int: ...

    @property
    def n_meas(self) -> int: ...

    def measure(self, opd_m: np.ndarray, photons_per_subap: float,
                rng: np.random.Generator | None = None, ron_e: float = 0.0,
                gaussian_above_e: float = 0.0) -> np.ndarray:
        """Signal (n_meas,) of the OPD ``opd_m`` over the pupil pixels [m]: one detector
        frame with ``photons_per_subap`` photo-electrons per full subaperture, Poisson and
        read-out noise (``ron_e`` [e- RMS]; noiseless when ``rng`` is None; Gaussian
        photon noise above ``gaussian_above_e`` e-, 0: none), reference subtracted."""
        ...


def place_on_grid(opd_m: np.ndarray, mask: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Write the pupil-pixel vector ``opd_m`` into the pupil pixels of ``grid`` (same
    shape as ``mask``; the pixels outside the pupil are left as they are, zero for a
    sensor's scratch grid) and return ``grid``.  Raises ValueError unless ``opd_m`` is
    1-D (numpy's own error if its length is not the number of pupil pixels)."""
    opd = np.asarray(opd_m, dtype=np.float64)
    if opd.ndim != 1:
        raise ValueError(f"opd_m must be the OPD over the pupil pixels (a 1-D vector), got "
                         f"shape {opd.shape}")
    grid[mask] = opd
    return grid
