"""Compiled (numba) kernels: LiDAR -> sparse depth image, plain ROE, PNG-16 rows, held-out errors.

Public functions:

* :func:`sparse_depth_kernel` -- world points of one camera -> sorted occupied pixels and float32 depths.
* :func:`roe_plain_kernel`, :func:`wmedian_kernel` -- exact plain ROE by anchor descent and the lower
  weighted median by selection (labelgen.align's fast path; its numpy functions are the reference).
* :func:`png16_paeth_rows`, :func:`png16_paeth_depth` -- Paeth-filtered scanlines of a 16-bit grey PNG
  (labelgen.manifests.codec's PNG writer), the latter quantising ``round(d * 256)`` on the way.
* :func:`holdout_errors` -- ``abs_rel`` / ``delta1`` of a line on the held-out half of a split fit
  (labelgen.filters.metrics), with numpy's pairwise sum.
* :func:`resize_area_u8` -- a grey uint8 image shrunk by area interpolation, bitwise what
  ``cv2.resize(..., interpolation=cv2.INTER_AREA)`` gives, at about half its single-thread time
  (the sharpness metric's resize to 512 px).

The LiDAR kernel:

This is the fast path of :func:`labelgen.geometry.lidar_depth_sparse`; the numpy implementation
(:func:`labelgen.geometry.lidar_depth_sparse_numpy`) is its reference, and the two give identical
pixels and depths (``tests/test_geometry.py``). For that, the kernel evaluates every expression in
the same order as the reference: ``X = ((R00 x + R01 y) + R02 z) + t0``, the distortion polynomial
exactly as :func:`labelgen.geometry.distort_normalized` writes it, ``u = (fx x + s y) + cx``. numba
without ``fastmath`` does not contract ``a * b + c`` into an FMA and does not reassociate, so both
sides round identically.

Why one fused kernel: with numpy, every stage is a pass over memory plus a call overhead, and the
see-through rule gathers a 7x7 window per occupied pixel from a dense image (1.3 ms of 2.4 ms for six
nuScenes cameras). Here each point is read once, with the divisions skipped for points that cannot
land in the image (a conservative bound test first); the z-buffer is a two-pass counting sort by
column then row (O(n + width + height), no comparison sort); and the see-through rule slides a ring
of ``window_px`` dense rows (~50 KB, cache-resident) down the image with a running vertical minimum,
so a pixel's window costs <= 8 loads (:func:`_see_through_keep`). Six 1600x900 nuScenes cameras:
projection 0.35 ms, z-buffer 0.12 ms, see-through 0.26 ms (``bench/bench_projection.py``).

Thread safety: every buffer is allocated inside the call (no global scratch), and the kernel runs
without the GIL (``nogil=True``), so the pipeline's threads project cameras in parallel. It is compiled
on first use and cached on disk (``cache=True``): the one-off compile takes a few seconds per install.
"""

# ruff: noqa: E741  (d = model depth, l = LiDAR depth in the ROE kernels, as in labelgen.align)

from __future__ import annotations

import functools
import math

import numba
import numpy as np

__all__ = [
    "sparse_depth_kernel",
    "roe_plain_kernel",
    "wmedian_kernel",
    "png16_paeth_rows",
    "png16_paeth_depth",
    "holdout_errors",
    "resize_area_u8",
]


