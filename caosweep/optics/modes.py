"""Karhunen-Loeve (KL) modal basis of a DM for von Karman turbulence.

Method: the double diagonalisation of Gendron (1995, "Optimisation de la commande modale en
optique adaptative", PhD thesis; also Gendron & Lena 1994).  With ``F`` the DM influence
matrix on the pupil pixels (``N`` pixels), piston removed column by column:

1. geometric covariance ``G = F^T F / N``; ``G = U S U^T``; directions with ``S`` below
   ``rcond * max(S)`` (piston, actuators the pupil barely sees) are dropped, and
   ``B0 = U S^{-1/2}`` spans orthonormal, piston-free mirror shapes;
2. turbulence covariance of those shapes' coefficients ``C = B0^T F^T C_phi F B0 / N^2``,
   with ``C_phi`` the von Karman phase covariance between pupil points; ``C = V L V^T``;
3. modes ``B = B0 V`` ordered by decreasing ``L``: commands of modes that are orthonormal
   over the pupil (mean of m_i m_j = delta_ij) and statistically independent for von Karman
   turbulence, with variances ``L`` [rad^2 at 550 nm for the r0 used].

``F^T C_phi F`` is evaluated exactly on the full pupil grid by FFT convolution with the
stationary covariance kernel (the 36k x 36k matrix ``C_phi`` itself is never formed); an
earlier decimated-grid evaluation (every third pixel) underestimated the variance of the
edge-dominated modes, so that truncating to 800 modes dropped up to 6% of the amplitude of
large low-order shapes at the pupil edge (kept as ``decimate > 1`` for comparison).  The
modes do not depend on r0 (it only scales ``C``); they depend weakly on L0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft as sp_fft

from caosweep.optics.atmosphere import phase_covariance_von_karman
from caosweep.optics.dm import DeformableMirror
from caosweep.optics.pupil import Pupil, pixel_coordinates


@dataclass(frozen=True)
class ModalBasis:
    """KL modes of a DM.

    Attributes
    ----------
    commands : (n_act_valid, n_modes) DM commands of each mode, for 1 m RMS of OPD over the
        pupil (piston removed).
    variances_rad2 : (n_modes,) predicted von Karman variance of each modal coefficient
        [rad^2 at 550 nm] for ``r0_m`` and ``L0_m``.
    r0_m, L0_m : turbulence used for the ordering and the variances.
    """

    commands: np.ndarray
    variances_rad2: np.ndarray
    r0_m: float
    L0_m: float

    @property
    def n_modes(self) -> int:
        return self.commands.shape[1]


def piston_free(matrix: np.ndarray) -> np.ndarray:
    """Remove the pupil mean (piston) from each column."""
    return matrix - matrix.mean(axis=0, keepdims=True)


def kl_basis(pupil: Pupil, dm: DeformableMirror, n_modes: int, r0_m: float, L0_m: float,
             decimate: int = 1, rcond: float = 1e-3,
             subspace: np.ndarray | None = None, at_most: bool = False) -> ModalBasis:
    """KL modes of ``dm`` on ``pupil`` (Gendron 1995 double diagonalisation; see module doc).

    Parameters
    ----------
    n_modes : number of modes kept (the most energetic first; piston excluded).
    r0_m, L0_m : von Karman turbulence at 550 nm used to order the modes.
    decimate : 1 (default) evaluates the turbulence covariance of the influence functions
        exactly on the full pupil grid by FFT convolution (:func:`influence_covariance_fft`);
        k > 1 uses every k-th pupil pixel only (faster, less accurate at the pupil edges).
    rcond : relative threshold on the geometric covariance eigenvalues.
    subspace : optional (n_act, k) orthonormal columns: the modes are built inside this
        subspace of actuator commands (e.g. the directions the WFS sees, from
        :func:`sensed_subspace`), so that no mode contains an invisible component.
    at_most : False (default): fewer than ``n_modes`` independent directions is an error.
        True: ``n_modes`` is an upper bound, and the basis has
        ``min(n_modes, numerical rank)`` modes.  The numerical rank (directions above
        ``rcond``) can be lower than the dimension of ``subspace``: a WFS in Fried geometry
        sees high-spatial-frequency patterns (slopes weight them by their frequency) whose
        surface is small on a DM with broad influence functions (coupling >= 0.3).
    """
    F = dm.influence.toarray()                       # (N, n_act)
    if subspace is not None:
        F = F @ subspace
    Fp = piston_free(F)
    N = F.shape[0]
    G = Fp.T @ Fp / N
    s, U = np.linalg.eigh(G)
    keep = s > rcond * s.max()
    B0 = U[:, keep] / np.sqrt(s[keep])
    if at_most:
        n_modes = min(n_modes, B0.shape[1])
    if n_modes > B0.shape[1]:
        raise ValueError(f"n_modes: at most {B0.shape[1]} independent modes on this DM "
                         f"({dm.n_act}x{dm.n_act}), got {n_modes}")

    if decimate <= 1:
        C_f = influence_covariance_fft(pupil, Fp, r0_m, L0_m)
    else:
        C_f = influence_covariance_decimated(pupil, F, r0_m, L0_m, decimate)
    C = B0.T @ C_f @ B0
    lam, V = np.linalg.eigh(C)
    order = np.argsort(lam)[::-1][:n_modes]
    B = B0 @ V[:, order]
    # normalise each mode to exactly unit RMS over the full pupil (piston removed)
    rms = np.sqrt(np.mean((Fp @ B) ** 2, axis=0))
    B = B / rms
    lam = lam[order] / rms ** 2
    if subspace is not None:
        B = subspace @ B
    return ModalBasis(commands=B, variances_rad2=lam, r0_m=r0_m, L0_m=L0_m)


def influence_covariance_fft(pupil: Pupil, Fp: np.ndarray, r0_m: float, L0_m: float
                             ) -> np.ndarray:
    """``Fp^T C_phi Fp / N^2`` on the full pupil grid: the von Karman covariance of the
    projections of the turbulence on the (piston-free) columns of ``Fp`` (N pupil pixels).

    ``C_phi`` is stationary, so ``C_phi Fp`` is a linear convolution of each column (as an
    image) with the covariance kernel ``B(|r|)`` (``phase_covariance_von_karman``) sampled on
    the (2n - 1)^2 grid of pixel separations; it is computed by zero-padded FFTs.
    """
    n = pupil.n
    m = sp_fft.next_fast_len(2 * n - 1)
    lag = (np.arange(m) - (m // 2)) * pupil.pixel_m
    kernel = phase_covariance_von_karman(np.hypot(lag[:, None], lag[None, :]), r0_m, L0_m)
    kernel = np.fft.ifftshift(kernel)                 # zero lag at index (0, 0)
    kf = sp_fft.rfft2(kernel)
    N = Fp.shape[0]
    out = np.empty((Fp.shape[1], Fp.shape[1]))
    img = np.zeros((m, m))
    conv = np.empty_like(Fp)
    for j in range(Fp.shape[1]):
        img[:] = 0.0
        img[:n, :n][pupil.mask] = Fp[:, j]
        c = sp_fft.irfft2(sp_fft.rfft2(img) * kf, s=(m, m))
        conv[:, j] = c[:n, :n][pupil.mask]
    out = Fp.T @ conv / N ** 2
    return 0.5 * (out + out.T)


def influence_covariance_decimated(pupil: Pupil, F: np.ndarray, r0_m: float, L0_m: float,
                                   decimate: int) -> np.ndarray:
    """As :func:`influence_covariance_fft`, with the covariance matrix evaluated between
    every ``decimate``-th pupil pixel only (direct evaluation; memory ~ (N/decimate^2)^2)."""
    x, y = pixel_coordinates(pupil.n, pupil.pixel_m)
    sel = np.zeros(pupil.mask.shape, bool)
    off = decimate // 2
    sel[off::decimate, off::decimate] = True
    sub = sel[pupil.mask]
    xs, ys = x[pupil.mask][sub], y[pupil.mask][sub]
    Fs = piston_free(F[sub])
    r = np.hypot(xs[:, None] - xs[None, :], ys[:, None] - ys[None, :])
    C_phi = phase_covariance_von_karman(r, r0_m, L0_m)
    return Fs.T @ (C_phi @ Fs) / Fs.shape[0] ** 2


def mode_maps(dm: DeformableMirror, basis: ModalBasis) -> np.ndarray:
    """(N_pupil_px, n_modes) OPD of each mode over the pupil pixels (piston included as
    the DM makes it; unit RMS after piston removal)."""
    return dm.influence @ basis.commands


def sensed_subspace(zonal_interaction: np.ndarray, rcond: float) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal actuator-space directions a WFS sees: right singular vectors of the
    zonal interaction matrix with singular value >= ``rcond`` x the largest.

    The excluded directions are the ones a Shack-Hartmann in Fried geometry cannot see
    (waffle, and actuators at the edge of the illuminated subapertures; e.g. Hardy 1998,
    Sec. 8.3); a modal reconstructor that contains them amplifies aliasing and noise.
    Returns (subspace (n_act, k), singular values normalised to the largest).
    """
    _, s, vt = np.linalg.svd(zonal_interaction, full_matrices=False)
    s = s / s[0]
    return vt[s >= rcond].T.copy(), s
