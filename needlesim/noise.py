"""Measurement noise as a counter-based random stream, vectorised over runs and steps.

Why counter-based: run i of a batch must see exactly the noise it sees alone, for any
batch composition, chunking or worker count. A sequential generator per run forces a
Python loop over runs at every step. A counter-based generator instead computes each
draw as a pure function

    z = normal(key = seed_i, draw = d, coordinate = j)

so any block of (runs x draws) is one vectorised numpy evaluation and the value of a
draw never depends on which other draws were made, or when.

Generator: Philox4x32-10 (Salmon, Moraes, Dror, Shaw, "Parallel random numbers: as
easy as 1, 2, 3", SC 2011; the Random123 reference), written here in numpy uint64
arithmetic (a 32x32-bit product fits exactly in 64 bits). Key = (low, high) 32 bits
of the run's seed; counter = (draw, 0, coordinate, 0). The four output words give two
53-bit uniforms u1 in (0, 1] and u2 in [0, 1), and one standard normal by Box-Muller,
sqrt(-2 ln u1) cos(2 pi u2). The known-answer vectors of Random123 are checked in
tests/test_loop.py.

Two implementations of the same stream: :func:`standard_normal` in plain numpy (the
readable reference, checked against the known answers) and :func:`_normal_block`,
the same arithmetic compiled with numba, which :class:`NoiseStream` uses for both
engines (numpy's Philox needs ~100 array temporaries per block and was a fifth of a
noisy sweep's time). Their uint32 words are identical; their normals agree to a few
ulp (numpy's and libm's log and cos may round differently), tests/test_loop.py.

Draw numbering in the closed loop (:mod:`needlesim.loop`): draw k + 1 is the
measurement at control step k (the observer starts at step 0's measurement); coordinate
0 is the x noise, coordinates 1 and 2 the y and z noise of a position measurement.
"""

from __future__ import annotations

import math

import numpy as np

from . import _compiled
from ._jit import jit as njit

_M0 = np.uint64(0xD2511F53)
_M1 = np.uint64(0xCD9E8D57)
_W0 = np.uint64(0x9E3779B9)
_W1 = np.uint64(0xBB67AE85)
_MASK = np.uint64(0xFFFFFFFF)
_S32 = np.uint64(32)


def philox4x32(c0, c1, c2, c3, k0, k1, rounds: int = 10):
    """Philox4x32-R on broadcastable uint32-valued arrays (held as uint64); returns 4 words."""
    c0, c1, c2, c3, k0, k1 = (np.asarray(v, dtype=np.uint64) for v in (c0, c1, c2, c3, k0, k1))
    for r in range(rounds):
        if r:
            k0 = (k0 + _W0) & _MASK
            k1 = (k1 + _W1) & _MASK
        p0 = _M0 * c0
        p1 = _M1 * c2
        c0, c1, c2, c3 = (
            (p1 >> _S32) ^ c1 ^ k0,
            p1 & _MASK,
            (p0 >> _S32) ^ c3 ^ k1,
            p0 & _MASK,
        )
    return c0, c1, c2, c3


def keys_from_seeds(seeds) -> tuple[np.ndarray, np.ndarray]:
    """Philox keys (k0, k1) of non-negative int64 seeds: their low and high 32 bits."""
    s = np.asarray(seeds, dtype=np.int64).astype(np.uint64)
    return s & _MASK, s >> _S32


def standard_normal(seeds, draws, coordinate: int = 0) -> np.ndarray:
    """Standard normals of shape (len(seeds), len(draws)): run i, draw d, coordinate j."""
    k0, k1 = keys_from_seeds(seeds)
    d = np.asarray(draws, dtype=np.uint64)
    x0, x1, x2, x3 = philox4x32(
        d[None, :] & _MASK, d[None, :] >> _S32, np.uint64(coordinate), 0, k0[:, None], k1[:, None]
    )
    scale = 2.0**-53
    u1 = 1.0 - ((x0 >> np.uint64(5)) * 67108864.0 + (x1 >> np.uint64(6))) * scale  # (0, 1]
    u2 = ((x2 >> np.uint64(5)) * 67108864.0 + (x3 >> np.uint64(6))) * scale  # [0, 1)
    return np.ascontiguousarray(np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2))