@numba.njit(cache=True, nogil=True)
def _project(P, T, fx, skew, cx, fy, cy, width, height, min_depth, dist, has_dist, max_radius):
    """Kept points' pixel column, row (int32) and float32 depth, in input order; and the count of
    in-image points whose depth rounds to 0 in float32."""
    n = P.shape[0]
    r00, r01, r02, t0 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    r10, r11, r12, t1 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    r20, r21, r22, t2 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    fw = float(width)
    fh = float(height)
    # Pre-filter before the divisions (the costliest step; ~3/4 of the points in front of a camera
    # fall outside its image): a point can only be kept if its normalised x = X/Z and y = Y/Z lie in
    # [xlo, xhi] x [ylo, yhi], the image's footprint (pinhole) or the max-radius square (distorted),
    # widened by 1e-6, far beyond any rounding, so the exact test below alone decides.
    xlo, xhi, ylo, yhi = -np.inf, np.inf, -np.inf, np.inf
    if has_dist:
        xlo, xhi, ylo, yhi = -max_radius, max_radius, -max_radius, max_radius
    elif fx > 0.0 and fy > 0.0:
        ylo, yhi = -cy / fy, (fh - cy) / fy
        if skew == 0.0:
            xlo, xhi = -cx / fx, (fw - cx) / fx
    slack_x = 1e-6 * (1.0 + max(abs(xlo), abs(xhi)))  # inf bounds stay inf (no filter on that axis)
    slack_y = 1e-6 * (1.0 + max(abs(ylo), abs(yhi)))
    xlo -= slack_x
    xhi += slack_x
    ylo -= slack_y
    yhi += slack_y
    col = np.empty(n, np.int32)
    row = np.empty(n, np.int32)
    dep = np.empty(n, np.float32)
    m = 0
    n_nonpositive = 0
    for i in range(n):
        px = P[i, 0]
        py = P[i, 1]
        pz = P[i, 2]
        Z = r20 * px + r21 * py + r22 * pz + t2  # left to right, like the reference's in-place adds
        if not Z > min_depth:  # also drops NaN
            continue
        zpos = Z > 0.0  # the bounds scale by Z; Z <= 0 passes only with min_depth < 0 (then no filter)
        X = r00 * px + r01 * py + r02 * pz + t0
        if zpos and (X < xlo * Z or X > xhi * Z):  # the x bound rejects most (wide, short images)
            continue
        Y = r10 * px + r11 * py + r12 * pz + t1
        if zpos and (Y < ylo * Z or Y > yhi * Z):
            continue
        x = X / Z
        y = Y / Z
        if has_dist:
            # The polynomial folds back outside the calibrated field of view (see _max_valid_radius).
            if not math.hypot(x, y) <= max_radius:
                continue
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x = xd
            y = yd
        u = fx * x
        if skew != 0.0:
            u += skew * y
        u += cx
        v = fy * y + cy
        if u >= 0.0 and u < fw and v >= 0.0 and v < fh:
            z32 = np.float32(Z)
            if not z32 > 0:  # Z underflowed float32 (only with min_depth <= 0): the caller raises
                n_nonpositive += 1
                continue
            col[m] = np.int32(math.floor(u))
            row[m] = np.int32(math.floor(v))
            dep[m] = z32
            m += 1

    return col[:m], row[:m], dep[:m], n_nonpositive


@numba.njit(cache=True, nogil=True)
def _zbuffer(col, row, dep, width, height):
    """Occupied pixels sorted by flat index: (lin int64, depth float32, column int32, row_start),
    the nearest return per pixel; row_start (height + 1) is CSR: row r is row_start[r]:row_start[r+1].

    A stable counting sort by column, then by row, orders the points by (row, col) in
    O(n + width + height), without a comparison sort."""
    m = len(col)
    cnt_c = np.zeros(width + 1, np.int64)
    for k in range(m):
        cnt_c[col[k] + 1] += 1
    for c in range(width):
        cnt_c[c + 1] += cnt_c[c]
    by_col = np.empty(m, np.int32)
    for k in range(m):
        c = col[k]
        by_col[cnt_c[c]] = k
        cnt_c[c] += 1
    cnt_r = np.zeros(height + 1, np.int64)
    for k in range(m):
        cnt_r[row[k] + 1] += 1
    for r in range(height):
        cnt_r[r + 1] += cnt_r[r]
    order = np.empty(m, np.int32)
    for j in range(m):
        k = by_col[j]
        r = row[k]
        order[cnt_r[r]] = k
        cnt_r[r] += 1
    # Runs of one pixel are now adjacent; the nearest return (float32 minimum) wins. Rows and
    # columns are kept alongside the flat index (an int64 division per pixel costs ~40 cycles).
    lin = np.empty(m, np.int64)
    d = np.empty(m, np.float32)
    ucol = np.empty(m, np.int32)
    row_start = np.zeros(height + 1, np.int64)  # CSR: the pixels of row r are row_start[r]:row_start[r+1]
    n_px = 0
    last = np.int64(-1)
    for j in range(m):
        k = order[j]
        li = np.int64(row[k]) * width + col[k]
        if li == last:
            if dep[k] < d[n_px - 1]:
                d[n_px - 1] = dep[k]
        else:
            lin[n_px] = li
            d[n_px] = dep[k]
            ucol[n_px] = col[k]
            row_start[row[k] + 1] = n_px + 1
            n_px += 1
            last = li
    for r in range(height):  # rows without pixels end where the previous row ended
        if row_start[r + 1] < row_start[r]:
            row_start[r + 1] = row_start[r]

    return lin[:n_px], d[:n_px], ucol[:n_px], row_start


