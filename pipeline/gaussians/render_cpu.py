"""The project's CPU rasterizer for projected 3D Gaussians (numba kernels inside a torch autograd Function).

Method (see docs/gaussians.md):

* **Binning**: Gaussians are sorted once by camera depth, then each is appended to every 16x16
  pixel tile its alpha support rectangle touches, so every tile's list is front-to-back.
  The support is exact: a Gaussian contributes only where ``opacity * exp(-power) >= 1/255``,
  i.e. inside the ellipse ``d^T Sigma^-1 d <= 2 ln(255 opacity)``, whose bounding box is
  ``+-sqrt(2 ln(255 opacity) * Sigma_xx)`` (and ``Sigma_yy``); culling therefore changes no pixel.
* **Forward** (parallel over tiles): Gaussians of a tile are visited front to back; each updates
  only the pixels of its support rectangle inside the tile; a pixel stops when its transmittance
  would fall below 1e-4 (3DGS rule), a tile stops when all its pixels have stopped.
* **Backward** replays each tile back to front from the saved final transmittance and per-pixel
  count of visited list entries (no graph is stored), writing one gradient row per
  (tile, Gaussian) entry (race-free without atomics); rows are summed per Gaussian with
  ``index_add_``.

Inputs are float32 or float64 (float64 for gradient checks); kernels compile once per dtype and
are cached on disk (``cache=True``).
"""
from __future__ import annotations

import math

import numba
import numpy as np
import torch
from numba import njit, prange

TILE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
# Per-entry gradient row layout.
_G_MX, _G_MY, _G_A, _G_B, _G_C, _G_OP, _G_R, _G_G, _G_BL, _G_Z = range(10)
_NGRAD = 10


@njit(cache=True)
def _bin_gaussians(mx, my, ex, ey, order, width, height, tile):
    """Tile lists (CSR: offsets, ids) of Gaussians in ``order`` (front to back)."""
    tiles_x = (width + tile - 1) // tile
    tiles_y = (height + tile - 1) // tile
    counts = np.zeros(tiles_x * tiles_y + 1, np.int64)
    rect = np.empty((len(order), 4), np.int64)
    for n in range(len(order)):
        g = order[n]
        tx0 = max(0, int(math.floor((mx[g] - ex[g]) / tile)))
        tx1 = min(tiles_x, int(math.floor((mx[g] + ex[g]) / tile)) + 1)
        ty0 = max(0, int(math.floor((my[g] - ey[g]) / tile)))
        ty1 = min(tiles_y, int(math.floor((my[g] + ey[g]) / tile)) + 1)
        rect[n, 0], rect[n, 1], rect[n, 2], rect[n, 3] = tx0, tx1, ty0, ty1
        for ty in range(ty0, ty1):
            for tx in range(tx0, tx1):
                counts[ty * tiles_x + tx + 1] += 1
    offsets = np.cumsum(counts)
    cursor = offsets[:-1].copy()
    ids = np.empty(offsets[-1], np.int32)
    for n in range(len(order)):
        for ty in range(rect[n, 2], rect[n, 3]):
            for tx in range(rect[n, 0], rect[n, 1]):
                t = ty * tiles_x + tx
                ids[cursor[t]] = order[n]
                cursor[t] += 1
    return offsets, ids


@njit(inline="always")
def _pixel_range(m, e, lo, hi):
    # pixels whose centre (index + 0.5) lies in [m - e, m + e], clipped to [lo, hi)
    a = max(lo, int(math.ceil(m - e - 0.5)))
    b = min(hi, int(math.floor(m + e - 0.5)) + 1)
    return a, b


