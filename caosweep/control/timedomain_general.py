"""Time-domain check of the cascade with any stage-2 controller (Controller protocol).

The same fine-grid scalar model as :func:`caosweep.control.timedomain.simulate_cascade`
(each WFS averages its input over its frame, stage 1 sees phi + u1, stage 2 phi + u1 + u2,
commands applied from frame k + d on and held), with stage 1 a
:class:`~caosweep.control.integrator.DelayedIntegrator` and stage 2 any object with
``step(measurement) -> next command`` and ``applied`` (one mode).  A Python loop over
stage-2 frames: meant for tests and short checks (a test checks that it equals the numba
kernel for the integrator).
"""

from __future__ import annotations

import numpy as np

from caosweep.control.integrator import DelayedIntegrator
from caosweep.control.loops import CascadeParams
from caosweep.control.timedomain import CascadeTimeSeries, _check_inputs


def simulate_cascade_controller(phi, samples_per_frame2: int, params: CascadeParams,
                                controller2, noise1=None, noise2=None) -> CascadeTimeSeries:
    """Run the two-stage loop on the fine-grid input ``phi`` with ``controller2`` at F2
    (``params.gain2`` unused); arguments and result as ``simulate_cascade``."""
    phi, s, w1, w2 = _check_inputs(phi, samples_per_frame2, params, noise1, noise2)
    n = params.ratio
    ctl1 = DelayedIntegrator(1, params.gain1, params.delay_frames)
    cells = phi.reshape(-1, s)
    res1 = np.empty_like(cells)
    res2 = np.empty_like(cells)
    acc1 = 0.0
    for j in range(cells.shape[0]):
        r1 = cells[j] + ctl1.applied[0]
        r2 = r1 + controller2.applied[0]
        res1[j], res2[j] = r1, r2
        acc1 += r1.sum()
        controller2.step(np.array([r2.mean() + w2[j]]))
        if j % n == n - 1:
            ctl1.step(np.array([acc1 / (s * n) + w1[j // n]]))
            acc1 = 0.0
    return CascadeTimeSeries(dt_s=params.t2_s / s, params=params, samples_per_frame2=s,
                             phi=phi, residual1=res1.ravel(), residual2=res2.ravel())