@numba.njit(cache=True, nogil=True)
def _see_through_keep(d, ucol, row_start, width, height, window_px, rel, abs_m):
    """Boolean mask over the sorted occupied pixels (depths ``d``, columns ``ucol``, CSR
    ``row_start``) of those kept by the see-through rule, and their count.

    Window offsets as cv2's default anchor: -(k//2) .. k-1-k//2, clipped to the image. Image row rr
    lives in slot rr % window_px of a ring of dense rows (+inf = no pixel) while rows r-lo..r+hi are
    needed, and vmin[c] is the minimum of the ring's rows at column c (the window's vertical
    minimum). A row entering the ring lowers vmin at its pixels' columns; a row leaving it has vmin
    recomputed at its pixels' columns from the ring (min is exact, so vmin is always the exact
    minimum). A pixel's nearest depth is then the minimum of <= 8 contiguous vmin entries: vmin is
    padded with +inf columns and never sees rows outside the image, so clipping the window at the
    image borders costs nothing (+inf never wins a minimum). All of it (~50 KB for 7 x 1600) stays in
    cache. Measured alternatives: a two-pointer sweep over the sorted pixels (~4x slower: ~700 of 900
    nuScenes rows hold ~5 pixels each, and its loop exits mispredict) and 7x7 loads per pixel from the
    ring (~2x slower).
    """
    n_px = len(d)
    lo_off = window_px // 2
    hi_off = window_px - 1 - lo_off
    inf32 = np.float32(np.inf)
    pad = 8 if window_px <= 8 else window_px  # +inf columns each side: every lane read is in the row
    bw = width + 2 * pad
    ring = np.full(window_px * bw, inf32, np.float32)
    vmin = np.full(bw, inf32, np.float32)
    keep = np.empty(n_px, np.bool_)
    n_keep = 0
    next_row = 0  # the next image row to load into the ring (rows >= height load nothing)
    next_slot = 0  # next_row % window_px, kept incrementally (a division costs ~40 cycles)
    for r in range(height):
        s0 = row_start[r]
        s1 = row_start[r + 1]
        if s0 == s1:
            continue
        while next_row <= r + hi_off:
            slot = next_slot * bw + pad
            old = next_row - window_px  # the row this slot held leaves the window
            if old >= 0 and old < height:
                for q in range(row_start[old], row_start[old + 1]):
                    c = ucol[q]
                    ring[slot + c] = inf32
                    v = inf32
                    for w in range(window_px):
                        x = ring[w * bw + pad + c]
                        if x < v:
                            v = x
                    vmin[pad + c] = v
            if next_row < height:
                for q in range(row_start[next_row], row_start[next_row + 1]):
                    c = ucol[q]
                    x = d[q]
                    ring[slot + c] = x
                    if x < vmin[pad + c]:
                        vmin[pad + c] = x
            next_row += 1
            next_slot += 1
            if next_slot == window_px:
                next_slot = 0
        for i in range(s0, s1):
            b = ucol[i] + pad - lo_off  # vmin[b + k] is column c - lo + k
            di = d[i]
            if window_px <= 8:
                # independent loads, one branch-free reduction tree; the window_px test is the same
                # for every pixel, so its branches predict perfectly
                nearest = min(min(di, vmin[b]), vmin[b + 1])
                if window_px > 2:
                    nearest = min(nearest, vmin[b + 2])
                if window_px > 3:
                    nearest = min(nearest, vmin[b + 3])
                if window_px > 4:
                    m2 = vmin[b + 4]
                    if window_px > 5:
                        m2 = min(m2, vmin[b + 5])
                    if window_px > 6:
                        m2 = min(m2, vmin[b + 6])
                    if window_px > 7:
                        m2 = min(m2, vmin[b + 7])
                    nearest = min(nearest, m2)
            else:  # large windows (not a default): a plain loop
                nearest = di
                for k in range(window_px):
                    if vmin[b + k] < nearest:
                        nearest = vmin[b + k]
            margin = rel * nearest  # float32 arithmetic throughout, as the reference
            if abs_m > margin:
                margin = abs_m
            drop = (di - nearest) > margin
            keep[i] = not drop
            if not drop:
                n_keep += 1
    return keep, n_keep


@numba.njit(cache=True, nogil=True)
def _sparse_depth(
    P, T, fx, skew, cx, fy, cy, width, height, min_depth, dist, has_dist, max_radius, window_px, rel, abs_m
):
    col, row, dep, n_nonpositive = _project(
        P, T, fx, skew, cx, fy, cy, width, height, min_depth, dist, has_dist, max_radius
    )
    lin, d, ucol, row_start = _zbuffer(col, row, dep, width, height)
    n_px = len(lin)
    if window_px <= 1 or n_px == 0:
        return lin.copy(), d.copy(), n_nonpositive
    keep, n_keep = _see_through_keep(d, ucol, row_start, width, height, window_px, rel, abs_m)
    out_lin = np.empty(n_keep, np.int64)
    out_d = np.empty(n_keep, np.float32)
    j = 0
    for i in range(n_px):
        if keep[i]:
            out_lin[j] = lin[i]
            out_d[j] = d[i]
            j += 1
    return out_lin, out_d, n_nonpositive