@njit(parallel=True, cache=True)
def _forward(mx, my, ca, cb, cc, op, col, z, ex, ey, offsets, ids, width, height, tile, bg, want_median):
    dt = mx.dtype
    rgb = np.empty((height, width, 3), dt)
    t_final = np.empty((height, width), dt)
    depth = np.empty((height, width), dt)
    median = np.zeros((height, width), dt)
    n_visit = np.empty((height, width), np.int64)
    tiles_x = (width + tile - 1) // tile
    n_tiles = len(offsets) - 1
    for t in prange(n_tiles):
        x0 = (t % tiles_x) * tile
        y0 = (t // tiles_x) * tile
        x1 = min(x0 + tile, width)
        y1 = min(y0 + tile, height)
        tw = x1 - x0
        npx = tw * (y1 - y0)
        start, end = offsets[t], offsets[t + 1]
        T = np.ones(npx, dt)
        acc = np.zeros((npx, 4), dt)
        med = np.zeros(npx, dt)
        last = np.full(npx, start, np.int64)
        done = np.zeros(npx, np.bool_)
        n_done = 0
        for k in range(start, end):
            g = ids[k]
            gx, gy, A, B, C, o = mx[g], my[g], ca[g], cb[g], cc[g], op[g]
            i0, i1 = _pixel_range(gy, ey[g], y0, y1)
            j0, j1 = _pixel_range(gx, ex[g], x0, x1)
            for i in range(i0, i1):
                dy = i + 0.5 - gy
                for j in range(j0, j1):
                    p = (i - y0) * tw + (j - x0)
                    if done[p]:
                        continue
                    dx = j + 0.5 - gx
                    power = -0.5 * (A * dx * dx + C * dy * dy) - B * dx * dy
                    if power > 0.0:
                        continue
                    a = min(ALPHA_MAX, o * math.exp(power))
                    if a < ALPHA_MIN:
                        continue
                    Tp = T[p]
                    tt = Tp * (1.0 - a)
                    if tt < T_MIN:
                        done[p] = True
                        n_done += 1
                        continue
                    w = a * Tp
                    acc[p, 0] += w * col[g, 0]
                    acc[p, 1] += w * col[g, 1]
                    acc[p, 2] += w * col[g, 2]
                    acc[p, 3] += w * z[g]
                    if want_median and Tp > 0.5 and tt <= 0.5:
                        med[p] = z[g]
                    T[p] = tt
                    last[p] = k + 1
            if n_done == npx:
                break
        for i in range(y0, y1):
            for j in range(x0, x1):
                p = (i - y0) * tw + (j - x0)
                Tp = T[p]
                rgb[i, j, 0] = acc[p, 0] + Tp * bg[0]
                rgb[i, j, 1] = acc[p, 1] + Tp * bg[1]
                rgb[i, j, 2] = acc[p, 2] + Tp * bg[2]
                depth[i, j] = acc[p, 3]
                t_final[i, j] = Tp
                median[i, j] = med[p]
                n_visit[i, j] = last[p]
    return rgb, t_final, depth, median, n_visit


@njit(parallel=True, cache=True)
def _backward(mx, my, ca, cb, cc, op, col, z, ex, ey, offsets, ids, width, height, tile, bg,
              t_final, n_visit, g_rgb, g_alpha, g_depth):
    dt = mx.dtype
    grads = np.zeros((len(ids), _NGRAD), dt)
    tiles_x = (width + tile - 1) // tile
    n_tiles = len(offsets) - 1
    for t in prange(n_tiles):
        x0 = (t % tiles_x) * tile
        y0 = (t // tiles_x) * tile
        x1 = min(x0 + tile, width)
        y1 = min(y0 + tile, height)
        tw = x1 - x0
        npx = tw * (y1 - y0)
        start, end = offsets[t], offsets[t + 1]
        T = np.empty(npx, dt)
        behind = np.zeros((npx, 5), dt)  # colour r g b, depth, alpha accumulated behind the current Gaussian
        last = np.empty(npx, np.int64)
        for i in range(y0, y1):
            for j in range(x0, x1):
                p = (i - y0) * tw + (j - x0)
                T[p] = t_final[i, j]
                last[p] = n_visit[i, j]
                behind[p, 0], behind[p, 1], behind[p, 2] = bg[0], bg[1], bg[2]
        k_end = start
        for p in range(npx):
            k_end = max(k_end, last[p])  # entries after every pixel's last visit did not contribute
        for k in range(k_end - 1, start - 1, -1):
            g = ids[k]
            gx, gy, A, B, C, o = mx[g], my[g], ca[g], cb[g], cc[g], op[g]
            cr, cg, cbl, zg = col[g, 0], col[g, 1], col[g, 2], z[g]
            i0, i1 = _pixel_range(gy, ey[g], y0, y1)
            j0, j1 = _pixel_range(gx, ex[g], x0, x1)
            d_mx = d_my = d_A = d_B = d_C = d_o = d_r = d_g = d_b = d_z = 0.0
            for i in range(i0, i1):
                dy = i + 0.5 - gy
                for j in range(j0, j1):
                    p = (i - y0) * tw + (j - x0)
                    if k >= last[p]:
                        continue
                    dx = j + 0.5 - gx
                    power = -0.5 * (A * dx * dx + C * dy * dy) - B * dx * dy
                    if power > 0.0:
                        continue
                    G = math.exp(power)
                    raw = o * G
                    a = min(ALPHA_MAX, raw)
                    if a < ALPHA_MIN:
                        continue
                    Ti = T[p] / (1.0 - a)
                    w = a * Ti
                    gr, gg, gb = g_rgb[i, j, 0], g_rgb[i, j, 1], g_rgb[i, j, 2]
                    gd, ga = g_depth[i, j], g_alpha[i, j]
                    d_r += w * gr
                    d_g += w * gg
                    d_b += w * gb
                    d_z += w * gd
                    da = Ti * ((cr - behind[p, 0]) * gr + (cg - behind[p, 1]) * gg + (cbl - behind[p, 2]) * gb
                               + (zg - behind[p, 3]) * gd + (1.0 - behind[p, 4]) * ga)
                    behind[p, 0] = cr * a + (1.0 - a) * behind[p, 0]
                    behind[p, 1] = cg * a + (1.0 - a) * behind[p, 1]
                    behind[p, 2] = cbl * a + (1.0 - a) * behind[p, 2]
                    behind[p, 3] = zg * a + (1.0 - a) * behind[p, 3]
                    behind[p, 4] = a + (1.0 - a) * behind[p, 4]
                    T[p] = Ti
                    if raw < ALPHA_MAX:  # clamped alpha has no gradient
                        d_o += G * da
                        dp = a * da
                        d_mx += dp * (A * dx + B * dy)
                        d_my += dp * (C * dy + B * dx)
                        d_A += -0.5 * dx * dx * dp
                        d_B += -dx * dy * dp
                        d_C += -0.5 * dy * dy * dp
            grads[k, _G_MX] = d_mx
            grads[k, _G_MY] = d_my
            grads[k, _G_A] = d_A
            grads[k, _G_B] = d_B
            grads[k, _G_C] = d_C
            grads[k, _G_OP] = d_o
            grads[k, _G_R] = d_r
            grads[k, _G_G] = d_g
            grads[k, _G_BL] = d_b
            grads[k, _G_Z] = d_z
    return grads


def support_extent(cov2d_xx, cov2d_yy, opacity):
    """Half-widths (x, y) in pixels of the region where ``opacity * exp(-power) >= 1/255``."""
    k2 = 2.0 * torch.log((opacity * 255.0).clamp_min(1.0))
    return torch.sqrt(k2 * cov2d_xx), torch.sqrt(k2 * cov2d_yy)


def _np(x):
    return np.ascontiguousarray(x.detach().cpu().numpy())


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, depths, background, extents, width, height, want_median):
        dev, dt = means2d.device, means2d.dtype
        m, c, e = _np(means2d), _np(conics), _np(extents)
        op, col, z, bg = _np(opacities), _np(colors), _np(depths), _np(background.to(dt))
        order = np.argsort(z, kind="stable").astype(np.int64)
        offsets, ids = _bin_gaussians(m[:, 0], m[:, 1], e[:, 0], e[:, 1], order, width, height, TILE)
        args = (m[:, 0].copy(), m[:, 1].copy(), c[:, 0].copy(), c[:, 1].copy(), c[:, 2].copy(), op, col, z,
                e[:, 0].copy(), e[:, 1].copy(), offsets, ids, width, height, TILE, bg)
        rgb, t_final, depth, median, n_visit = _forward(*args, bool(want_median))
        ctx.args = args
        ctx.t_final, ctx.n_visit, ctx.ids = t_final, n_visit, ids
        to = lambda a: torch.from_numpy(a).to(device=dev)  # noqa: E731
        alpha = to(1.0 - t_final)
        med = to(median)
        ctx.mark_non_differentiable(med)
        return to(rgb), alpha, to(depth), med

    @staticmethod
    def backward(ctx, g_rgb, g_alpha, g_depth, _g_median):
        dev = g_rgb.device
        grads = _backward(*ctx.args, ctx.t_final, ctx.n_visit, _np(g_rgb), _np(g_alpha), _np(g_depth))
        M = ctx.args[0].shape[0]
        per_g = torch.from_numpy(_sum_entries(ctx.ids, grads, M)).to(dev)
        g_bg = (g_rgb * torch.from_numpy(ctx.t_final).to(dev)[..., None]).sum(dim=(0, 1))
        return (per_g[:, [_G_MX, _G_MY]], per_g[:, [_G_A, _G_B, _G_C]], per_g[:, [_G_R, _G_G, _G_BL]],
                per_g[:, _G_OP], per_g[:, _G_Z], g_bg, None, None, None, None)


def rasterize(means2d, conics, colors, opacities, depths, background, extents, width: int, height: int,
              want_median: bool = False):
    """Composite projected Gaussians front to back.

    ``means2d`` (M,2) pixels (COLMAP convention, pixel (i, j) centre at (j+0.5, i+0.5));
    ``conics`` (M,3) the inverse 2D covariance ``(A, B, C)`` with ``power = -(A dx^2 + C dy^2)/2 - B dx dy``;
    ``colors`` (M,3); ``opacities`` (M,) in (0,1); ``depths`` (M,) camera z (sort key and depth
    channel); ``background`` (3,); ``extents`` (M,2) support half-widths (no gradient).

    Returns ``rgb`` (H,W,3) with the background composited, ``alpha`` (H,W), ``depth_sum`` (H,W) =
    sum of weight * z (not normalised), ``median_depth`` (H,W) (no gradient; z of the Gaussian at
    which transmittance first falls to 0.5 or below, 0 where it never does). Differentiable with
    respect to means2d, conics, colors, opacities, depths and background.
    """
    if means2d.shape[0] == 0:
        dt, dev = means2d.dtype, means2d.device
        rgb = background.to(dt).reshape(1, 1, 3).expand(height, width, 3) + 0.0 * colors.sum()
        z = torch.zeros((height, width), dtype=dt, device=dev)
        return rgb, z + 0.0 * opacities.sum(), z + 0.0 * depths.sum(), z.clone()
    return _Rasterize.apply(means2d, conics, colors, opacities, depths, background, extents.detach(),
                            int(width), int(height), bool(want_median))


def num_threads() -> int:
    return numba.get_num_threads()


# ---------------------------------------------------------------- fused projection + SH (numba)
# Per Gaussian: camera-space mean, EWA 2D covariance (Jacobian clamped 30 % beyond the image as in
# gsplat), conic, opacity, support extents and SH colour; backward is the analytic chain rule
# (checked against plain-torch autograd and finite differences in tests/test_gaussian_render.py).

_SH_C0 = 0.28209479177387814
_SH_C1 = 0.4886025119029199
_C2_0, _C2_1, _C2_2, _C2_3, _C2_4 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
                                     -1.0925484305920792, 0.5462742152960396)
