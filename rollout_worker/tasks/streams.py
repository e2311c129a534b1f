"""numpy's `default_rng(seed)` streams without a Generator: the same numbers, bit for bit, drawn in compiled code.

A context is a pure function of `np.random.default_rng(seed)` (contexts.py), and building one
Generator per rollout and drawing from it in Python cost a worker more than the physics of a short
rollout. This module reproduces exactly what numpy does for the draws the tasks make:

    SeedSequence(entropy).generate_state(4, uint64)   numpy/random/bit_generator.pyx (hashmix, mix),
      and PCG64's seeding                             vectorised over the batch in numpy (seed_states)
    PCG64's step                                      numpy/random/src/pcg64: 128-bit LCG, XSL-RR output
    Generator.random()                                (next_uint64 >> 11) * 2**-53
    Generator.integers(lo, hi + 1), first draw        Lemire's bounded 32-bit method on next_uint32
    Generator.standard_normal()                       numpy's ziggurat (its tables, as numba ships them)

All but the normals' rare slow path is integer arithmetic and one exact int-to-double conversion, so
the numbers are numpy's by construction; tests/test_contexts_compiled.py compares every stream with
numpy's on thousands of seeds. The normals' slow path (0.7% of draws) compares against exp() and
log1p() from the C library, as numpy's C code does; where that comparison is closer than TIE, the
row is reported unsure and drawn again with numpy itself, so a last-bit difference between two libm
builds can never change a number.

State: a PCG64 stream is four uint64 (state high, state low, increment high, increment low), a
(B, 4) array between calls, local variables passed by value (a tuple) inside the compiled loops.
"""
from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import config, njit, types
from numba.extending import intrinsic
from numba.np.random._constants import fi_double, ki_double, wi_double, ziggurat_nor_inv_r, ziggurat_nor_r

# Relative closeness below which a float comparison counts as a tie (two libm results may differ in
# their last bit, about 1e-16 relative): the caller then draws the row with numpy.
TIE = 1e-12

_M32 = np.uint64(0xFFFFFFFF)
_U1, _U11, _U16, _U32, _U58, _U63, _U64 = (np.uint64(v) for v in (1, 11, 16, 32, 58, 63, 64))
_U8, _UFF = np.uint64(8), np.uint64(0xFF)
_MANT = np.uint64(0x000FFFFFFFFFFFFF)
_ZERO = np.uint64(0)
_TWO_M53 = 1.0 / 9007199254740992.0
# SeedSequence's hash constants (numpy/random/bit_generator.pyx).
_INIT_A, _MULT_A = np.uint64(0x43B0D7E5), np.uint64(0x931E8875)
_INIT_B, _MULT_B = np.uint64(0x8B51F9DD), np.uint64(0x58F38DED)
_MIX_L, _MIX_R = np.uint64(0xCA01F9DD), np.uint64(0x4973F715)
# PCG64's 128-bit multiplier (PCG_DEFAULT_MULTIPLIER_HIGH, _LOW).
_MUL_HI, _MUL_LO = np.uint64(2549297995355413924), np.uint64(4865540595714422341)

_KI = ki_double.astype(np.uint64)
_WI = wi_double.astype(np.float64)
_FI = fi_double.astype(np.float64)
_NOR_R, _NOR_INV_R = float(ziggurat_nor_r), float(ziggurat_nor_inv_r)


def _mul_wide_py(a, b):
    """_mul_wide interpreted (NUMBA_DISABLE_JIT=1): the same halves from Python's integers."""
    p = int(a) * int(b)
    return np.uint64(p & 0xFFFFFFFFFFFFFFFF), np.uint64(p >> 64)


@intrinsic
def _mul_wide(typingctx, a, b):
    """(low, high) 64-bit halves of the 128-bit product of two uint64: one native multiply."""
    sig = types.UniTuple(types.uint64, 2)(types.uint64, types.uint64)

    def codegen(context, builder, signature, args):  # pragma: no cover - compiled
        i64, i128 = ir.IntType(64), ir.IntType(128)
        p = builder.mul(builder.zext(args[0], i128), builder.zext(args[1], i128))
        lo, hi = builder.trunc(p, i64), builder.trunc(builder.lshr(p, ir.Constant(i128, 64)), i64)
        return context.make_tuple(builder, signature.return_type, (lo, hi))

    return sig, codegen


