"""CLIPPER's solver loop compiled with numba, for graphs whose constraint matrix is M's pattern.

The same steps as ``clipper._solve_upper`` (and the reference C++): sums use numpy's
pairwise summation and products walk the columns in the same order, so the iterates agree
with the numpy path; what changes is that ~400 iterations per solve no longer pay
Python's overhead. Imported lazily: numba's import and the first compile take seconds
(the compiled code is cached on disk). When that cache is cold (a fresh install, or this file
changed), importing the module says so in one line on stderr, since the first search then
spends tens of seconds compiling.
"""

from __future__ import annotations

import sys

import numpy as np
from numba import njit
from numba.core.dispatcher import Dispatcher

COLD_CACHE_NOTICE = "compiling the search kernels (first run after an install only: tens of seconds)"


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
def _matvec(indptr, indices, data, x, out):
    """out = A x for a CSC matrix, columns in order, skipping zero entries of x."""
    out[:] = 0.0
    for j in range(len(x)):
        xj = x[j]
        if xj != 0.0:
            for k in range(indptr[j], indptr[j + 1]):
                out[indices[k]] += data[k] * xj


@njit(cache=True, nogil=True)
def _matvec_shifted(indptr, indices, data, d, x, out):
    """out = K x with K = A + d C (C the pattern of A): each entry's (data + d) formed on the fly, as the
    numpy path's K.data = data + d holds it, without a second array to stream through."""
    out[:] = 0.0
    for j in range(len(x)):
        xj = x[j]
        if xj != 0.0:
            for k in range(indptr[j], indptr[j + 1]):
                out[indices[k]] += (data[k] + d) * xj


@njit(cache=True, nogil=True)
def _matvec_both(indptr, indices, data, x, out_c, out_m):
    """out_c = C x and out_m = A x in one pass (C the pattern of A: 1.0 * x_j is x_j exactly)."""
    out_c[:] = 0.0
    out_m[:] = 0.0
    for j in range(len(x)):
        xj = x[j]
        if xj != 0.0:
            for k in range(indptr[j], indptr[j + 1]):
                r = indices[k]
                out_c[r] += xj
                out_m[r] += data[k] * xj


@njit(cache=True, nogil=True)
def _grad(u, d, data, indptr, indices, tmp, out):
    s = _pairwise_sum(u, 0, len(u))
    _matvec_shifted(indptr, indices, data, d, u, tmp)
    ds = d * s
    for i in range(len(u)):
        out[i] = ((1.0 + d) * u[i] - ds) + tmp[i]


@njit(cache=True, nogil=True)
def _penalty_step(u, indptr, indices, data, eps, tmp_c, tmp_m):
    """Mean of M u / (1^T u - C u) over the entries where both are positive; -1 when none."""
    n = len(u)
    s = _pairwise_sum(u, 0, n)
    _matvec_both(indptr, indices, data, u, tmp_c, tmp_m)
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


@njit(cache=True, nogil=True)
def solve_unit(indptr, indices, data, u0, eps, tol_u, tol_F, max_inner, max_outer, beta, max_ls, rescale):
    """CLIPPER's projected gradient ascent on the symmetric off-diagonal CSC (indptr, indices, data).

    Returns (u, F, outer iterations, d).
    """
    cancel = np.zeros(1, np.int64)
    stats = np.zeros(STATS, np.int64)
    u, F, i, d, _ = solve_core(indptr, indices, data, u0, eps, tol_u, tol_F, max_inner, max_outer, beta, max_ls,
                               rescale, cancel, stats)
    return u, F, i, d


# solve_core's counters: gradient evaluations, matrix columns visited, entries visited, inner iterations
STATS = 4
CANCELLED = 1  # solve_core's status when cancel[0] was set


@njit(cache=True, nogil=True)
def _support_cost(u, indptr):
    """(columns, entries) a product with u touches: the columns where u is nonzero."""
    cols = 0
    c = 0
    for j in range(len(u)):
        if u[j] != 0.0:
            cols += 1
            c += indptr[j + 1] - indptr[j]
    return cols, c


