"""CLIPPER's solver loop compiled with numba, for graphs whose constraint matrix is M's pattern.

The same steps as ``clipper._solve_upper`` (and the reference C++): sums use numpy's
pairwise summation and products walk the columns in the same order, so the iterates agree
with the numpy path; what changes is that ~400 iterations per solve no longer pay
Python's overhead. Imported lazily: numba's import and the first compile take seconds
(the compiled code is cached on disk).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _block_sum(a, lo, n):
    """numpy's summation of a block of at most 128 values (8 accumulators)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0 = a[lo + 0]
    r1 = a[lo + 1]
    r2 = a[lo + 2]
    r3 = a[lo + 3]
    r4 = a[lo + 4]
    r5 = a[lo + 5]
    r6 = a[lo + 6]
    r7 = a[lo + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[lo + i + 0]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True)
def _pairwise_sum(a, lo, n):
    """numpy's pairwise summation of a[lo:lo+n], bit for bit: halves (cut at a multiple of 8)
    summed recursively down to blocks of 128. Written with an explicit stack: numba's disk
    cache mishandles recursive functions."""
    if n <= 128:
        return _block_sum(a, lo, n)
    st_lo = np.empty(64, np.int64)
    st_n = np.empty(64, np.int64)
    st_phase = np.zeros(64, np.int64)
    st_left = np.zeros(64)
    st_right = np.zeros(64)
    st_lo[0], st_n[0], st_phase[0] = lo, n, 0
    sp = 1
    result = 0.0
    while sp > 0:
        t = sp - 1
        m = st_n[t]
        done = False
        val = 0.0
        if m <= 128:
            val = _block_sum(a, st_lo[t], m)
            done = True
        else:
            h = m // 2
            h -= h % 8
            if st_phase[t] == 0:
                st_phase[t] = 1
                st_lo[sp], st_n[sp], st_phase[sp] = st_lo[t], h, 0
                sp += 1
            elif st_phase[t] == 1:
                st_phase[t] = 2
                st_lo[sp], st_n[sp], st_phase[sp] = st_lo[t] + h, m - h, 0
                sp += 1
            else:
                val = st_left[t] + st_right[t]
                done = True
        if done:
            sp -= 1
            if sp == 0:
                result = val
            elif st_phase[sp - 1] == 1:
                st_left[sp - 1] = val
            else:
                st_right[sp - 1] = val
    return result


@njit(cache=True)
def _matvec(indptr, indices, data, x, out):
    """out = A x for a CSC matrix, columns in order, skipping zero entries of x."""
    out[:] = 0.0
    for j in range(len(x)):
        xj = x[j]
        if xj != 0.0:
            for k in range(indptr[j], indptr[j + 1]):
                out[indices[k]] += data[k] * xj


@njit(cache=True)
def _grad(u, d, kdata, indptr, indices, tmp, out):
    s = _pairwise_sum(u, 0, len(u))
    _matvec(indptr, indices, kdata, u, tmp)
    ds = d * s
    for i in range(len(u)):
        out[i] = ((1.0 + d) * u[i] - ds) + tmp[i]


@njit(cache=True)
def _penalty_step(u, indptr, indices, data, ones, eps, tmp_c, tmp_m):
    """Mean of M u / (1^T u - C u) over the entries where both are positive; -1 when none."""
    n = len(u)
    s = _pairwise_sum(u, 0, n)
    _matvec(indptr, indices, ones, u, tmp_c)
    _matvec(indptr, indices, data, u, tmp_m)
    ratios = np.empty(n)
    k = 0
    for i in range(n):
        cbu = (s - tmp_c[i]) - u[i]
        if cbu > eps and u[i] > eps:
            ratios[k] = (tmp_m[i] + u[i]) / cbu
            k += 1
    if k == 0:
        return -1.0, 0
    return _pairwise_sum(ratios, 0, k) / k, k


@njit(cache=True)
def solve_unit(indptr, indices, data, u0, eps, tol_u, tol_F, max_inner, max_outer, beta, max_ls, rescale):
    """CLIPPER's projected gradient ascent on the symmetric off-diagonal CSC (indptr, indices, data).

    Returns (u, F, outer iterations, d).
    """
    n = len(u0)
    ones = np.ones(len(data))
    tmp = np.empty(n)
    tmp2 = np.empty(n)
    if rescale:
        _matvec(indptr, indices, data, u0, tmp)
        u = tmp + u0
    else:
        u = u0.copy()
    u = u / np.sqrt(np.dot(u, u))
    mean, cnt = _penalty_step(u, indptr, indices, data, ones, eps, tmp, tmp2)
    d = mean if cnt > 0 else 0.0
    kdata = data + d
    g = np.empty(n)
    gnew = np.empty(n)
    unew = np.empty(n)
    F = 0.0
    i = 0
    finished = False
    while i < max_outer:
        _grad(u, d, kdata, indptr, indices, tmp, g)
        F = np.dot(u, g)
        for _ in range(max_inner):
            alpha = 1.0
            Fnew = 0.0
            deltaF = 0.0
            for _ in range(max_ls):
                for t in range(n):
                    v = u[t] + alpha * g[t]
                    unew[t] = v if v > 0.0 else 0.0
                norm = np.sqrt(np.dot(unew, unew))
                if norm > 0:
                    for t in range(n):
                        unew[t] = unew[t] / norm
                _grad(unew, d, kdata, indptr, indices, tmp, gnew)
                Fnew = np.dot(unew, gnew)
                deltaF = Fnew - F
                if deltaF < -eps:
                    alpha *= beta
                else:
                    break
            for t in range(n):
                tmp2[t] = unew[t] - u[t]
            deltau = np.sqrt(np.dot(tmp2, tmp2))
            F = Fnew
            u, unew = unew, u
            g, gnew = gnew, g
            if deltau < tol_u or abs(deltaF) < tol_F:
                break
        mean, cnt = _penalty_step(u, indptr, indices, data, ones, eps, tmp, tmp2)
        if cnt == 0:
            finished = True
            break
        # the numpy path adds the mean of |ratios|; ratios are positive here (both terms are)
        d += mean
        kdata = data + d
        i += 1
    if not finished:
        i = max_outer
    return u.copy(), F, i, d