if config.DISABLE_JIT:  # an intrinsic only exists compiled
    _mul_wide = _mul_wide_py  # noqa: F811


@njit(cache=True, inline="always")
def _step(sh, sl, ih, il):  # pragma: no cover - compiled
    """PCG64's LCG step: state = state * multiplier + increment (mod 2**128)."""
    lo, hi = _mul_wide(sl, _MUL_LO)
    hi = hi + sh * _MUL_LO + sl * _MUL_HI
    lo2 = lo + il
    hi = hi + ih + (_U1 if lo2 < lo else _ZERO)
    return hi, lo2


def _next_uint64(st):  # pragma: no cover - compiled
    """(value, new state) for state st = (sh, sl, ih, il): step, then the XSL-RR output of the new state."""
    sh, sl, ih, il = st
    sh, sl = _step(sh, sl, ih, il)
    x = sh ^ sl
    rot = sh >> _U58
    return (x >> rot) | (x << ((_U64 - rot) & _U63)), (sh, sl, ih, il)


# Two builds of each draw: called (the samplers, which draw a few hundred numbers a row and compile
# faster that way) and inlined into the normals' loop (1.35 M draws a quadrotor batch: twice as fast).
next_uint64 = njit(cache=True)(_next_uint64)
_next_uint64_inline = njit(cache=True, inline="always")(_next_uint64)


@njit(cache=True)
def next_double(st):  # pragma: no cover - compiled
    """Generator.random(): (a double in [0, 1), new state)."""
    v, st = next_uint64(st)
    return float(v >> _U11) * _TWO_M53, st


@njit(cache=True, inline="always")
def _next_double_inline(st):  # pragma: no cover - compiled
    v, st = _next_uint64_inline(st)
    return float(v >> _U11) * _TWO_M53, st


SMALL_BATCH = 16  # seed_states: up to this many rows, numpy's PCG64 per row (12-15 us each) beats ~200 numpy calls
_MASK64 = (1 << 64) - 1


def seed_states(seeds, extra=()) -> np.ndarray:
    """(B, 4) uint64, the PCG64 state (state high, low, increment high, low) of
    np.random.default_rng(int(seeds[b])) (extra empty) or of default_rng([int(seeds[b]), *extra]):
    SeedSequence's entropy words (an int's little-endian 32-bit words, concatenated over the list),
    its pool of 4 (hashmix, mix), generate_state(4, uint64), then pcg64_set_seed. Vectorised over the
    batch in numpy's integer arithmetic (uint64 wraps), so no compiled code is needed for it; a small
    batch asks numpy's PCG64 itself, row by row."""
    seeds = np.asarray(seeds, dtype=np.uint64).reshape(-1)
    b = seeds.size
    if b <= SMALL_BATCH:  # numpy's own seeding, row by row: fewer calls than the vectorised hashing
        out = np.empty((b, 4), dtype=np.uint64)
        for i, seed in enumerate(seeds):
            st = np.random.PCG64([int(seed), *(int(e) for e in extra)] if len(extra) else int(seed)).state["state"]
            out[i] = (st["state"] >> 64, st["state"] & _MASK64, st["inc"] >> 64, st["inc"] & _MASK64)
        return out
    extra_words = [w for e in extra for w in _int_words(int(e))]
    two = (seeds >> _U32) != 0
    width = 2 + len(extra_words)
    words = np.zeros((b, width), dtype=np.uint64)
    words[:, 0] = seeds & _M32
    words[two, 1] = seeds[two] >> _U32
    for i, w in enumerate(extra_words):
        words[two, 2 + i] = w
        words[~two, 1 + i] = w
    n = 1 + two.astype(np.int64) + len(extra_words)
    hc = [int(_INIT_A)]  # the hash constant depends only on how many hashmix calls came before

    def hashmix(value):
        value = (value ^ np.uint64(hc[0])) & _M32
        hc[0] = (hc[0] * int(_MULT_A)) & 0xFFFFFFFF
        value = (value * np.uint64(hc[0])) & _M32
        return value ^ (value >> _U16)

    def mix(x, y):
        r = (_MIX_L * x - _MIX_R * y) & _M32
        return r ^ (r >> _U16)

    pool = [hashmix(np.where(i < n, words[:, i] if i < width else _ZERO, _ZERO)) for i in range(4)]
    for i_src in range(4):
        for i_dst in range(4):
            if i_src != i_dst:
                pool[i_dst] = mix(pool[i_dst], hashmix(pool[i_src]))
    for i_src in range(4, width):  # entropy beyond the pool, in the rows that have that many words
        for i_dst in range(4):
            pool[i_dst] = np.where(i_src < n, mix(pool[i_dst], hashmix(words[:, i_src])), pool[i_dst])
    hb, state = int(_INIT_B), []
    for i in range(8):  # generate_state(4, np.uint64): 8 uint32 words, paired little-endian
        v = pool[i % 4] ^ np.uint64(hb)
        hb = (hb * int(_MULT_B)) & 0xFFFFFFFF
        v = (v * np.uint64(hb)) & _M32
        state.append(v ^ (v >> _U16))
    s0, s1, s2, s3 = (state[2 * k] | (state[2 * k + 1] << _U32) for k in range(4))
    # pcg64_set_seed(seed=(s0 high, s1 low), inc=(s2, s3)): inc = initseq << 1 | 1, state = inc
    # (the first step from 0), state += initstate, one more step.
    ih, il = (s2 << _U1) | (s3 >> _U63), (s3 << _U1) | _U1
    lo = il + s1
    hi = ih + s0 + (lo < il).astype(np.uint64)
    hi, lo = _step_np(hi, lo, ih, il)
    return np.stack([hi, lo, ih, il], axis=1)