def sparse_depth_kernel(
    points_world: np.ndarray,
    T_cam_world: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    distortion: np.ndarray | None,
    max_radius: float,
    min_depth_m: float,
    window_px: int,
    rel: float,
    abs_m: float,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Occupied pixels of one camera's LiDAR depth image.

    ``points_world`` (N, 3) float64 C-contiguous; ``T_cam_world`` 4x4 float64; ``distortion`` the five
    OpenCV coefficients (k1, k2, p1, p2, k3) or None; ``max_radius`` the normalised-radius guard of
    distorted cameras (ignored without distortion). Returns ``(lin, depth, n_nonpositive)``: sorted
    int64 flat indices ``row * width + col``, float32 depths, and the number of in-image points whose
    depth rounds to 0 in float32 (the caller treats > 0 as an error, as the numpy z-buffer does).
    """
    P = np.ascontiguousarray(points_world, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points_world must be (N, 3), got shape {P.shape}")
    T = np.ascontiguousarray(T_cam_world, dtype=np.float64)
    has_dist = distortion is not None and bool(np.any(np.asarray(distortion)))
    dist = np.zeros(5)
    if has_dist:
        flat = np.asarray(distortion, dtype=np.float64).ravel()[:5]
        dist[: len(flat)] = flat
    return _sparse_depth(
        P,
        T,
        float(K[0, 0]),
        float(K[0, 1]),
        float(K[0, 2]),
        float(K[1, 1]),
        float(K[1, 2]),
        int(width),
        int(height),
        float(min_depth_m),
        dist,
        has_dist,
        float(max_radius),
        int(window_px),
        np.float32(rel),
        np.float32(abs_m),
    )


# --------------------------------------------------------------------------------------------------
# plain ROE (labelgen.align): weighted median by selection and the exact anchor descent
#
# These mirror labelgen.align's numpy reference (_wmedian_index_numpy, _roe_plain_numpy) step by step:
# every per-point expression is the same float64 expression in the same order (so per-point values
# are bitwise equal), and every decision is the same test. What differs is only the order in which
# sums are accumulated (sequential here, pairwise or sorted-order cumsums in numpy), i.e. rounding at
# the 1e-16 relative level; tests/test_cost_align.py compares the two on real and synthetic problems.


@numba.njit(inline="always")
def _key_less(x, i, j):
    """(x[i], i) < (x[j], j): value order, ties by index (what a stable argsort gives)."""
    return x[i] < x[j] or (x[i] == x[j] and i < j)


@numba.njit(cache=True, nogil=True)
def _select_range(x, w, idx, lo, hi, acc, half):
    """The first element of ``idx[lo:hi + 1]`` in (value, index) order at which ``acc`` (the weight of
    everything before the range) plus the weights so far reaches ``half``; the last one if none does.
    Quickselect with a median-of-3 pivot moved to ``idx[hi]``, carrying the weight left of the range:
    expected O(N); after ``~2 log2 N`` rounds the rest is sorted outright (worst case O(N log N))."""
    rounds = 8
    m = hi - lo + 1
    while m > 1:
        rounds += 2
        m >>= 1
    while hi - lo > 16 and rounds > 0:
        rounds -= 1
        mid = (lo + hi) >> 1
        a = idx[lo]
        b = idx[mid]
        c = idx[hi]
        if _key_less(x, b, a):
            a, b = b, a
        if _key_less(x, c, b):
            b = c
            if _key_less(x, b, a):
                b = a
        if b == idx[lo]:
            idx[lo] = idx[hi]
        elif b == idx[mid]:
            idx[mid] = idx[hi]
        idx[hi] = b
        p = b
        store = lo
        wl = 0.0
        for k in range(lo, hi):
            e = idx[k]
            if _key_less(x, e, p):
                idx[k] = idx[store]
                idx[store] = e
                wl += w[e]
                store += 1
        idx[hi] = idx[store]
        idx[store] = p
        if acc + wl >= half:
            if store == lo:
                return p
            hi = store - 1
        else:
            acc += wl
            if acc + w[p] >= half or store == hi:
                return p
            acc += w[p]
            lo = store + 1
    # the last range: sorted by key (indices ascending, then a stable sort by value), then scanned
    sub = np.sort(idx[lo : hi + 1])
    order = np.argsort(x[sub], kind="mergesort")
    for k in range(order.size):
        e = sub[order[k]]
        acc += w[e]
        if acc >= half:
            return e
    return sub[order[order.size - 1]]


@numba.njit(cache=True, nogil=True)
def _wmedian_quickselect(x, w, idx):
    n = x.size
    total = 0.0
    for i in range(n):
        idx[i] = i
        total += w[i]
    return _select_range(x, w, idx, 0, n - 1, 0.0, 0.5 * total)


@numba.njit(cache=True, nogil=True)
def _wmedian_select(x, w, idx):
    """Index ``k`` of the lower weighted median of ``x`` (weights ``w >= 0``): the first element in
    (value, index) order whose cumulative weight reaches half the total. ``idx`` is an int64 scratch
    buffer of at least ``x.size`` entries.

    Above 512 points the median is bracketed first: 64 strided samples sorted by key give two keys
    around the sample's 30 % and 70 % weight quantiles; one pass adds up the weight below the lower
    key and collects the points between the two (~40 % of them); if the half-weight point falls
    between, only those are selected from (:func:`_select_range`), else (an unlucky sample; it can
    not be wrong, only slower) all points are. Below 512 points, selection from all of them."""
    n = x.size
    if n <= 512:
        return _wmedian_quickselect(x, w, idx)
    m = 64
    step = n // m
    samp = np.empty(m, np.int64)
    for k in range(m):
        samp[k] = k * step
    order = np.argsort(x[samp], kind="mergesort")  # samples in key order (their indices ascend)
    cs = np.empty(m)
    acc = 0.0
    for k in range(m):
        acc += w[samp[order[k]]]
        cs[k] = acc
    if not acc > 0:
        return _wmedian_quickselect(x, w, idx)
    klo = 0
    while klo < m - 1 and cs[klo] < 0.30 * acc:
        klo += 1
    khi = klo
    while khi < m - 1 and cs[khi] < 0.70 * acc:
        khi += 1
    lo = samp[order[klo]]
    hi = samp[order[khi]]
    xlo = x[lo]
    xhi = x[hi]
    w_below = 0.0
    w_in = 0.0
    total = 0.0
    cnt = 0
    for i in range(n):
        xi = x[i]
        wi = w[i]
        total += wi
        if xi < xlo or (xi == xlo and i < lo):
            w_below += wi
        elif xi < xhi or (xi == xhi and i <= hi):
            idx[cnt] = i
            cnt += 1
            w_in += wi
    half = 0.5 * total
    if not (w_below < half and half <= w_below + w_in):
        return _wmedian_quickselect(x, w, idx)
    return _select_range(x, w, idx, 0, cnt - 1, w_below, half)


@numba.njit(cache=True, nogil=True)
def _roe_objective(s, t, d, l, w):
    f = 0.0
    for i in range(d.size):
        f += w[i] * abs(s * d[i] + t - l[i])
    return f


@numba.njit(cache=True, nogil=True)
def _vertex_descent(d, l, w, s, t, zero_rel, descent_rel):
    """labelgen.align._vertex_descent: -1 when (s, t) is optimal, else the point to rotate about."""
    n = d.size
    A = 0.0
    B = 0.0
    ref = 0.0
    nz = 0
    on = np.zeros(n, np.bool_)
    best_abs = np.inf
    best_i = 0
    for i in range(n):
        sd = s * d[i]
        rho = sd + t - l[i]
        tol = zero_rel * (abs(sd) + abs(t) + abs(l[i]))
        ref += w[i] * (abs(d[i]) + 1.0)
        if abs(rho) < best_abs:
            best_abs = abs(rho)
            best_i = i
        if abs(rho) <= tol:
            on[i] = True
            nz += 1
        else:
            sg = (1.0 if rho > 0 else -1.0) * w[i]
            A += sg * d[i]
            B += sg
    if nz == 0:
        if abs(A) <= descent_rel * ref and abs(B) <= descent_rel * ref:
            return -1
        return best_i
    zi = np.empty(nz, np.int64)
    k = 0
    for i in range(n):
        if on[i]:
            zi[k] = i
            k += 1
    order = np.argsort(d[zi], kind="mergesort")
    cw = np.empty(nz)
    cwd = np.empty(nz)
    acc_w = 0.0
    acc_wd = 0.0
    for k in range(nz):
        i = zi[order[k]]
        acc_w += w[i]
        acc_wd += w[i] * d[i]
        cw[k] = acc_w
        cwd[k] = acc_wd
    W = cw[nz - 1]
    WD = cwd[nz - 1]
    best_p = np.inf
    jp = 0
    best_m = np.inf
    jm = 0
    for k in range(nz):
        dz = d[zi[order[k]]]
        h = dz * cw[k] - cwd[k] + (WD - cwd[k]) - dz * (W - cw[k])
        lin = A - B * dz
        dp = lin + h
        dm = -lin + h
        if dp < best_p:
            best_p = dp
            jp = k
        if dm < best_m:
            best_m = dm
            jm = k
    worst = min(best_p, best_m, W - abs(B))
    if worst >= -descent_rel * ref:
        return -1
    j = jp if best_p <= best_m else jm
    return zi[order[j]]


@numba.njit(cache=True, nogil=True)
def roe_plain_kernel(d, l, w, zero_rel, descent_rel, s_start):
    """Exact plain ROE by anchor descent (labelgen.align._roe_plain); returns ``(s, t, iterations)``.

    ``d``, ``l``, ``w``: float64 1-D, finite, ``w > 0``, ``d`` not constant. ``s_start``: NaN for the
    reference's start (the scale-only fit), else the starting scale (a warm start: the same optimum,
    fewer steps)."""
    n = d.size
    idx = np.empty(n, np.int64)
    q = np.empty(n)
    c = np.empty(n)
    r = np.empty(n)
    any_c = False
    for i in range(n):
        q[i] = l[i] / d[i] if d[i] != 0 else 0.0
        c[i] = w[i] * abs(d[i])
        if c[i] > 0:
            any_c = True
    if s_start == s_start:
        s0 = s_start
    else:
        s0 = q[_wmedian_select(q, c, idx)] if any_c else 1.0
    for i in range(n):
        r[i] = l[i] - s0 * d[i]
    anchor = _wmedian_select(r, w, idx)
    best_f = np.inf
    best_s = s0
    best_t = r[anchor]
    it = 0
    for it in range(1, n + 2):
        # rotation about the anchor: weighted median of the slopes through it
        dm = d[anchor]
        lm = l[anchor]
        for i in range(n):
            a = d[i] - dm
            b = l[i] - lm
            c[i] = w[i] * abs(a)
            q[i] = b / a if a != 0 else 0.0
        s = q[_wmedian_select(q, c, idx)]
        t = lm - s * dm
        f = _roe_objective(s, t, d, l, w)
        if not f < best_f:
            break
        best_f = f
        best_s = s
        best_t = t
        if f <= 0.0:
            break
        for i in range(n):
            r[i] = l[i] - s * d[i]
        m2 = _wmedian_select(r, w, idx)
        f2 = _roe_objective(s, r[m2], d, l, w)
        if f2 < f * (1.0 - 1e-13):
            anchor = m2
            continue
        j = _vertex_descent(d, l, w, s, t, zero_rel, descent_rel)
        if j < 0:
            return best_s, best_t, it
        anchor = j
    return best_s, best_t, it


@numba.njit(cache=True, nogil=True)
def wmedian_kernel(x, w):
    """Index of the lower weighted median of ``x`` (float64, weights >= 0): :func:`_wmedian_select`."""
    return _wmedian_select(x, w, np.empty(x.size, np.int64))


# --------------------------------------------------------------------------------------------------
# PNG-16 rows with the Paeth filter (labelgen.manifests.codec's fast PNG writer)


@numba.njit(inline="always")
def _paeth(a, b, c):
    p = a + b - c
    pa = abs(p - a)
    pb = abs(p - b)
    pc = abs(p - c)
    return a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)


@numba.njit(inline="always")
def _paeth_row(cur, up, out_row, w):
    """Filter type 4 over one row of big-endian 16-bit samples (``up`` the previous row, zeros for the first)."""
    out_row[0] = 4
    v = cur[0]
    b = up[0]
    out_row[1] = ((v >> 8) - _paeth(0, b >> 8, 0)) & 255
    out_row[2] = ((v & 255) - _paeth(0, b & 255, 0)) & 255
    for x in range(1, w):
        v = cur[x]
        a = cur[x - 1]
        b = up[x]
        c = up[x - 1]
        out_row[1 + 2 * x] = ((v >> 8) - _paeth(a >> 8, b >> 8, c >> 8)) & 255
        out_row[2 + 2 * x] = ((v & 255) - _paeth(a & 255, b & 255, c & 255)) & 255


@numba.njit(cache=True, nogil=True)
def png16_paeth_rows(q):
    """(H, W) uint16 -> the (H, 1 + 2 W) uint8 filtered scanlines of a 16-bit grey PNG: each row is
    filter type 4 (Paeth, PNG spec 9.4) over the big-endian bytes (bytes per pixel 2: the predictor
    of a pixel's high byte uses the high bytes of its left, upper and upper-left neighbours, the low
    byte the low bytes), what any PNG decoder undoes exactly."""
    h, w = q.shape
    out = np.empty((h, 1 + 2 * w), np.uint8)
    cur = np.zeros(w, np.int32)
    up = np.zeros(w, np.int32)
    for y in range(h):
        for x in range(w):
            cur[x] = q[y, x]
        _paeth_row(cur, up, out[y], w)
        cur, up = up, cur
    return out


@numba.njit(cache=True, nogil=True)
def png16_paeth_depth(depth, scale):
    """:func:`png16_paeth_rows` of the quantised depth ``round(depth * scale)`` (float32 arithmetic,
    0 where the rounded value is not in 0..65535 or NaN), without the uint16 image: exactly
    ``png16_paeth_rows(labelgen.manifests.codec.quantise_depth256(depth))`` for ``scale = 256``."""
    h, w = depth.shape
    out = np.empty((h, 1 + 2 * w), np.uint8)
    cur = np.zeros(w, np.int32)
    up = np.zeros(w, np.int32)
    sc = np.float32(scale)
    for y in range(h):
        for x in range(w):
            r = np.rint(depth[y, x] * sc)
            cur[x] = np.int32(r) if (r >= 0 and r <= 65535) else 0
        _paeth_row(cur, up, out[y], w)
        cur, up = up, cur
    return out


# --------------------------------------------------------------------------------------------------
# held-out errors of the split fits (labelgen.filters.metrics.fit_metrics)


@numba.njit(cache=True, nogil=True)
def _pairwise_block(a, lo, n):
    """numpy's pairwise sum of a block of at most 128 elements: sequential below 8, else 8 accumulators."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    m = n - (n % 8)
    i = 8
    while i < m:
        r0 += a[lo + i]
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


