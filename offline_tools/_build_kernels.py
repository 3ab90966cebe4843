"""Compiled inner loops of the build (candidates and connectivity), with numba.

Import it through :func:`offline_tools.numba_guard.import_compiled`: every kernel has an explicit
signature, so it is compiled (or loaded from numba's on-disk cache) while this module is imported,
and that must happen under the compile lock (two processes writing one numba cache at once corrupt it).

Each kernel repeats, operation for operation and in the same order, the numpy expressions it
replaces (no fast-math, so no reassociation or fused multiply-add): its results are the same bits,
only without the dozens of temporary arrays of a full library that made the numpy versions slow.
"""

from __future__ import annotations

import numpy as np
from numba import njit


# ------------------------------------------------------------------------------ candidates
@njit("void(float64[:], float64[:], float64[:], int64[:], int64, float64, float64[:])", cache=True, nogil=True)
def normalized_scores(numerator, sums, squares, clip_end, n, norm, out):  # pragma: no cover - compiled
    """Pearson correlation at every position whose window of ``n`` fits inside its clip (else left as is).

    ``out[p] = clip(numerator[p] / (norm * sqrt(var_p)), -1, 1)``, 0 where the window is flat; the
    expressions of the former numpy code, position by position.
    """
    flat_limit = 1e-9 * max(n, 1)
    for p in range(len(out)):
        if p + n > clip_end[p]:
            continue
        s1 = sums[p + n] - sums[p]
        variance = max(squares[p + n] - squares[p] - s1 * s1 / n, 0.0)
        denominator = norm * np.sqrt(variance)
        if denominator <= flat_limit:
            out[p] = 0.0
        else:
            out[p] = min(max(numerator[p] / denominator, -1.0), 1.0)


@njit("int64(float64[:, :], float64, float64[:], int64[:])", cache=True, nogil=True)
def best_over_scales(scores, threshold, top, which):  # pragma: no cover - compiled
    """Per position the best score over the scales (``top``) and its first scale (``which``).

    Returns the number of (scale, position) scores at or above ``threshold``.
    """
    above = 0
    for p in range(scores.shape[1]):
        best = scores[0, p]
        arg = 0
        for s in range(scores.shape[0]):
            value = scores[s, p]
            if value >= threshold:
                above += 1
            if value > best:
                best = value
                arg = s
        top[p] = best
        which[p] = arg
    return above


@njit("int64[:](float64[:], int64)", cache=True, nogil=True)
def local_maxima(score, radius):  # pragma: no cover - compiled
    """Finite positions holding the best score within ``radius`` (the first of equal ones)."""
    n = len(score)
    keep = np.empty(n, dtype=np.int64)
    count = 0
    for p in range(n):
        value = score[p]
        if not np.isfinite(value):
            continue
        peak = True
        for q in range(max(p - radius, 0), p):  # strictly better than everything before
            if score[q] >= value:
                peak = False
                break
        if peak:
            for q in range(p + 1, min(p + radius + 1, n)):  # and at least as good as everything after
                if score[q] > value:
                    peak = False
                    break
        if peak:
            keep[count] = p
            count += 1
    return keep[:count].copy()


# ---------------------------------------------------------------------------- connectivity
@njit(cache=True, inline="always")
def _qrot(w, ux, uy, uz, vx, vy, vz):  # pragma: no cover - compiled
    """``quaternions.qrot``: v + w t + u x t with t = 2 (u x v), as numpy's cross computes it."""
    tx = 2.0 * (uy * vz - uz * vy)
    ty = 2.0 * (uz * vx - ux * vz)
    tz = 2.0 * (ux * vy - uy * vx)
    return (vx + w * tx + (uy * tz - uz * ty), vy + w * ty + (uz * tx - ux * tz), vz + w * tz + (ux * ty - uy * tx))


@njit("void(float64[:, :, :, :], float64[:, :, :], float64[:, :], int64[:], float64[:, :], float64[:, :], "
      "float64[:], float64, float64, float64, float32[:, :], float32[:, :])", cache=True, nogil=True)