def _int_words(v: int) -> list[int]:
    """numpy's _int_to_uint32_array: the little-endian 32-bit words of a non-negative int ([0] for 0)."""
    if v < 0:
        raise ValueError(f"entropy must be non-negative, got {v}")
    out = [v & 0xFFFFFFFF]
    v >>= 32
    while v:
        out.append(v & 0xFFFFFFFF)
        v >>= 32
    return out


def _step_np(sh, sl, ih, il):
    """_step on uint64 arrays: the 128-bit product from 32-bit halves (numpy has no 128-bit integers)."""
    a0, a1, b0, b1 = sl & _M32, sl >> _U32, _MUL_LO & _M32, _MUL_LO >> _U32
    mid = ((a0 * b0) >> _U32) + ((a0 * b1) & _M32) + ((a1 * b0) & _M32)
    mulhi = a1 * b1 + ((a0 * b1) >> _U32) + ((a1 * b0) >> _U32) + (mid >> _U32)
    lo = sl * _MUL_LO
    hi = mulhi + sh * _MUL_LO + sl * _MUL_HI
    lo2 = lo + il
    return hi + ih + (lo2 < lo).astype(np.uint64), lo2


@njit(cache=True)
def first_integer(st, lo, hi):  # pragma: no cover - compiled
    """Generator.integers(lo, hi + 1) (int64, hi - lo < 2**32 - 1) as the first draw of a fresh generator:
    (value, new state). Lemire's bounded method on next_uint32, which takes the low half of a 64-bit
    draw and keeps its high half for the next 32-bit draw (PCG64's has_uint32)."""
    rng = np.uint64(hi - lo)
    if rng == _ZERO:
        return lo, st
    excl = rng + _U1
    v, st = next_uint64(st)
    buffered, has = v >> _U32, True
    m = (v & _M32) * excl
    leftover = m & _M32
    if leftover < excl:
        threshold = (_M32 - rng) % excl
        while leftover < threshold:
            if has:
                r, has = buffered, False
            else:
                v, st = next_uint64(st)
                r, buffered, has = v & _M32, v >> _U32, True
            m = r * excl
            leftover = m & _M32
    return lo + np.int64(m >> _U32), st