@numba.njit(cache=True, nogil=True)
def _pairwise_sum(a, n):
    """numpy's pairwise summation of ``a[:n]`` (float64), bitwise, as ``np.add.reduce`` sums a
    contiguous array: blocks of at most 128 elements (:func:`_pairwise_block`), larger ranges split
    in two at ``n // 2`` rounded down to a multiple of 8, left sum + right sum. Iterative (an
    explicit stack) rather than recursive, which numba's cache does not support well."""
    if n <= 128:
        return _pairwise_block(a, 0, n)
    los = np.empty(128, np.int64)
    ns = np.empty(128, np.int64)
    stage = np.empty(128, np.int64)
    vals = np.empty(128)
    top = 0
    nv = 0
    los[0] = 0
    ns[0] = n
    stage[0] = 0
    while top >= 0:
        lo = los[top]
        m = ns[top]
        if m <= 128:
            vals[nv] = _pairwise_block(a, lo, m)
            nv += 1
            top -= 1
            continue
        n2 = m // 2
        n2 -= n2 % 8
        if stage[top] == 0:
            stage[top] = 1
            top += 1
            los[top], ns[top], stage[top] = lo, n2, 0
        elif stage[top] == 1:
            stage[top] = 2
            top += 1
            los[top], ns[top], stage[top] = lo + n2, m - n2, 0
        else:
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
            top -= 1
    return vals[0]