@njit(cache=True, nogil=True)
def solve_core(indptr, indices, data, u0, eps, tol_u, tol_F, max_inner, max_outer, beta, max_ls, rescale,
               cancel, stats):
    """``solve_unit`` that can be stopped (``cancel[0]`` set by another thread: it returns at once with status
    CANCELLED) and counts its work into ``stats``. Returns (u, F, outer iterations, d, status)."""
    n = len(u0)
    tmp = np.empty(n)
    tmp2 = np.empty(n)
    if rescale:
        _matvec(indptr, indices, data, u0, tmp)
        u = tmp + u0
    else:
        u = u0.copy()
    u = u / np.sqrt(np.dot(u, u))
    mean, cnt = _penalty_step(u, indptr, indices, data, eps, tmp, tmp2)
    d = mean if cnt > 0 else 0.0
    g = np.empty(n)
    gnew = np.empty(n)
    unew = np.empty(n)
    F = 0.0
    i = 0
    finished = False
    while i < max_outer:
        if cancel[0] != 0:
            return u.copy(), F, i, d, CANCELLED
        _grad(u, d, data, indptr, indices, tmp, g)
        stats[0] += 1
        F = np.dot(u, g)
        for _ in range(max_inner):
            if cancel[0] != 0:
                return u.copy(), F, i, d, CANCELLED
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
                _grad(unew, d, data, indptr, indices, tmp, gnew)
                stats[0] += 1
                cols, entries = _support_cost(unew, indptr)
                stats[1] += cols
                stats[2] += entries
                Fnew = np.dot(unew, gnew)
                deltaF = Fnew - F
                if deltaF < -eps:
                    alpha *= beta
                else:
                    break
            stats[3] += 1
            for t in range(n):
                tmp2[t] = unew[t] - u[t]
            deltau = np.sqrt(np.dot(tmp2, tmp2))
            F = Fnew
            u, unew = unew, u
            g, gnew = gnew, g
            if deltau < tol_u or abs(deltaF) < tol_F:
                break
        mean, cnt = _penalty_step(u, indptr, indices, data, eps, tmp, tmp2)
        if cnt == 0:
            finished = True
            break
        # the numpy path adds the mean of |ratios|; ratios are positive here (both terms are)
        d += mean
        i += 1
    if not finished:
        i = max_outer
    return u.copy(), F, i, d, 0


# ----------------------------------------------------------------------------- the search's per-pair path

@njit(cache=True, nogil=True)
def _distances(p):
    """Pairwise distances of points (n, 3), summed in numpy's order: (dx² + dy²) + dz²."""
    n = len(p)
    out = np.empty((n, n))
    for i in range(n):
        for k in range(n):
            dx = p[i, 0] - p[k, 0]
            dy = p[i, 1] - p[k, 1]
            dz = p[i, 2] - p[k, 2]
            s = dx * dx
            s += dy * dy
            s += dz * dz
            out[i, k] = np.sqrt(s)
    return out


