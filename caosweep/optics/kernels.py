"""Small numba building blocks shared by the optics kernels, each with a numpy reference in
the tests (tests/test_kernels.py).

- :func:`sincos`: sine and cosine of one float64 in a form LLVM vectorises (the libm calls
  that ``np.sin`` / ``np.cos`` become inside numba are scalar and cost ~9 ns each, a quarter
  of the Shack-Hartmann spot kernel).  Cody-Waite reduction modulo pi/2 with the three-part
  pi/2 of fdlibm (``e_rem_pio2.c``: each part has 33 significant bits, so ``n * part`` is exact
  for ``|n| < 2^20``) and fdlibm's minimax polynomials ``__kernel_sin`` / ``__kernel_cos`` on
  [-pi/4, pi/4] (Sun Microsystems' fdlibm 5.3, also in glibc and musl): errors below 1 ulp
  of 1 (measured max |error| 1.1e-16 against libm).  Valid for ``|x| <= SINCOS_MAX_ARG``;
  callers switch to ``np.sin`` / ``np.cos`` beyond (never reached by physical phases:
  1e5 rad is 12 mm of OPD at 790 nm).
- :func:`sincos_numba`: the array form (the test hook of :func:`sincos`).
- :func:`pupil_std`, :func:`add_std`, :func:`add_std_accumulate`: the loop's per-step
  residuals and WFE statistics in one pass each, without temporaries (numpy's ``std``
  allocates two 36k-pixel arrays).
- :class:`MatVec32`: the reconstructor and modal-command mat-vecs with the matrix in
  float32 (half the memory traffic) and float64 arithmetic.
- :func:`prefetch`: a software prefetch of one cache line (LLVM's ``llvm.prefetch``), for
  kernels whose reads jump to new rows faster than the hardware prefetcher follows.  It
  has no effect on any value.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

#: Largest |x| [rad] :func:`sincos` handles (|n| = |x| / (pi/2) stays far below 2^20).
SINCOS_MAX_ARG = 1.0e5

_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e+00      # first 33 bits of pi/2
_PIO2_2 = 6.07710050630396597660e-11      # next 33 bits
_PIO2_3 = 2.02226624871116645580e-21      # next 33 bits
_S1 = -1.66666666666666324348e-01
_S2 = 8.33333333332248946124e-03
_S3 = -1.98412698298579493134e-04
_S4 = 2.75573137070700676789e-06
_S5 = -2.50507602534068634195e-08
_S6 = 1.58969099521155010221e-10
_C1 = 4.16666666666666019037e-02
_C2 = -1.38888888888741095749e-03
_C3 = 2.48015872894767294178e-05
_C4 = -2.75573143513906633035e-07
_C5 = 2.08757232129817482790e-09
_C6 = -1.13596475577881948265e-11


@intrinsic
def prefetch(typingctx, array, index):
    """``prefetch(array, i)`` inside a numba function: ask the CPU to bring the cache line
    holding ``array[i]`` (1-D, C-contiguous; ``i`` an integer, not bounds-checked: a
    prefetch never faults) into all cache levels, for reading.  Semantically a no-op."""
    sig = types.void(array, index)

    def codegen(context, builder, signature, args):
        aryty, idxty = signature.args
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]],
                                       wraparound=False)
        i8p = builder.bitcast(ptr, ir.IntType(8).as_pointer())
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [i8p.type, i32, i32, i32]),
            "llvm.prefetch.p0")
        builder.call(fn, [i8p, i32(0), i32(3), i32(1)])     # read, keep in all levels, data
        return context.get_dummy_value()

    return sig, codegen


@njit(inline="always")
def sincos(x):
    """``(sin x, cos x)`` for ``|x| <= SINCOS_MAX_ARG`` (module docstring), branch-free
    so that a loop calling it vectorises.  NaN gives NaN."""
    fn = np.floor(x * _TWO_OVER_PI + 0.5)
    r = ((x - fn * _PIO2_1) - fn * _PIO2_2) - fn * _PIO2_3
    quadrant = np.int64(fn) & 3
    z = r * r
    s = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (((1.0 - w) - hz)
             + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6))))))
    sin_x = c if quadrant & 1 else s
    cos_x = s if quadrant & 1 else c
    if quadrant & 2:
        sin_x = -sin_x
    if (quadrant + 1) & 2:
        cos_x = -cos_x
    return sin_x, cos_x


@njit(cache=True)
def sincos_numba(x, sin_out, cos_out):
    """``sin_out[i], cos_out[i] = sin(x[i]), cos(x[i])`` (1-D float64 arrays) with
    :func:`sincos`, falling back to libm where ``|x[i]| > SINCOS_MAX_ARG``."""
    for i in range(x.size):
        xi = x[i]
        if abs(xi) <= SINCOS_MAX_ARG:
            sin_out[i], cos_out[i] = sincos(xi)
        else:
            sin_out[i] = np.sin(xi)
            cos_out[i] = np.cos(xi)


@njit(inline="always", fastmath={"reassoc", "contract"})
def _rms_about(x, m):
    """``sqrt(mean((x - m)**2))``: the second pass of the two-pass standard deviation."""
    n = x.size
    q = 0.0
    for i in range(n):
        d = x[i] - m
        q += d * d
    return np.sqrt(q / n)


@njit(cache=True, fastmath={"reassoc", "contract"})
def pupil_std(x):
    """``x.std()`` (population standard deviation, two-pass like numpy: the mean, then
    the mean squared deviation) of a 1-D float64 array, in one call without temporaries.
    ``reassoc`` lets the sums vectorise (rounding differs from numpy's pairwise sums by
    ~1e-15 relative); NaN and inf propagate as in numpy."""
    n = x.size
    s = 0.0
    for i in range(n):
        s += x[i]
    return _rms_about(x, s / n)


@njit(cache=True, fastmath={"reassoc", "contract"})
def add_std(a, b, out):
    """``out = a + b`` (in place) and return ``out.std()`` as :func:`pupil_std`: the
    loop's ``r = phi + dm; wfe = r.std()`` in one call.  1-D float64 arrays of one
    length; ``out`` must not alias ``a`` or ``b``."""
    n = a.size
    s = 0.0
    for i in range(n):
        v = a[i] + b[i]
        out[i] = v
        s += v
    return _rms_about(out, s / n)


@njit(cache=True, fastmath={"reassoc", "contract"})
def add_std_accumulate(a, b, out, acc):
    """:func:`add_std` that also adds ``out`` to ``acc`` (in place): the loop's stage-1
    ``r1 = phi + dm1; acc1 += r1; wfe_1 = r1.std()``.  ``out`` must not alias ``a``, ``b``
    or ``acc``."""
    n = a.size
    s = 0.0
    for i in range(n):
        v = a[i] + b[i]
        out[i] = v
        acc[i] += v
        s += v
    return _rms_about(out, s / n)


@njit(cache=True, fastmath={"reassoc", "contract"})
def matvec_f32_numba(a32, x, out):
    """``out = a32 @ x`` for a C-contiguous float32 matrix and a float64 vector, products
    and sums in float64 (only the matrix entries are rounded to float32: relative error
    ~4e-8 of the result's scale, against ~2e-7 for BLAS sgemv).  The mat-vecs of the loop
    are memory-bound: half the bytes, half the time."""
    n, m = a32.shape
    for i in range(n):
        s = 0.0
        for k in range(m):
            s += a32[i, k] * x[k]
        out[i] = s


class MatVec32:
    """A dense matrix kept in float32 for the loop's memory-bound mat-vecs:
    ``MatVec32(a)(x)`` is ``a @ x`` with ``a`` rounded to float32 once (at construction)
    and float64 arithmetic (:func:`matvec_f32_numba`).  Holds no scratch buffer: safe to
    share between threads."""

    def __init__(self, matrix: np.ndarray):
        a = np.asarray(matrix)
        if a.ndim != 2:
            raise ValueError(f"matrix: must be 2-D, got shape {a.shape}")
        self.matrix32 = np.ascontiguousarray(a, dtype=np.float32)
        self.matrix32.setflags(write=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.matrix32.shape

    def __call__(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        v = np.ascontiguousarray(x, dtype=np.float64)
        if v.shape != (self.matrix32.shape[1],):
            raise ValueError(f"x: must have shape ({self.matrix32.shape[1]},), got {v.shape}")
        if out is None:
            out = np.empty(self.matrix32.shape[0])
        matvec_f32_numba(self.matrix32, v, out)
        return out