def junction_rows(rotations, root, offsets, parents, unturn_end, unturn_start, velocity_scale, height,
                  velocity_factor, root_joints, out_end, out_start):  # pragma: no cover - compiled
    """Forward kinematics of 4 frames per candidate and its end and start junction features.

    Parameters (n candidates, K joints)
    ----------
    rotations : (n, 4, K, 4)
        Local rotations at frames last-1, last, first, first+1.
    root : (n, 4, 3)
        Root positions at those frames.
    offsets, parents : (K, 3), (K,)
        The database skeleton's joints eq. 1 counts.
    unturn_end, unturn_start : (n, 4)
        The rotation removing the root's heading at the last and at the first frame.
    velocity_scale : (n,)
        fps x time scale (source velocity to music-time velocity).
    height, velocity_factor, root_joints : float
        Figure height, velocity_weight / height, sqrt(K).
    out_end, out_start : (n, 6K) float32
        Written: posture then velocity per joint, as in ``connectivity.junction_features``.
    """
    n, _, joints, _ = rotations.shape
    pos = np.empty((4, joints, 3))
    wq = np.empty((joints, 4))
    for i in range(n):
        for f in range(4):
            for j in range(joints):
                local = rotations[i, f, j]
                lw, lx, ly, lz = local[0], local[1], local[2], local[3]
                p = parents[j]
                if p < 0:
                    wq[j, 0], wq[j, 1], wq[j, 2], wq[j, 3] = lw, lx, ly, lz
                    pos[f, j, 0], pos[f, j, 1], pos[f, j, 2] = root[i, f, 0], root[i, f, 1], root[i, f, 2]
                    continue
                pw, px, py, pz = wq[p, 0], wq[p, 1], wq[p, 2], wq[p, 3]
                wq[j, 0] = pw * lw - px * lx - py * ly - pz * lz
                wq[j, 1] = pw * lx + px * lw + py * lz - pz * ly
                wq[j, 2] = pw * ly - px * lz + py * lw + pz * lx
                wq[j, 3] = pw * lz + px * ly - py * lx + pz * lw
                ox, oy, oz = offsets[j, 0], offsets[j, 1], offsets[j, 2]
                cx, cy, cz = py * oz - pz * oy, pz * ox - px * oz, px * oy - py * ox
                pos[f, j, 0] = pos[f, p, 0] + ox + 2 * (pw * cx + py * cz - pz * cy)
                pos[f, j, 1] = pos[f, p, 1] + oy + 2 * (pw * cy + pz * cx - px * cz)
                pos[f, j, 2] = pos[f, p, 2] + oz + 2 * (pw * cz + px * cy - py * cx)
        for side in range(2):
            here = 1 if side == 0 else 2
            q = unturn_end[i] if side == 0 else unturn_start[i]
            out = out_end if side == 0 else out_start
            w, ux, uy, uz = q[0], q[1], q[2], q[3]
            for j in range(joints):
                # posture: root-relative on the floor, height kept, heading removed
                vx = pos[here, j, 0] - pos[here, 0, 0]
                vy = pos[here, j, 1]
                vz = pos[here, j, 2] - pos[here, 0, 2]
                rx, ry, rz = _qrot(w, ux, uy, uz, vx, vy, vz)
                out[i, 3 * j] = np.float32(rx / height / root_joints)
                out[i, 3 * j + 1] = np.float32(ry / height / root_joints)
                out[i, 3 * j + 2] = np.float32(rz / height / root_joints)
                # velocity: end from the frame before the last; start mirrored from the frame after the first
                if side == 0:
                    dx = pos[1, j, 0] - pos[0, j, 0]
                    dy = pos[1, j, 1] - pos[0, j, 1]
                    dz = pos[1, j, 2] - pos[0, j, 2]
                else:
                    dx = pos[2, j, 0] - (pos[2, j, 0] - (pos[3, j, 0] - pos[2, j, 0]))
                    dy = pos[2, j, 1] - (pos[2, j, 1] - (pos[3, j, 1] - pos[2, j, 1]))
                    dz = pos[2, j, 2] - (pos[2, j, 2] - (pos[3, j, 2] - pos[2, j, 2]))
                k = velocity_scale[i]
                rx, ry, rz = _qrot(w, ux, uy, uz, dx * k, dy * k, dz * k)
                base = 3 * joints + 3 * j
                out[i, base] = np.float32(rx * velocity_factor / root_joints)
                out[i, base + 1] = np.float32(ry * velocity_factor / root_joints)
                out[i, base + 2] = np.float32(rz * velocity_factor / root_joints)