@njit(cache=True, nogil=True)
def candidates(pa, pb, epsilon, mindist, max_pairs, cancel):
    """Association pairs of all-to-all associations between point sets pa, pb that can be consistent.

    The same pairs, in the same order, with the same c = | |a_i - a_k| - |b_j - b_l| | as
    ``clipper._consistent_pairs_all`` (A's pairs i < k in row-major order, each with B's ordered
    pairs j != l in stable order of their distance, within a slightly wide window of l1 ± ε).
    Association (i, j) is row i * len(pb) + j. Returns (p, q, c, count); when count exceeds
    ``max_pairs`` nothing is filled and p, q, c are empty; when ``cancel[0]`` is set meanwhile, count is -1.
    """
    n1, n2 = len(pa), len(pb)
    d1, d2 = _distances(pa), _distances(pb)
    na = n1 * (n1 - 1) // 2
    ai = np.empty(na, np.int64)
    ak = np.empty(na, np.int64)
    l1 = np.empty(na)
    m = 0
    for i in range(n1):
        for k in range(i + 1, n1):
            v = d1[i, k]
            if mindist > 0 and not (v >= mindist):
                continue
            ai[m], ak[m], l1[m] = i, k, v
            m += 1
    nb = n2 * (n2 - 1)
    bj = np.empty(nb, np.int64)
    bl = np.empty(nb, np.int64)
    l2 = np.empty(nb)
    r = 0
    for j in range(n2):
        for l in range(n2):
            if j == l:
                continue
            v = d2[j, l]
            if mindist > 0 and not (v >= mindist):
                continue
            bj[r], bl[r], l2[r] = j, l, v
            r += 1
    order = np.argsort(l2[:r], kind="mergesort")
    bjs, bls, l2s = bj[:r][order], bl[:r][order], l2[:r][order]
    slack = epsilon * (1 + 1e-9) + 1e-12
    lo = np.searchsorted(l2s, l1[:m] - slack, side="left")
    hi = np.searchsorted(l2s, l1[:m] + slack, side="right")
    total = 0
    for t in range(m):
        total += hi[t] - lo[t]
    if total > max_pairs:
        return np.empty(0, np.int32), np.empty(0, np.int32), np.empty(0), total
    p = np.empty(total, np.int32)
    q = np.empty(total, np.int32)
    c = np.empty(total)
    w = 0
    for t in range(m):
        if t % 256 == 0 and cancel[0] != 0:
            return np.empty(0, np.int32), np.empty(0, np.int32), np.empty(0), -1
        base_p, base_q, v = ai[t] * n2, ak[t] * n2, l1[t]
        for s in range(lo[t], hi[t]):
            p[w] = base_p + bjs[s]
            q[w] = base_q + bls[s]
            c[w] = abs(v - l2s[s])
            w += 1
    return p, q, c, total


@njit(cache=True, nogil=True, inline="always")
def _pair_gap(d1, d2, i, j, k, l, mindist, slack):
    """c = |d1[i, k] - d2[j, l]| of the association pair (i, j), (k, l) when ``candidates_among`` keeps it
    (distinct landmarks on both sides, both distances at least ``mindist`` when > 0, c within ``slack``);
    -1 otherwise. One rule for its counting pass and its filling pass."""
    if k == i or l == j:
        return -1.0
    v1, v2 = d1[i, k], d2[j, l]
    if mindist > 0 and not (v1 >= mindist and v2 >= mindist):
        return -1.0
    cv = abs(v1 - v2)
    return cv if cv <= slack else -1.0


@njit(cache=True, nogil=True)
def candidates_among(pa, pb, nodes, epsilon, mindist, max_pairs, cancel):
    """``candidates`` restricted to the associations ``nodes`` (all-to-all numbers i * len(pb) + j, increasing):
    the association pairs t < u of them that all-to-all would hold, numbered by position in ``nodes``, with the
    same c. A pair is kept when its two landmarks of A differ, its two of B differ, both distances are at least
    ``mindist`` (when > 0) and c lies within the window ``candidates`` searches (the caller keeps c < ε, as
    there). Returns (p, q, c, count) as ``candidates`` does."""
    n2 = len(pb)
    d1, d2 = _distances(pa), _distances(pb)
    m = len(nodes)
    ai = nodes // n2
    bj = nodes % n2
    slack = epsilon * (1 + 1e-9) + 1e-12
    total = 0
    for t in range(m):
        if t % 256 == 0 and cancel[0] != 0:
            return np.empty(0, np.int32), np.empty(0, np.int32), np.empty(0), -1
        i, j = ai[t], bj[t]
        for u in range(t + 1, m):
            if _pair_gap(d1, d2, i, j, ai[u], bj[u], mindist, slack) >= 0.0:
                total += 1
    if total > max_pairs:
        return np.empty(0, np.int32), np.empty(0, np.int32), np.empty(0), total
    p = np.empty(total, np.int32)
    q = np.empty(total, np.int32)
    c = np.empty(total)
    w = 0
    for t in range(m):
        i, j = ai[t], bj[t]
        for u in range(t + 1, m):
            cv = _pair_gap(d1, d2, i, j, ai[u], bj[u], mindist, slack)
            if cv >= 0.0:
                p[w] = t
                q[w] = u
                c[w] = cv
                w += 1
    return p, q, c, total