_U32 = 0xFFFFFFFF


@njit(cache=True, inline="always")
def _philox_words(c0, c1, c2, c3, k0, k1):
    """Philox4x32-10 on uint64 scalars holding 32-bit values (numba)."""
    m0, m1 = np.uint64(0xD2511F53), np.uint64(0xCD9E8D57)
    w0, w1 = np.uint64(0x9E3779B9), np.uint64(0xBB67AE85)
    mask, s32 = np.uint64(_U32), np.uint64(32)
    for r in range(10):
        if r:
            k0 = (k0 + w0) & mask
            k1 = (k1 + w1) & mask
        p0 = m0 * c0
        p1 = m1 * c2
        c0, c1, c2, c3 = (p1 >> s32) ^ c1 ^ k0, p1 & mask, (p0 >> s32) ^ c3 ^ k1, p0 & mask
    return c0, c1, c2, c3


@njit(cache=True)
def philox_words_nb(c0, c1, c2, c3, k0, k1):
    """Test hook: the compiled Philox on Python ints."""
    return _philox_words(
        np.uint64(c0), np.uint64(c1), np.uint64(c2), np.uint64(c3), np.uint64(k0), np.uint64(k1)
    )


@njit(cache=True)
def _normal_block(k0, k1, d0, coordinate, out):
    """out[i, j] = standard normal of run key (k0[i], k1[i]), draw d0 + j (numba)."""
    mask, s32 = np.uint64(_U32), np.uint64(32)
    s5, s6 = np.uint64(5), np.uint64(6)
    scale = 2.0**-53
    cj = np.uint64(coordinate)
    zero = np.uint64(0)
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            d = np.uint64(d0 + j)
            x0, x1, x2, x3 = _philox_words(d & mask, d >> s32, cj, zero, k0[i], k1[i])
            u1 = 1.0 - (float(x0 >> s5) * 67108864.0 + float(x1 >> s6)) * scale
            u2 = (float(x2 >> s5) * 67108864.0 + float(x3 >> s6)) * scale
            out[i, j] = math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


def standard_normal_compiled(seeds, d0: int, d1: int, coordinate: int = 0) -> np.ndarray:
    """The compiled twin of :func:`standard_normal` for draws d0 .. d1-1."""
    k0, k1 = keys_from_seeds(seeds)
    out = np.empty((k0.size, d1 - d0))
    args = (k0, k1, d0, coordinate, out)
    _compiled.compiled("normal_block", _normal_block, args)(*args)
    return out


class NoiseStream:
    """The x-measurement noise of N runs (m), served in blocks of draws.

    ``sigma`` (N,) standard deviations, ``seeds`` (N,) the runs' seeds. Runs with
    sigma = 0 get exact zeros.
    """

    def __init__(self, seeds, sigma, block: int = 256):
        self.seeds = np.asarray(seeds, dtype=np.int64)
        self.sigma = np.asarray(sigma, float)
        self.any = bool(np.any(self.sigma > 0))
        self.block = block
        self._start = -1
        self._cache = None

    def draws(self, d0: int, d1: int) -> np.ndarray:
        """Noise of draws d0 .. d1-1 for every run, shape (N, d1 - d0)."""
        if not self.any:
            return np.zeros((self.seeds.size, d1 - d0))
        return standard_normal_compiled(self.seeds, d0, d1) * self.sigma[:, None]

    def at3(self, d: int) -> np.ndarray:
        """(x, y, z) noise of draw d for every run, shape (N, 3); x equals :meth:`at`."""
        out = np.zeros((self.seeds.size, 3))
        if self.any:
            out[:, 0] = self.at(d)
            for j in (1, 2):
                out[:, j] = standard_normal_compiled(self.seeds, d, d + 1, j)[:, 0] * self.sigma
        return out

    def at(self, d: int) -> np.ndarray:
        """Noise of draw d for every run, shape (N,); computed a block of draws at a time."""
        if not self.any:
            return np.zeros(self.seeds.size)
        if self._cache is None or not self._start <= d < self._start + self.block:
            self._start = d
            self._cache = self.draws(d, d + self.block)
        return self._cache[:, d - self._start]