@njit("float32(float32[:], int64)", cache=True, nogil=True)
def _kth_smallest(values, k):  # pragma: no cover - compiled
    """The k-th smallest of ``values`` (0-based; Hoare's selection, reorders ``values``).

    Written out rather than ``np.partition``, whose generic code took numba 14 s to compile.
    """
    lo, hi = 0, len(values) - 1
    while lo < hi:
        pivot = values[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while values[i] < pivot:
                i += 1
            while values[j] > pivot:
                j -= 1
            if i <= j:
                values[i], values[j] = values[j], values[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return values[k]
    return values[k]


@njit("int64[:](float32[:, :], float32[:], float32[:], float32, int64, int64[:, :], float32[:, :], uint8[:])",
      cache=True, nogil=True)
def cheapest_under(products, a_norms, b_norms, threshold, limit, cols, costs, fallback):  # pragma: no cover
    """Per row of a cost block, the columns under ``threshold`` (at most ``limit``, cheapest first, ties
    by column), else the row's cheapest, marked in ``fallback``.

    The cost is ``sqrt(max(|a|^2 + |b|^2 - 2 a.b, 0))`` in float32 from the matrix product
    ``products`` ``(rows, C)`` and the squared norms (``connectivity.pairwise_costs``'s arithmetic).
    ``cols`` and ``costs`` ``(rows, limit)`` are filled from the left; returns the count per row.
    """
    rows, width = products.shape
    counts = np.zeros(rows, dtype=np.int64)
    two = np.float32(2.0)
    zero = np.float32(0.0)
    row_cost = np.empty(width, dtype=np.float32)
    under = np.empty(width, dtype=np.int64)
    best = np.empty(limit, dtype=np.int64)
    scratch = np.empty(width, dtype=np.float32)
    for r in range(rows):
        found = 0
        nearest = 0
        for c in range(width):
            value = np.sqrt(max(a_norms[r] + b_norms[c] - two * products[r, c], zero))
            row_cost[c] = value
            if value < row_cost[nearest]:
                nearest = c
            if value < threshold:
                under[found] = c
                found += 1
        if found == 0:
            cols[r, 0] = nearest
            costs[r, 0] = row_cost[nearest]
            fallback[r] = 1
            counts[r] = 1
            continue
        fallback[r] = 0
        picked = under[:found]
        if found > limit:  # only the limit cheapest are sorted: those under the limit-th cost, then its ties
            for k in range(found):
                scratch[k] = row_cost[under[k]]
            kth = _kth_smallest(scratch[:found], limit - 1)
            chosen = 0
            for k in range(found):
                if row_cost[under[k]] < kth:
                    best[chosen] = under[k]
                    chosen += 1
            for k in range(found):  # in column order, where a stable sort of them all puts them
                if chosen < limit and row_cost[under[k]] == kth:
                    best[chosen] = under[k]
                    chosen += 1
            picked = best[:chosen]
            found = chosen
        # insertion sort by (cost, column): at most `limit` entries, and what a stable sort by cost gives
        for k in range(1, found):
            col = picked[k]
            value = row_cost[col]
            m = k - 1
            while m >= 0 and (row_cost[picked[m]] > value or (row_cost[picked[m]] == value and picked[m] > col)):
                picked[m + 1] = picked[m]
                m -= 1
            picked[m + 1] = col
        for k in range(found):
            cols[r, k] = picked[k]
            costs[r, k] = row_cost[picked[k]]
        counts[r] = found
    return counts