@njit(cache=True, nogil=True)
def symmetric_graph(p, q, s, n, cancel):
    """The off-diagonal of the symmetric affinity as CSC (indptr, indices, data) from its strict upper
    triangle's (row, col, value) triplets. Column order within a column does not change any product
    (each column adds to a row at most once, columns are visited in order)."""
    counts = np.zeros(n + 1, np.int64)
    for e in range(len(p)):
        counts[p[e] + 1] += 1
        counts[q[e] + 1] += 1
    indptr = np.cumsum(counts)
    fill = indptr[:-1].copy()
    indices = np.empty(2 * len(p), np.int32)
    data = np.empty(2 * len(p))
    for e in range(len(p)):
        if e % 1_000_000 == 0 and cancel[0] != 0:
            break  # the caller sees cancel[0] and stops
        a, b, v = p[e], q[e], s[e]
        indices[fill[b]] = a
        data[fill[b]] = v
        fill[b] += 1
        indices[fill[a]] = b
        data[fill[a]] = v
        fill[a] += 1
    return indptr, indices, data


@njit(cache=True, nogil=True)
def spectral_bound(indptr, indices, data):
    """An upper bound on the largest eigenvalue of M = I + the graph (Collatz-Wielandt with x = M 1).

    CLIPPER's score F = u^T M u - d (penalty >= 0) over unit u never exceeds it.
    """
    n = len(indptr) - 1
    x = np.ones(n)
    for j in range(n):
        for k in range(indptr[j], indptr[j + 1]):
            x[indices[k]] += data[k]
    best = 0.0
    for i in range(n):
        y = x[i]
        for k in range(indptr[i], indptr[i + 1]):
            y += data[k] * x[indices[k]]
        r = y / x[i]
        if r > best:
            best = r
    return best * (1 + 1e-12)


@njit(cache=True, nogil=True)
def top_k(u, k):
    """The reference's dsd_heu rounding: the k largest entries of u (ties: the earlier index), listed by
    decreasing u (ties: the later index first), as ``clipper._k_largest``."""
    n = len(u)
    if k > n:
        k = n
    if k <= 0:
        return np.empty(0, np.int64)
    first = np.argsort(-u, kind="mergesort")[:k]  # stable: equal values keep index order
    rev = first[::-1].copy()                      # index order reversed for the ties of the final order
    order = np.argsort(-u[rev], kind="mergesort")
    return rev[order].astype(np.int64)


SOLVED, BOUNDED = 0, 2  # solve_pair's status besides CANCELLED


@njit(cache=True, nogil=True)
def solve_pair(p, q, s, n, u0, eps, tol_u, tol_F, max_inner, max_outer, beta, max_ls, rescale, rounding, skip_below,
               cancel, stats):
    """CLIPPER on one pair's consistency graph (strict upper triplets p < q with scores s, n associations),
    from ``u0`` (empty: u0 = 1, as the search uses). ``rounding``: 0 = dsd_heu (the round(F) largest of u),
    1 = nonzero (u > 0).

    With ``skip_below`` > 0 and dsd_heu rounding, the solver is skipped when the spectral bound proves
    round(F) < skip_below (status BOUNDED, nothing selected). Returns (selected, F, outer iterations, d,
    status, u).
    """
    indptr, indices, data = symmetric_graph(p, q, s, n, cancel)
    if cancel[0] != 0:
        return np.empty(0, np.int64), 0.0, 0, 0.0, CANCELLED, np.zeros(n)
    # λ_max(M) is at least M's mean row sum, 1 + 2 sum(s) / n: when that already reaches the bound's
    # limit, the bound cannot prove anything and is not worth its pass over the graph
    hopeful = rounding == 0 and skip_below > 0 and n > 0 and 1.0 + 2.0 * np.sum(s) / n < skip_below - 0.5
    if hopeful and spectral_bound(indptr, indices, data) < skip_below - 0.5:
        return np.empty(0, np.int64), 0.0, 0, 0.0, BOUNDED, np.zeros(n)
    if len(u0) != n:
        u0 = np.ones(n)
    u, F, it, d, status = solve_core(indptr, indices, data, u0, eps, tol_u, tol_F, max_inner, max_outer, beta,
                                     max_ls, rescale, cancel, stats)
    if status == CANCELLED:
        return np.empty(0, np.int64), F, it, d, status, u
    if rounding == 0:
        sel = top_k(u, int(np.rint(F)))
    else:
        sel = np.flatnonzero(u > 0.0).astype(np.int64)
    return sel, F, it, d, SOLVED, u