_C3_0, _C3_1, _C3_2, _C3_3, _C3_4, _C3_5, _C3_6 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658,
                                                   0.3731763325901154, -0.4570457994644658, 1.445305721320277,
                                                   -0.5900435899266435)


@njit(cache=True)
def _sh_basis(x, y, z, K, b, db):
    """Basis values b[k] and gradients db[k, 0:3] w.r.t. the direction (x, y, z), k < K."""
    b[0] = _SH_C0
    db[0, 0] = db[0, 1] = db[0, 2] = 0.0
    if K <= 1:
        return
    b[1] = -_SH_C1 * y
    db[1, 0], db[1, 1], db[1, 2] = 0.0, -_SH_C1, 0.0
    b[2] = _SH_C1 * z
    db[2, 0], db[2, 1], db[2, 2] = 0.0, 0.0, _SH_C1
    b[3] = -_SH_C1 * x
    db[3, 0], db[3, 1], db[3, 2] = -_SH_C1, 0.0, 0.0
    if K <= 4:
        return
    xx, yy, zz = x * x, y * y, z * z
    b[4] = _C2_0 * x * y
    db[4, 0], db[4, 1], db[4, 2] = _C2_0 * y, _C2_0 * x, 0.0
    b[5] = _C2_1 * y * z
    db[5, 0], db[5, 1], db[5, 2] = 0.0, _C2_1 * z, _C2_1 * y
    b[6] = _C2_2 * (2 * zz - xx - yy)
    db[6, 0], db[6, 1], db[6, 2] = -2 * _C2_2 * x, -2 * _C2_2 * y, 4 * _C2_2 * z
    b[7] = _C2_3 * x * z
    db[7, 0], db[7, 1], db[7, 2] = _C2_3 * z, 0.0, _C2_3 * x
    b[8] = _C2_4 * (xx - yy)
    db[8, 0], db[8, 1], db[8, 2] = 2 * _C2_4 * x, -2 * _C2_4 * y, 0.0
    if K <= 9:
        return
    b[9] = _C3_0 * y * (3 * xx - yy)
    db[9, 0], db[9, 1], db[9, 2] = _C3_0 * 6 * x * y, _C3_0 * (3 * xx - 3 * yy), 0.0
    b[10] = _C3_1 * x * y * z
    db[10, 0], db[10, 1], db[10, 2] = _C3_1 * y * z, _C3_1 * x * z, _C3_1 * x * y
    b[11] = _C3_2 * y * (4 * zz - xx - yy)
    db[11, 0], db[11, 1], db[11, 2] = -2 * _C3_2 * x * y, _C3_2 * (4 * zz - xx - 3 * yy), 8 * _C3_2 * y * z
    b[12] = _C3_3 * z * (2 * zz - 3 * xx - 3 * yy)
    db[12, 0], db[12, 1], db[12, 2] = -6 * _C3_3 * x * z, -6 * _C3_3 * y * z, _C3_3 * (6 * zz - 3 * xx - 3 * yy)
    b[13] = _C3_4 * x * (4 * zz - xx - yy)
    db[13, 0], db[13, 1], db[13, 2] = _C3_4 * (4 * zz - 3 * xx - yy), -2 * _C3_4 * x * y, 8 * _C3_4 * x * z
    b[14] = _C3_5 * z * (xx - yy)
    db[14, 0], db[14, 1], db[14, 2] = 2 * _C3_5 * x * z, -2 * _C3_5 * y * z, _C3_5 * (xx - yy)
    b[15] = _C3_6 * x * (xx - 3 * yy)
    db[15, 0], db[15, 1], db[15, 2] = _C3_6 * (3 * xx - 3 * yy), -6 * _C3_6 * x * y, 0.0