@numba.njit(cache=True, nogil=True)
def holdout_errors(d, l, half, s, t):
    """``(abs_rel, delta1, count)`` of the line ``s d + t`` on the points *not* in ``half`` (indices),
    over those with ``s d + t > 0`` (finite): the metrics' ``_errors`` of the held-out half, with the
    same per-point values in the same order and numpy's pairwise sum (so the same floats);
    ``count = 0`` (and NaNs) when no point qualifies."""
    n = d.size
    rest = np.ones(n, np.bool_)
    for k in range(half.size):
        rest[half[k]] = False
    rel = np.empty(n)
    m = 0
    inside = 0
    for i in range(n):
        if rest[i]:
            a = s * d[i] + t
            if a > 0 and np.isfinite(a):
                li = l[i]
                rel[m] = abs(a - li) / li
                if max(a / li, li / a) < 1.25:
                    inside += 1
                m += 1
    if m == 0:
        return np.nan, np.nan, 0
    return _pairwise_sum(rel, m) / m, inside / m, m


# --------------------------------------------------------------------------------------------------
# area resize of a grey image (labelgen.filters.metrics.sharpness)
#
# OpenCV's INTER_AREA reduction by a non-integer factor (resize.cpp, computeResizeAreaTab and
# ResizeArea_Invoker), restated: for each axis a table of (source index, target index, weight)
# entries, in target order; target pixel ``dx`` spans the source interval
# ``[dx scale, (dx + 1) scale)`` and gets a partial left pixel, the whole pixels, a partial right
# pixel, each weighted by its covered length / the cell width (float32 weights computed in double).
# Each source row is reduced horizontally into ``buf`` (float32: ``0 + S[si] * a`` in table order),
# and the rows of a target row are summed ``sum += beta * buf`` in table order; the target pixel is
# ``saturate_cast<uchar>(sum)`` (round half to even, clamp). The kernel performs the same float32
# operations in the same order (numba without fastmath neither contracts nor reassociates), so the
# pixels are identical; it is faster because the horizontal reduction runs tap by tap over all target
# pixels (one tight gather loop per tap) instead of scattering one table entry at a time, and a
# source row on a boundary between two target rows is reduced once, not twice. Padding taps (weight
# 0) give every target pixel the same tap count; ``x + S * 0 = x`` exactly. Integer factors on both
# axes take OpenCV's other (integer-arithmetic) path, so the wrapper leaves those to OpenCV.