# ----------------------------------------------------------------------------- CLIPPER+ style pruning

@njit(cache=True, nogil=True)
def core_numbers(indptr, indices):
    """k-core number of every vertex of a symmetric graph (Batagelj-Zaversnik bucket algorithm)."""
    n = len(indptr) - 1
    deg = np.empty(n, np.int64)
    for v in range(n):
        deg[v] = indptr[v + 1] - indptr[v]
    md = 0
    for v in range(n):
        if deg[v] > md:
            md = deg[v]
    bins = np.zeros(md + 2, np.int64)
    for v in range(n):
        bins[deg[v]] += 1
    start = 0
    for dgr in range(md + 1):
        num = bins[dgr]
        bins[dgr] = start
        start += num
    pos = np.empty(n, np.int64)
    vert = np.empty(n, np.int64)
    for v in range(n):
        pos[v] = bins[deg[v]]
        vert[pos[v]] = v
        bins[deg[v]] += 1
    for dgr in range(md, 0, -1):
        bins[dgr] = bins[dgr - 1]
    bins[0] = 0
    for i in range(n):
        v = vert[i]
        for k in range(indptr[v], indptr[v + 1]):
            u = indices[k]
            if deg[u] > deg[v]:
                du = deg[u]
                pu = pos[u]
                pw = bins[du]
                w = vert[pw]
                if u != w:
                    pos[u], pos[w] = pw, pu
                    vert[pu], vert[pw] = w, u
                bins[du] += 1
                deg[u] -= 1
    return deg


@njit(cache=True, nogil=True)
def heuristic_clique_size(indptr, indices, core):
    """Size of a clique found greedily from the vertices of highest core number (CLIPPER+'s heuristic)."""
    n = len(indptr) - 1
    if n == 0:
        return 0
    order = np.argsort(-core, kind="mergesort")
    count = np.zeros(n, np.int64)
    best = 1
    members = np.empty(n, np.int64)
    for v in order:
        if core[v] + 1 <= best:
            break
        size = 1
        members[0] = v
        for k in range(indptr[v], indptr[v + 1]):
            count[indices[k]] += 1
        # neighbours that could extend it, by decreasing core number
        nb = indices[indptr[v]:indptr[v + 1]]
        cand = nb[np.argsort(-core[nb], kind="mergesort")]
        for u in cand:
            if core[u] + 1 <= best:
                break
            if count[u] == size:
                members[size] = u
                size += 1
                for k in range(indptr[u], indptr[u + 1]):
                    count[indices[k]] += 1
        for t in range(size):
            w = members[t]
            for k in range(indptr[w], indptr[w + 1]):
                count[indices[k]] -= 1
        if size > best:
            best = size
    return best


@njit(cache=True, nogil=True)
def kcore_keep(p, q, n):
    """The vertices that can belong to a clique at least as large as the greedy one: core number >= its size - 1."""
    ones = np.ones(len(p))
    indptr, indices, _ = symmetric_graph(p, q, ones, n, np.zeros(1, np.int64))
    core = core_numbers(indptr, indices)
    best = heuristic_clique_size(indptr, indices, core)
    return core >= best - 1


def cache_is_cold() -> bool:
    """Whether numba's on-disk cache holds no up-to-date code for any kernel (a fresh install, another
    numba, or this file changed: each invalidates them all), so the first search compiles them."""
    for obj in list(globals().values()):
        if isinstance(obj, Dispatcher):
            try:
                if obj._cache._cache_file._load_index():  # empty when missing, from another numba, or stale
                    return False
            except (AttributeError, OSError, EOFError, ValueError):  # numba's internals moved: say nothing
                return False
    return True


if cache_is_cold():
    print(COLD_CACHE_NOTICE, file=sys.stderr, flush=True)
