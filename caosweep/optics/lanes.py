"""A vectorisable random-number generator and the vectorisable ``exp`` / ``log`` the detector
noise draws need (docs/PERFORMANCE.md, issue 21; tests in tests/test_kernels.py).

numpy's generators produce one value per call of a scalar C routine (PCG64 then a
conversion: ~5 ns per uniform, ~16 ns per ziggurat normal on this project's AVX2
machine), and the libm ``exp`` / ``log`` that numba calls are scalar too.  Here:

- :func:`fill_unit_doubles`: ``L`` independent xoshiro256+ generators (Blackman & Vigna
  2021, "Scrambled linear pseudorandom number generators", ACM TOMS 47, 36; the authors'
  generator for floating-point numbers: its upper 53 bits pass BigCrush) advanced side by
  side, the lanes the inner loop, so LLVM runs them in SIMD registers (shifts, xors, adds
  only).  Each output's top 52 bits become the mantissa of a double in ``[1, 2)``
  (exponent bits set directly: AVX2 has no 64-bit integer -> double conversion):
  ``d - 1`` is a uniform in ``[0, 1)`` and ``2 - d`` one in ``(0, 1]``, both on the grid
  of ``2**-52``.
- :func:`lane_state`: the lanes' state (4 words per lane) drawn from a numpy Generator's
  bit generator (``random_raw``), so a job's seed still fixes every draw and each call
  starts from fresh random states (xoshiro256+ has period ``2**256 - 1``; the lanes of a
  call draw a few thousand values each from random points of it).
- :func:`exp_fast`, :func:`log_fast`: branch-free float64 ``exp`` (Cody-Waite reduction by
  ``ln 2``, degree-13 Taylor polynomial on ``|r| <= ln2 / 2`` by Estrin's scheme, the
  power of two built in the exponent bits; for ``-700 <= x <= 700``; within 2 ulp of
  numpy's) and ``log`` (fdlibm 5.3's ``e_log.c``
  reduction and minimax polynomial, for positive normal numbers), both within a few ulp
  of libm (tested), inlined into vectorised loops.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from .kernels import _C1, _C2, _C3, _C4, _C5, _C6, _S1, _S2, _S3, _S4, _S5, _S6

#: Lanes advanced side by side (4 AVX2 registers of 4 x 64 bits each per state word).
N_LANES = 16
_EXP_ONE = np.uint64(0x3FF0000000000000)
_MANT = np.uint64(0x000FFFFFFFFFFFFF)
_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01      # fdlibm's ln 2 in two parts (e_log.c, e_exp.c)
_LN2_LO = 1.90821492927058770002e-10
_SQRT2 = 1.4142135623730951
_SHIFTER = 6755399441055744.0             # 1.5 * 2^52: x + it rounds x to an integer
_SHIFTER_BITS = np.uint64(0x4338000000000000)
_TWO52 = 4503599627370496.0
_TWO52_BITS = np.uint64(0x4330000000000000)
_PIO2 = 1.5707963267948966
_LG1 = 6.666666666666735130e-01           # fdlibm e_log.c minimax coefficients
_LG2 = 3.999999999940941908e-01
_LG3 = 2.857142874366239149e-01
_LG4 = 2.222219843214978396e-01
_LG5 = 1.818357216161805012e-01
_LG6 = 1.531383769920937332e-01
_LG7 = 1.479819860511658591e-01


@intrinsic
def _f64_as_u64(typingctx, x):
    """The bits of a float64 as a uint64 (a register move)."""
    sig = types.uint64(types.float64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return sig, codegen


@intrinsic
def _u64_as_f64(typingctx, x):
    """The float64 whose bits are a uint64 (a register move)."""
    sig = types.float64(types.uint64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@njit(inline="always", error_model="numpy")
def exp_fast(x):
    """``exp(x)`` for ``-700 <= x <= 700`` (module docstring), branch-free."""
    kf = x * _LOG2E + _SHIFTER              # round to nearest: k in the low mantissa bits
    k = kf - _SHIFTER
    r = (x - k * _LN2_HI) - k * _LN2_LO
    # degree-13 Taylor polynomial of e^r by Estrin's scheme (a short dependency chain:
    # the loops calling this are latency-bound with Horner's)
    r2 = r * r
    r4 = r2 * r2
    r8 = r4 * r4
    a01 = 1.0 + r
    a23 = 0.5 + r * (1.0 / 6.0)
    a45 = 1.0 / 24.0 + r * (1.0 / 120.0)
    a67 = 1.0 / 720.0 + r * (1.0 / 5040.0)
    a89 = 1.0 / 40320.0 + r * (1.0 / 362880.0)
    a1011 = 1.0 / 3628800.0 + r * (1.0 / 39916800.0)
    a1213 = 1.0 / 479001600.0 + r * (1.0 / 6227020800.0)
    b03 = a01 + r2 * a23
    b47 = a45 + r2 * a67
    b811 = a89 + r2 * a1011
    p = (b03 + r4 * b47) + r8 * (b811 + r4 * a1213)
    # 2^k from the integer k held in kf's bits (no float -> int64 conversion, which
    # AVX2 lacks and which would keep the loop scalar)
    scale = _u64_as_f64((_f64_as_u64(kf) - _SHIFTER_BITS + np.uint64(1023)) << np.uint64(52))
    return p * scale


@njit(inline="always", error_model="numpy")
def log_fast(x):
    """``log(x)`` for a positive normal float64 (fdlibm's ``e_log.c`` without its special
    cases: ``x = 2^e m``, ``m`` in ``[sqrt(2)/2, sqrt(2))``, ``log(m)`` by its minimax
    polynomial in ``s = (m - 1) / (m + 1)``), branch-free."""
    bits = _f64_as_u64(x)
    # the exponent field as a double without an int64 -> float conversion (not in AVX2)
    e = _u64_as_f64((bits >> np.uint64(52)) | _TWO52_BITS) - (_TWO52 + 1023.0)
    m = _u64_as_f64((bits & _MANT) | _EXP_ONE)          # in [1, 2)
    big = m > _SQRT2
    m = 0.5 * m if big else m
    e = e + 1.0 if big else e
    f = m - 1.0
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    t1 = w * (_LG2 + w * (_LG4 + w * _LG6))
    t2 = z * (_LG1 + w * (_LG3 + w * (_LG5 + w * _LG7)))
    r = t2 + t1
    hfsq = 0.5 * f * f
    return e * _LN2_HI - ((hfsq - (s * (hfsq + r) + e * _LN2_LO)) - f)


@njit(inline="always", error_model="numpy")
def sincos_turn(u):
    """``(sin 2 pi u, cos 2 pi u)`` for ``0 <= u < 1``: the quarter turn ``q`` nearest to
    ``4 u`` and fdlibm's kernels (as in :func:`caosweep.optics.kernels.sincos`) on
    ``r = (pi / 2) (4 u - q)``, ``|r| <= pi / 4`` (``4 u - q`` is exact), the quadrant's
    signs chosen by float comparisons (branch-free, vectorisable)."""
    t = 4.0 * u
    q = np.floor(t + 0.5)
    r = (t - q) * _PIO2
    z = r * r                                # fdlibm's __kernel_sin / __kernel_cos
    s = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (((1.0 - w) - hz)
             + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6))))))
    odd = (q == 1.0) | (q == 3.0)
    sin_x = c if odd else s
    cos_x = s if odd else c
    sin_x = -sin_x if (q == 2.0) | (q == 3.0) else sin_x
    cos_x = -cos_x if (q == 1.0) | (q == 2.0) else cos_x
    return sin_x, cos_x


@njit(cache=True, error_model="numpy")
def fill_unit_doubles(state, out):
    """Fill ``out`` (1-D float64) with doubles in ``[1, 2)`` from the xoshiro256+ lanes
    ``state`` ((4, L) uint64, advanced in place), value ``i`` from lane ``i % L``: the top
    52 bits of each output as the mantissa (module docstring).  Every lane advances
    ``ceil(out.size / L)`` times (the last block's extra values are dropped)."""
    n_lanes = state.shape[1]
    s0 = state[0]
    s1 = state[1]
    s2 = state[2]
    s3 = state[3]
    n = out.size
    blk = np.empty(n_lanes)
    for b in range(0, n, n_lanes):
        for j in range(n_lanes):
            a0, a1, a2, a3 = s0[j], s1[j], s2[j], s3[j]
            r = a0 + a3
            t = a1 << np.uint64(17)
            a2 ^= a0
            a3 ^= a1
            a1 ^= a2
            a0 ^= a3
            a2 ^= t
            a3 = (a3 << np.uint64(45)) | (a3 >> np.uint64(19))
            s0[j], s1[j], s2[j], s3[j] = a0, a1, a2, a3
            blk[j] = _u64_as_f64((r >> np.uint64(12)) | _EXP_ONE)
        m = min(n_lanes, n - b)
        for j in range(m):
            out[b + j] = blk[j]


def lane_state(rng: np.random.Generator, n_lanes: int = N_LANES) -> np.ndarray:
    """Fresh xoshiro256+ lane states ((4, n_lanes) uint64) drawn from ``rng``'s bit
    generator (``4 n_lanes`` raw 64-bit outputs: ``rng`` advances by exactly that).  A lane
    whose four words came out all zero (probability ``2**-256``) gets the word 1."""
    st = np.ascontiguousarray(
        rng.bit_generator.random_raw(4 * n_lanes).reshape(4, n_lanes), dtype=np.uint64)
    st[0, ~st.any(axis=0)] = 1
    return st


@njit(cache=True, error_model="numpy")
def exp_neg_clipped(lam, out):
    """``out[i] = exp(-min(lam[i], 700))`` by :func:`exp_fast` (a vectorised pass)."""
    for i in range(lam.size):
        out[i] = exp_fast(-min(lam[i], 700.0))


#: Pairs of a Box-Muller block: the pair ``(j, j + BM_BLOCK)`` of each block of
#: ``2 BM_BLOCK`` values (2304 bytes apart: not a multiple of 4096, see
#: :func:`add_box_muller`).
BM_BLOCK = 288


@njit(cache=True, error_model="numpy")
def add_box_muller(d, scale, out):
    """``out[i] += scale z[i]`` with standard normals ``z`` by the Box-Muller transform
    (Box & Muller 1958, Ann. Math. Stat. 29, 610) of the ``[1, 2)`` doubles ``d`` of
    :func:`fill_unit_doubles` (``d.size >= out.size + out.size % 2``): in each block of
    ``2 B`` values (``B`` = :data:`BM_BLOCK`) starting at ``o``, ``u1 = 2 - d[o + j]`` in
    ``(0, 1]`` and ``u2 = d[o + B + j] - 1`` give ``z[o + j], z[o + B + j] = sqrt(-2 ln u1)
    (cos 2 pi u2, sin 2 pi u2)``; the last, shorter block pairs its two halves the same
    way, an odd last value taking the cosine of ``u2 = d[out.size] - 1``.  Exactly normal
    except beyond ``sqrt(-2 ln 2^-52) = 8.5`` sigma (``u1 >= 2^-52``: probability 3e-17),
    where ``u1``'s grid truncates the law.

    Vectorised: the two store streams of a block are 2304 bytes apart (the first version,
    pairing the two halves of the whole array through a scratch array, ran at 7 or 21 ns
    per value depending on the arrays' addresses: a hypothesis, not isolated, is 4K
    aliasing between its load and store streams)."""
    n = out.size
    bb = BM_BLOCK
    nb = n // (2 * bb)
    for b in range(nb):
        o = 2 * bb * b
        lo_v = out[o:o + bb]
        hi_v = out[o + bb:o + 2 * bb]
        for j in range(bb):
            rad = scale * np.sqrt(-2.0 * log_fast(2.0 - d[o + j]))
            s, c = sincos_turn(d[o + bb + j] - 1.0)
            lo_v[j] += rad * c
            hi_v[j] += rad * s
    o = 2 * bb * nb
    r = n - o
    h = (r + 1) // 2
    for j in range(r // 2):
        rad = scale * np.sqrt(-2.0 * log_fast(2.0 - d[o + j]))
        s, c = sincos_turn(d[o + h + j] - 1.0)
        out[o + j] += rad * c
        out[o + h + j] += rad * s
    if r % 2:
        s, c = sincos_turn(d[n] - 1.0)
        out[o + r // 2] += scale * np.sqrt(-2.0 * log_fast(2.0 - d[o + r // 2])) * c