@njit(inline="always")
def _quat_rot(qw, qx, qy, qz, r):
    r[0, 0] = 1 - 2 * (qy * qy + qz * qz)
    r[0, 1] = 2 * (qx * qy - qw * qz)
    r[0, 2] = 2 * (qx * qz + qw * qy)
    r[1, 0] = 2 * (qx * qy + qw * qz)
    r[1, 1] = 1 - 2 * (qx * qx + qz * qz)
    r[1, 2] = 2 * (qy * qz - qw * qx)
    r[2, 0] = 2 * (qx * qz - qw * qy)
    r[2, 1] = 2 * (qy * qz + qw * qx)
    r[2, 2] = 1 - 2 * (qx * qx + qy * qy)


@njit(parallel=True, cache=True)
def _project_forward(means, quats, log_scales, logits, sh, K, Rw, tw, campos, fx, fy, cx, cy, width, height,
                     near, far):
    N = means.shape[0]
    dt = means.dtype
    m2d = np.zeros((N, 2), dt)
    conic = np.zeros((N, 3), dt)
    depth = np.zeros(N, dt)
    opac = np.zeros(N, dt)
    ext = np.zeros((N, 2), dt)
    color = np.zeros((N, 3), dt)
    valid = np.zeros(N, np.bool_)
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lxp, lxn = (width - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lyp, lyn = (height - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    for n in prange(N):
        mx, my, mz = means[n, 0], means[n, 1], means[n, 2]
        x = Rw[0, 0] * mx + Rw[0, 1] * my + Rw[0, 2] * mz + tw[0]
        y = Rw[1, 0] * mx + Rw[1, 1] * my + Rw[1, 2] * mz + tw[1]
        z = Rw[2, 0] * mx + Rw[2, 1] * my + Rw[2, 2] * mz + tw[2]
        if not (z > near and z < far):
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
        xc = min(lxp, max(-lxn, x / z))
        yc = min(lyp, max(-lyn, y / z))
        qw, qx, qy, qz = quats[n, 0], quats[n, 1], quats[n, 2], quats[n, 3]
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        r = np.empty((3, 3), dt)
        _quat_rot(qw / qn, qx / qn, qy / qn, qz / qn, r)
        a = 0.3
        b = 0.0
        c = 0.3
        for k in range(3):
            s = math.exp(log_scales[n, k])
            p0 = 0.0
            p1 = 0.0
            for l in range(3):
                j0 = (fx * Rw[0, l] - fx * xc * Rw[2, l]) / z
                j1 = (fy * Rw[1, l] - fy * yc * Rw[2, l]) / z
                p0 += j0 * r[l, k]
                p1 += j1 * r[l, k]
            t0, t1 = p0 * s, p1 * s
            a += t0 * t0
            b += t0 * t1
            c += t1 * t1
        det = a * c - b * b
        if not det > 0.0:
            continue
        o = 1.0 / (1.0 + math.exp(-logits[n]))
        k2 = 2.0 * math.log(max(1.0, 255.0 * o))
        ex, ey = math.sqrt(k2 * a), math.sqrt(k2 * c)
        if not (ex > 0.0 and u + ex > 0.0 and u - ex < width and v + ey > 0.0 and v - ey < height):
            continue
        valid[n] = True
        m2d[n, 0], m2d[n, 1] = u, v
        conic[n, 0], conic[n, 1], conic[n, 2] = c / det, -b / det, a / det
        depth[n] = z
        opac[n] = o
        ext[n, 0], ext[n, 1] = ex, ey
        # SH colour towards the camera centre
        dx, dy, dz = mx - campos[0], my - campos[1], mz - campos[2]
        dn = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
        bs = np.empty(16, dt)
        dbs = np.empty((16, 3), dt)
        _sh_basis(dx / dn, dy / dn, dz / dn, K, bs, dbs)
        for ch in range(3):
            acc = 0.5
            for k in range(K):
                acc += bs[k] * sh[n, k, ch]
            color[n, ch] = max(acc, 0.0)
    return m2d, conic, depth, opac, ext, color, valid


@njit(parallel=True, cache=True)
def _project_backward(means, quats, log_scales, logits, sh, K, Rw, tw, campos, fx, fy, cx, cy, width, height,
                      valid, conic, opac, color, g_m2d, g_conic, g_depth, g_opac, g_color):
    N = means.shape[0]
    dt = means.dtype
    g_means = np.zeros((N, 3), dt)
    g_quats = np.zeros((N, 4), dt)
    g_ls = np.zeros((N, 3), dt)
    g_logit = np.zeros(N, dt)
    g_sh = np.zeros(sh.shape, dt)
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lxp, lxn = (width - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lyp, lyn = (height - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    for n in prange(N):
        if not valid[n]:
            continue
        mx, my, mz = means[n, 0], means[n, 1], means[n, 2]
        x = Rw[0, 0] * mx + Rw[0, 1] * my + Rw[0, 2] * mz + tw[0]
        y = Rw[1, 0] * mx + Rw[1, 1] * my + Rw[1, 2] * mz + tw[1]
        z = Rw[2, 0] * mx + Rw[2, 1] * my + Rw[2, 2] * mz + tw[2]
        xz, yz = x / z, y / z
        xc = min(lxp, max(-lxn, xz))
        yc = min(lyp, max(-lyn, yz))
        qw, qx, qy, qz = quats[n, 0], quats[n, 1], quats[n, 2], quats[n, 3]
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        w_, x_, y_, z_ = qw / qn, qx / qn, qy / qn, qz / qn
        r = np.empty((3, 3), dt)
        _quat_rot(w_, x_, y_, z_, r)
        J0 = np.empty(3, dt)
        J1 = np.empty(3, dt)
        for l in range(3):
            J0[l] = (fx * Rw[0, l] - fx * xc * Rw[2, l]) / z
            J1[l] = (fy * Rw[1, l] - fy * yc * Rw[2, l]) / z
        s = np.empty(3, dt)
        P0 = np.zeros(3, dt)
        P1 = np.zeros(3, dt)
        for k in range(3):
            s[k] = math.exp(log_scales[n, k])
            for l in range(3):
                P0[k] += J0[l] * r[l, k]
                P1[k] += J1[l] * r[l, k]
        # conic (A, B, C) = inverse of [[a, b], [b, c]]: dL/dSigma = -Q G Q with G = [[gA, gB/2], [gB/2, gC]]
        A, B, C = conic[n, 0], conic[n, 1], conic[n, 2]
        gA, gB, gC = g_conic[n, 0], 0.5 * g_conic[n, 1], g_conic[n, 2]
        # Q G
        m00 = A * gA + B * gB
        m01 = A * gB + B * gC
        m10 = B * gA + C * gB
        m11 = B * gB + C * gC
        ga = -(m00 * A + m01 * B)
        gb = -(m00 * B + m01 * C) * 2.0  # symmetric off-diagonal appears twice
        gc = -(m10 * B + m11 * C)
        gJ0 = np.zeros(3, dt)
        gJ1 = np.zeros(3, dt)
        gr = np.zeros((3, 3), dt)
        for k in range(3):
            t0, t1 = P0[k] * s[k], P1[k] * s[k]
            gt0 = 2.0 * ga * t0 + gb * t1
            gt1 = 2.0 * gc * t1 + gb * t0
            g_ls[n, k] = (gt0 * P0[k] + gt1 * P1[k]) * s[k]
            gp0, gp1 = gt0 * s[k], gt1 * s[k]
            for l in range(3):
                gJ0[l] += gp0 * r[l, k]
                gJ1[l] += gp1 * r[l, k]
                gr[l, k] += J0[l] * gp0 + J1[l] * gp1
        # J rows -> xc, yc, z
        gxc = 0.0
        gyc = 0.0
        gz = g_depth[n]
        gx = 0.0
        gy = 0.0
        for l in range(3):
            gxc += gJ0[l] * (-fx * Rw[2, l] / z)
            gyc += gJ1[l] * (-fy * Rw[2, l] / z)
            gz -= (J0[l] * gJ0[l] + J1[l] * gJ1[l]) / z
        if xz > -lxn and xz < lxp:
            gx += gxc / z
            gz -= gxc * x / (z * z)
        if yz > -lyn and yz < lyp:
            gy += gyc / z
            gz -= gyc * y / (z * z)
        gu, gv = g_m2d[n, 0], g_m2d[n, 1]
        gx += gu * fx / z
        gy += gv * fy / z
        gz -= (gu * fx * x + gv * fy * y) / (z * z)
        for l in range(3):
            g_means[n, l] = Rw[0, l] * gx + Rw[1, l] * gy + Rw[2, l] * gz
        # rotation matrix -> normalised quaternion -> raw quaternion
        gw_ = 2.0 * (-z_ * gr[0, 1] + y_ * gr[0, 2] + z_ * gr[1, 0] - x_ * gr[1, 2] - y_ * gr[2, 0] + x_ * gr[2, 1])
        gx_ = 2.0 * (y_ * gr[0, 1] + z_ * gr[0, 2] + y_ * gr[1, 0] - 2 * x_ * gr[1, 1] - w_ * gr[1, 2]
                     + z_ * gr[2, 0] + w_ * gr[2, 1] - 2 * x_ * gr[2, 2])
        gy_ = 2.0 * (-2 * y_ * gr[0, 0] + x_ * gr[0, 1] + w_ * gr[0, 2] + x_ * gr[1, 0] + z_ * gr[1, 2]
                     - w_ * gr[2, 0] + z_ * gr[2, 1] - 2 * y_ * gr[2, 2])
        gz_ = 2.0 * (-2 * z_ * gr[0, 0] - w_ * gr[0, 1] + x_ * gr[0, 2] + w_ * gr[1, 0] - 2 * z_ * gr[1, 1]
                     + y_ * gr[1, 2] + x_ * gr[2, 0] + y_ * gr[2, 1])
        dot = w_ * gw_ + x_ * gx_ + y_ * gy_ + z_ * gz_
        g_quats[n, 0] = (gw_ - w_ * dot) / qn
        g_quats[n, 1] = (gx_ - x_ * dot) / qn
        g_quats[n, 2] = (gy_ - y_ * dot) / qn
        g_quats[n, 3] = (gz_ - z_ * dot) / qn
        o = opac[n]
        g_logit[n] = g_opac[n] * o * (1.0 - o)
        # SH colour: clamp at 0 passes no gradient
        dx, dy, dz = mx - campos[0], my - campos[1], mz - campos[2]
        dn = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
        ux, uy, uz = dx / dn, dy / dn, dz / dn
        bs = np.empty(16, dt)
        dbs = np.empty((16, 3), dt)
        _sh_basis(ux, uy, uz, K, bs, dbs)
        gd0 = 0.0
        gd1 = 0.0
        gd2 = 0.0
        for ch in range(3):
            if color[n, ch] <= 0.0:
                continue
            gcol = g_color[n, ch]
            for k in range(K):
                g_sh[n, k, ch] = bs[k] * gcol
                w = sh[n, k, ch] * gcol
                gd0 += w * dbs[k, 0]
                gd1 += w * dbs[k, 1]
                gd2 += w * dbs[k, 2]
        if K > 1:
            dotd = ux * gd0 + uy * gd1 + uz * gd2
            g_means[n, 0] += (gd0 - ux * dotd) / dn
            g_means[n, 1] += (gd1 - uy * dotd) / dn
            g_means[n, 2] += (gd2 - uz * dotd) / dn
    return g_means, g_quats, g_ls, g_logit, g_sh


@njit(cache=True)
def _compact_lists(offsets, ids, n_visit, width, height, tile):
    """Drop the list entries no pixel of their tile reached (behind every pixel's stopping point).

    The backward pass then replays only entries that can contribute; ``n_visit`` is re-indexed.
    """
    tiles_x = (width + tile - 1) // tile
    n_tiles = len(offsets) - 1
    used_end = offsets[:-1].copy()
    for i in range(height):
        for j in range(width):
            t = (i // tile) * tiles_x + j // tile
            used_end[t] = max(used_end[t], n_visit[i, j])
    new_offsets = np.zeros(n_tiles + 1, np.int64)
    for t in range(n_tiles):
        new_offsets[t + 1] = new_offsets[t] + used_end[t] - offsets[t]
    new_ids = np.empty(new_offsets[-1], ids.dtype)
    for t in range(n_tiles):
        new_ids[new_offsets[t]:new_offsets[t + 1]] = ids[offsets[t]:used_end[t]]
    new_visit = np.empty_like(n_visit)
    for i in range(height):
        for j in range(width):
            t = (i // tile) * tiles_x + j // tile
            new_visit[i, j] = n_visit[i, j] - offsets[t] + new_offsets[t]
    return new_offsets, new_ids, new_visit


@njit(cache=True)
def _sum_entries(ids, grads, n):
    """Per-Gaussian sums of the per-(tile, Gaussian) gradient rows."""
    out = np.zeros((n, grads.shape[1]), grads.dtype)
    for k in range(len(ids)):
        g = ids[k]
        for c in range(grads.shape[1]):
            out[g, c] += grads[k, c]
    return out


@njit(cache=True)
def _bin_valid(mx, my, ex, ey, depth, valid, width, height, tile):
    idx = np.nonzero(valid)[0]
    order = idx[np.argsort(depth[idx], kind="mergesort")]
    return _bin_gaussians(mx, my, ex, ey, order, width, height, tile)


class _RenderCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, log_scales, logits, sh, background, means2d, K, cam, Rw, tw, near, far, want_median):
        dev, dt = means.device, means.dtype
        fx, fy, cx, cy, W, H = cam
        npdt = np.float64 if dt == torch.float64 else np.float32
        Rn, tn = Rw.astype(npdt), tw.astype(npdt)
        campos = (-Rw.T @ tw).astype(npdt)
        arrs = [_np(x) for x in (means, quats, log_scales, logits, sh)]
        arrs[4] = np.ascontiguousarray(arrs[4][:, :K])
        proj_args = (*arrs, K, Rn, tn, campos, float(fx), float(fy), float(cx), float(cy), int(W), int(H))
        m2d, conic, depth, opac, ext, color, valid = _project_forward(*proj_args, float(near), float(far))
        mx, my = m2d[:, 0].copy(), m2d[:, 1].copy()
        ex, ey = ext[:, 0].copy(), ext[:, 1].copy()
        offsets, ids = _bin_valid(mx, my, ex, ey, depth, valid, int(W), int(H), TILE)
        bg = _np(background.to(dt))
        rast_args = (mx, my, conic[:, 0].copy(), conic[:, 1].copy(), conic[:, 2].copy(), opac, color, depth,
                     ex, ey, offsets, ids, int(W), int(H), TILE, bg)
        rgb, t_final, depth_sum, median, n_visit = _forward(*rast_args, bool(want_median))
        offsets, ids, n_visit = _compact_lists(offsets, ids, n_visit, int(W), int(H), TILE)
        rast_args = rast_args[:10] + (offsets, ids) + rast_args[12:]
        ctx.saved = (proj_args, rast_args, valid, conic, opac, color, t_final, n_visit, ids, sh.shape[1])
        ctx.want_means2d = means2d is not None  # the leaf that receives dL/d(means2d)
        to = lambda a: torch.from_numpy(a).to(device=dev)  # noqa: E731
        extras = [to(median), to(m2d), to(np.maximum(ex, ey))]  # ext is 0 for Gaussians not visible
        for e in extras:
            ctx.mark_non_differentiable(e)
        return (to(rgb), to(1.0 - t_final), to(depth_sum), *extras)

    @staticmethod
    def backward(ctx, g_rgb, g_alpha, g_depth, *_unused):
        proj_args, rast_args, valid, conic, opac, color, t_final, n_visit, ids, K_full = ctx.saved
        dev, dt = g_rgb.device, g_rgb.dtype
        grads = _backward(*rast_args, t_final, n_visit, _np(g_rgb), _np(g_alpha), _np(g_depth))
        N = proj_args[0].shape[0]
        pg = _sum_entries(ids, grads, N)
        g_m2d = np.ascontiguousarray(pg[:, [_G_MX, _G_MY]])
        g_means, g_quats, g_ls, g_logit, g_sh = _project_backward(
            *proj_args, valid, conic, opac, color,
            g_m2d, np.ascontiguousarray(pg[:, [_G_A, _G_B, _G_C]]),
            np.ascontiguousarray(pg[:, _G_Z]), np.ascontiguousarray(pg[:, _G_OP]),
            np.ascontiguousarray(pg[:, [_G_R, _G_G, _G_BL]]))
        K = g_sh.shape[1]
        if K < K_full:
            g_sh = np.concatenate([g_sh, np.zeros((N, K_full - K, 3), g_sh.dtype)], axis=1)
        to = lambda a: torch.from_numpy(a).to(device=dev, dtype=dt)  # noqa: E731
        g_bg = (g_rgb * torch.from_numpy(t_final).to(dev)[..., None]).sum(dim=(0, 1))
        g_means2d = to(g_m2d) if ctx.want_means2d else None
        return (to(g_means), to(g_quats), to(g_ls), to(g_logit), to(g_sh), g_bg, g_means2d,
                None, None, None, None, None, None, None)


def render_fused(model, camera, R, t, background, *, near=0.01, far=1e10, sh_degree=None, want_median=False) -> dict:
    """CPU render with projection, SH and rasterization in numba (forward and backward).

    Returns ``rgb``, ``alpha``, ``depth`` (normalised, :mod:`pipeline.gaussians.depth`), with
    ``want_median`` ``median_depth``, and ``meta``: ``means2d`` (N,2) pixel positions of every
    Gaussian (zeros where not visible), ``radii`` (N,) the larger support half-width in px (0 where
    not visible), ``gaussian_ids`` None (one row per Gaussian). When the model needs gradients,
    ``means2d`` is a leaf that the kernel's backward gives dL/d(means2d) (its ``.grad``): the
    projection is fused, so the screen-space gradient has no intermediate tensor to hold it.
    """
    from .depth import normalise_depth

    degree = model.sh_degree if sh_degree is None else min(int(sh_degree), model.sh_degree)
    K = (degree + 1) ** 2
    cam = (camera.fx, camera.fy, camera.cx, camera.cy, int(camera.width), int(camera.height))
    Rw = np.asarray(R, dtype=np.float64).reshape(3, 3)
    tw = np.asarray(t, dtype=np.float64).reshape(3)
    bg = background.to(model.means.dtype)
    inputs = (model.means, model.quats, model.log_scales, model.opacity_logits, model.sh)
    leaf = None
    if torch.is_grad_enabled() and any(x.requires_grad for x in inputs):
        leaf = torch.zeros(len(model.means), 2, dtype=model.means.dtype, device=model.means.device, requires_grad=True)
    rgb, alpha, depth_sum, median, m2d, radii = _RenderCPU.apply(*inputs, bg, leaf, K, cam, Rw, tw, float(near),
                                                                 float(far), bool(want_median))
    if leaf is not None:
        with torch.no_grad():
            leaf.copy_(m2d)  # values for readers; the Function does not save the leaf, so this is safe
    meta = dict(means2d=m2d if leaf is None else leaf, radii=radii, gaussian_ids=None, width=int(camera.width),
                height=int(camera.height))
    out = dict(rgb=rgb, alpha=alpha, depth=normalise_depth(depth_sum, alpha), meta=meta)
    if want_median:
        out["median_depth"] = median
    return out
