"""Wavefront-sensor aliasing in the spatial-frequency domain (analytic tier).

A WFS that integrates over square subapertures of side d and samples at d sees the phase
at ``g = f + (m, n) / d`` as if it were at f.  With the in-band response
``G(f) = (Gx, Gy)`` of the sensor (including the subaperture/pixel integration
``sinc(d fx) sinc(d fy)``, ``np.sinc`` convention) and a least-squares reconstruction
``phi_rec(f) = G*(f) . s(f) / |G(f)|^2``, the component at ``g`` comes back at ``f`` with
the weight

    a_mn(f) = |G*(f) . G(g_mn)|^2 / |G(f)|^4

so that the aliased PSD is ``sum_{(m,n) != 0} a_mn(f) W(g_mn)`` (Rigaut, Veran & Lai 1998,
Proc. SPIE 3353, 1038, Eq. 17 for the Shack-Hartmann; Jolissaint 2010, JEOS 5, 10055).

* Shack-Hartmann: ``G(f) = 2 pi i f sinc(d fx) sinc(d fy)`` (mean gradient over the
  lenslet), so ``a_mn = ((f . g) / |f|^2)^2 (sinc(d gx) sinc(d gy) / (sinc(d fx)
  sinc(d fy)))^2``, Rigaut's formula.
* Unmodulated pyramid: ``G(f) = -i (sign fx, sign fy) sinc(d fx) sinc(d fy)`` (the
  knife-edge / Hilbert filter of each pair of faces, flat in |f|; Verinaud 2004, Opt.
  Commun. 233, 27), binned over detector pixels of side d.

The physical Shack-Hartmann (3 lambda/d field at Nyquist, pixels, the expected-flux
centroid) is not a mean-gradient sensor beyond about 0.7 / d: its measured lenslet
response (:func:`caosweep.analytic.setup.sh_lenslet_response`) does not vanish at
g = 1/d and changes sign near 1.3/d instead.  The model uses the measured response
(:func:`alias_weights_measured`); :func:`alias_weights` with "shack-hartmann" is the
geometric model of Rigaut et al.

Each aliased component keeps its own temporal frequency ``g . v`` (caller's business).
"""

from __future__ import annotations

import numpy as np

#: A measured response below this fraction of the largest one (in |K|^2) is treated as
#: zero (the f = 0 cell, where the probe's slopes are only rounding).
RESPONSE_FLOOR = 1e-8


def alias_shifts(order: int) -> np.ndarray:
    """The (m, n) != (0, 0) with ``|m|, |n| <= order``, shape (k, 2)."""
    r = np.arange(-order, order + 1)
    mm, nn = np.meshgrid(r, r, indexing="ij")
    keep = (mm != 0) | (nn != 0)
    return np.stack([mm[keep], nn[keep]], axis=1).astype(float)


def _response(wfs: str, fx, fy, d_m):
    box = np.sinc(d_m * fx) * np.sinc(d_m * fy)
    if wfs == "shack-hartmann":
        return fx * box, fy * box                    # 2 pi i dropped: cancels in a_mn
    return np.sign(fx) * box, np.sign(fy) * box


def alias_weights(wfs: str, fx, fy, d_m: float, order: int = 3
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weights ``a_mn(f)`` of the aliases of ``f`` = (fx, fy) [cycles/m] for a WFS of
    subaperture side ``d_m`` (module docstring).

    Returns
    -------
    (gx, gy, a) each of shape (k, len(f)): the alias frequencies g_mn [cycles/m] and their
    weights (0 where the in-band response vanishes).
    """
    fx = np.asarray(fx, dtype=float).ravel()
    fy = np.asarray(fy, dtype=float).ravel()
    s = alias_shifts(order)
    gx = fx[None, :] + s[:, :1] / d_m
    gy = fy[None, :] + s[:, 1:] / d_m
    rx, ry = _response(wfs, fx, fy, d_m)
    qx, qy = _response(wfs, gx, gy, d_m)
    den = (rx ** 2 + ry ** 2) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(den[None, :] > 0, (rx * qx + ry * qy) ** 2 / den[None, :], 0.0)
    return gx, gy, a


def alias_weights_measured(response, fx, fy, d_m: float, order: int = 3
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """As :func:`alias_weights` with a measured sensor response: ``response(fx, fy)``
    returns the complex ``(Kx, Ky)`` of a lenslet to ``exp(2 pi i f.(x - x_j))``;
    ``a_mn = |K(f)* . K(g_mn)|^2 / |K(f)|^4`` (the lattice phase ``exp(2 pi i (m, n).x_j
    / d)`` is common to both axes and drops out)."""
    fx = np.asarray(fx, dtype=float).ravel()
    fy = np.asarray(fy, dtype=float).ravel()
    s = alias_shifts(order)
    gx = fx[None, :] + s[:, :1] / d_m
    gy = fy[None, :] + s[:, 1:] / d_m
    kx, ky = response(fx, fy)
    qx, qy = response(gx, gy)
    k2 = np.abs(kx) ** 2 + np.abs(ky) ** 2
    ok = k2 > RESPONSE_FLOOR * max(float(k2.max(initial=0.0)), 1e-300)
    den = np.where(ok, k2, 1.0) ** 2
    num = np.abs(np.conj(kx)[None] * qx + np.conj(ky)[None] * qy) ** 2
    return gx, gy, np.where(ok[None, :], num / den[None, :], 0.0)


def sh_aliasing_psd(fx, fy, d_m: float, psd, order: int = 3) -> np.ndarray:
    """Aliased PSD of a Shack-Hartmann for a static input ``psd(|g|)`` (Rigaut et al.
    1998): ``sum a_mn(f) W(g_mn)``, same units as ``psd``."""
    gx, gy, a = alias_weights("shack-hartmann", fx, fy, d_m, order)
    return np.sum(a * psd(np.hypot(gx, gy)), axis=0)