@functools.lru_cache(maxsize=64)
def _area_table(n_src: int, n_dst: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV's ``computeResizeAreaTab`` for a reduction ``n_src -> n_dst``: (source, target, weight)
    arrays in table order (int64, int64, float32)."""
    scale = 1.0 / (n_dst / n_src)  # as OpenCV: scale = 1 / inv_scale, inv_scale = dsize / ssize
    src: list[int] = []
    dst: list[int] = []
    wts: list[float] = []
    for dx in range(n_dst):
        fsx1 = dx * scale
        fsx2 = fsx1 + scale
        cell = min(scale, n_src - fsx1)
        sx2 = min(math.floor(fsx2), n_src - 1)
        sx1 = min(math.ceil(fsx1), sx2)
        if sx1 - fsx1 > 1e-3:
            src.append(sx1 - 1)
            dst.append(dx)
            wts.append((sx1 - fsx1) / cell)
        for sx in range(sx1, sx2):
            src.append(sx)
            dst.append(dx)
            wts.append(1.0 / cell)
        if fsx2 - sx2 > 1e-3:
            src.append(sx2)
            dst.append(dx)
            wts.append(min(min(fsx2 - sx2, 1.0), cell) / cell)
    out = (np.array(src, np.int64), np.array(dst, np.int64), np.array(wts, np.float64).astype(np.float32))
    for a in out:
        a.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def _area_taps(n_src: int, n_dst: int) -> tuple[np.ndarray, np.ndarray]:
    """The horizontal table as (taps, n_dst) source indices (int32) and weights (float32), tap ``k``
    of every target pixel in table order; missing taps weigh 0 (and read the pixel's first source)."""
    src, dst, wts = _area_table(n_src, n_dst)
    count = np.bincount(dst, minlength=n_dst)
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    taps = int(count.max())
    idx = np.empty((taps, n_dst), np.int32)
    w = np.zeros((taps, n_dst), np.float32)
    for k in range(taps):
        has = count > k
        pos = np.where(has, first + k, first)
        idx[k] = src[pos]
        w[k] = np.where(has, wts[pos], np.float32(0.0))
    idx.setflags(write=False)
    w.setflags(write=False)
    return idx, w


@numba.njit(cache=True, nogil=True)
def _resize_area_rows(g, xs, xw, ys, yd, yw, out):  # pragma: no cover - compiled
    width = g.shape[1]
    out_w = out.shape[1]
    taps = xs.shape[0]
    row_f = np.empty(width, np.float32)
    buf = np.empty(out_w, np.float32)
    acc = np.zeros(out_w, np.float32)
    prev = yd[0]
    last = -1
    for j in range(ys.size):
        sy = ys[j]
        if sy != last:  # a boundary row comes twice in a row of the table: reduce it once
            row = g[sy]
            for i in range(width):
                row_f[i] = row[i]
            for dx in range(out_w):
                buf[dx] = row_f[xs[0, dx]] * xw[0, dx]  # = 0 + S * a
            for k in range(1, taps):
                for dx in range(out_w):
                    buf[dx] += row_f[xs[k, dx]] * xw[k, dx]
            last = sy
        beta = yw[j]
        dy = yd[j]
        if dy != prev:
            for dx in range(out_w):
                out[prev, dx] = min(255.0, max(0.0, np.rint(acc[dx])))
                acc[dx] = beta * buf[dx]
            prev = dy
        else:
            for dx in range(out_w):
                acc[dx] += beta * buf[dx]
    for dx in range(out_w):
        out[prev, dx] = min(255.0, max(0.0, np.rint(acc[dx])))


def resize_area_u8(grey: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) uint8 -> (height, width) uint8 by area interpolation: bitwise
    ``cv2.resize(grey, (width, height), interpolation=cv2.INTER_AREA)`` (see the section comment).
    A reduction on both axes by a factor that is not an integer on both is computed here; anything
    else (an enlargement on either axis, integer factors on both) is handed to OpenCV."""
    import cv2

    g = np.ascontiguousarray(grey, dtype=np.uint8)
    h0, w0 = g.shape
    sx, sy = 1.0 / (width / w0), 1.0 / (height / h0)  # OpenCV's scale_x, scale_y, to the last bit
    integer = abs(sx - round(sx)) < np.finfo(float).eps and abs(sy - round(sy)) < np.finfo(float).eps
    if sx < 1.0 or sy < 1.0 or integer:
        return cv2.resize(g, (width, height), interpolation=cv2.INTER_AREA)
    ys, yd, yw = _area_table(h0, height)
    xs, xw = _area_taps(w0, width)
    out = np.empty((height, width), np.uint8)
    _resize_area_rows(g, xs, xw, ys, yd, yw, out)
    return out