@njit(cache=True, inline="always")
def standard_normal(st):  # pragma: no cover - compiled
    """Generator.standard_normal(): (value, new state, sure). numpy's ziggurat; `sure` is False where the
    slow path's comparison with exp() / log1p() was a tie (within TIE), so the caller redraws with numpy."""
    sure = True
    while True:
        r, st = _next_uint64_inline(st)
        idx = np.intp(r & _UFF)
        r >>= _U8
        rabs = (r >> _U1) & _MANT
        x = float(rabs) * _WI[idx]
        if r & _U1:
            x = -x
        if rabs < _KI[idx]:
            return x, st, sure
        if idx == 0:
            while True:
                u, st = _next_double_inline(st)
                xx = -_NOR_INV_R * np.log1p(-u)
                u, st = _next_double_inline(st)
                yy = -np.log1p(-u)
                lhs, rhs = yy + yy, xx * xx
                if abs(lhs - rhs) <= TIE * abs(rhs):
                    sure = False
                if lhs > rhs:
                    return (-(_NOR_R + xx) if (rabs >> _U8) & _U1 else _NOR_R + xx), st, sure
        else:
            u, st = _next_double_inline(st)
            lhs = (_FI[idx - 1] - _FI[idx]) * u + _FI[idx]
            rhs = np.exp(-0.5 * x * x)
            if abs(lhs - rhs) <= TIE * rhs:
                sure = False
            if lhs < rhs:
                return x, st, sure


@njit(cache=True)
def normal_rows(states, scale, out):  # pragma: no cover - compiled
    """out[b] (any shape, C order) = scale * the standard normals of the stream states[b] (seed_states).
    Returns (B,) bool: False for the rows to draw again with numpy (a tie in the slow path)."""
    b_n = out.shape[0]
    flat = out.reshape(b_n, -1)
    sure = np.ones(b_n, dtype=np.bool_)
    for b in range(b_n):
        st = (states[b, 0], states[b, 1], states[b, 2], states[b, 3])
        ok = True
        for i in range(flat.shape[1]):
            x, st, s = standard_normal(st)
            flat[b, i] = scale * x
            ok &= s
        sure[b] = ok
    return sure


@njit(cache=True)
def uniform_rows(states, out):  # pragma: no cover - compiled
    """out[b] = the uniform doubles of the stream states[b] (Generator.random(out[b].shape))."""
    b_n = out.shape[0]
    flat = out.reshape(b_n, -1)
    for b in range(b_n):
        st = (states[b, 0], states[b, 1], states[b, 2], states[b, 3])
        for i in range(flat.shape[1]):
            flat[b, i], st = next_double(st)


def frozen(*arrays) -> list[np.ndarray]:
    """Read-only views of a kernel's inputs. numba compiles a kernel once per argument type, and an
    array's type includes whether it is writable: a broadcast view is read-only, and for a batch of
    one np.ascontiguousarray hands it through uncopied, so a worker's first lease (one sample) and
    its next (many) compiled the car's kernel twice, 5 s each on a fresh host. Through these views
    every call of a kernel passes one type (no copy is made)."""
    views = [np.asarray(a).view() for a in arrays]
    for v in views:
        v.flags.writeable = False
    return views


def standard_normals(seeds, extra, shape, scale: float = 1.0) -> np.ndarray:
    """(B, *shape): row b is scale * np.random.default_rng([int(seeds[b]), *extra]).standard_normal(shape), bit for bit."""
    seeds = np.ascontiguousarray(seeds, dtype=np.uint64).reshape(-1)
    out = np.empty((seeds.size,) + tuple(shape))
    if seeds.size and out[0].size:
        sure = normal_rows(seed_states(seeds, extra), float(scale), out)
        for b in np.flatnonzero(~sure):  # a tie in the slow path: numpy's own draw decides
            out[b] = scale * np.random.default_rng([int(seeds[b]), *(int(e) for e in extra)]).standard_normal(shape)
    return out


def uniforms(seeds, shape, extra=()) -> np.ndarray:
    """(B, *shape): row b is np.random.default_rng(int(seeds[b])).random(shape) (extra: the seed [seed, *extra])."""
    seeds = np.ascontiguousarray(seeds, dtype=np.uint64).reshape(-1)
    out = np.empty((seeds.size,) + tuple(shape))
    if seeds.size and out[0].size:
        uniform_rows(seed_states(seeds, extra), out)
    return out


__all__ = ["TIE", "seed_states", "next_uint64", "next_double", "first_integer", "standard_normal",
           "standard_normals", "uniforms", "frozen"]
