"""Pure-torch tile-exact compositing with gsplat 1.4.0's rules, for CPUs (and tests on any device).

A Gaussian contributes to a pixel when the pixel lies in one of the 16x16 tiles its 3σ
radius touches (gsplat's tile intersection), alpha = min(0.999, o·exp(−σ)) ≥ 1/255 with
σ = ½ dᵀ conic d at the pixel centre, and the pixel's transmittance after it stays above
1e-4 (compositing stops before the Gaussian that would take it lower).

Instead of looping over tiles, the (pixel, Gaussian) pairs that can pass the alpha test are
enumerated directly (the tile rectangle intersected with the ellipse's alpha ≥ 1/255 box),
sorted by pixel then depth, and composited with one segmented cumulative sum. Everything is
plain autograd, so gradients reach means2d, conics, opacities and colours.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
TRANSMITTANCE_MIN = 1e-4
TILE_SIZE = 16
OVERDRAW_FOR_VISIBILITY_PASS = 64
"""Candidate pairs per pixel above which `composite` first drops pairs behind saturated pixels."""


def _row_spans(means2d: Tensor, conics: Tensor, opacities: Tensor, radii: Tensor, width: int, height: int, tile_size: int):
    """Per-Gaussian pixel rows that can pass the alpha test.

    In each row, the span is the pixels of the Gaussian's gsplat tile rectangle whose centre lies in
    the ellipse ½ dᵀ conic d <= log(255 o) (where alpha >= 1/255), widened by a hair to absorb
    rounding; the exact test comes later. Inputs [M, ...] ->
    (gaussian [R] local index, nondecreasing), y [R], x0 [R], ncols [R] (>= 0).
    """
    m, c, o = means2d.detach(), conics.detach(), opacities.detach()
    r = radii.to(m.dtype)
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    tx0 = torch.floor((m[:, 0] - r) / tile_size).clamp(0, tw) * tile_size
    ty0 = torch.floor((m[:, 1] - r) / tile_size).clamp(0, th) * tile_size
    tx1 = (torch.ceil((m[:, 0] + r) / tile_size).clamp(0, tw) * tile_size).clamp_max(width) - 1
    ty1 = (torch.ceil((m[:, 1] + r) / tile_size).clamp(0, th) * tile_size).clamp_max(height) - 1
    a, b, cc = c[:, 0], c[:, 1], c[:, 2]
    det = (a * cc - b * b).clamp_min(1e-12)
    L = torch.log((o / ALPHA_MIN).clamp_min(1.0))
    eps = 1e-2
    hy = torch.sqrt(2 * L * a / det) + eps
    y0 = torch.maximum(ty0, torch.ceil(m[:, 1] - hy - 0.5)).long()
    y1 = torch.minimum(ty1, torch.floor(m[:, 1] + hy - 0.5)).long()
    nrows = (y1 - y0 + 1).clamp_min(0)
    gid = torch.arange(m.shape[0], device=m.device).repeat_interleave(nrows)
    y = y0[gid] + torch.arange(gid.shape[0], device=m.device) - (torch.cumsum(nrows, 0) - nrows).repeat_interleave(nrows)
    # In row y, ½(a dx² + 2b dx dy + c dy²) <= L with dx = mx - (x + ½), dy = my - (y + ½).
    dy = m[gid, 1] - y.to(m.dtype) - 0.5
    ag, bg = a[gid].clamp_min(1e-12), b[gid]
    disc = (bg * dy) ** 2 - ag * (cc[gid] * dy * dy - 2 * L[gid])
    half = torch.sqrt(disc.clamp_min(0)) / ag
    mid = m[gid, 0] + bg * dy / ag
    x0 = torch.maximum(tx0[gid], torch.ceil(mid - half - eps - 0.5)).long()
    x1 = torch.minimum(tx1[gid], torch.floor(mid + half + eps - 0.5)).long()
    ncols = torch.where(disc >= 0, (x1 - x0 + 1).clamp_min(0), torch.zeros_like(x0))
    return gid, y, x0, ncols


def _expand_rows(gid: Tensor, y: Tensor, x0: Tensor, ncols: Tensor, width: int) -> tuple[Tensor, Tensor]:
    """Row spans -> (gaussian [P], pixel index y * width + x [P]), in row order."""
    rid = torch.arange(gid.shape[0], device=gid.device).repeat_interleave(ncols)
    col = torch.arange(rid.shape[0], device=gid.device) - (torch.cumsum(ncols, 0) - ncols).repeat_interleave(ncols)
    return gid[rid], y[rid] * width + x0[rid] + col


def _pair_alpha(means2d: Tensor, conics: Tensor, opacities: Tensor, g: Tensor, pix: Tensor, width: int):
    """Per pair: offset d = mean − pixel centre [P, 2], unclamped o·exp(−σ) [P], and alpha [P]
    (clamped at 0.999, zero where σ < 0 or alpha < 1/255)."""
    dt = means2d.dtype
    d = means2d[g] - torch.stack((pix % width, torch.div(pix, width, rounding_mode="floor")), -1).to(dt) - 0.5
    c = conics[g]
    sigma = 0.5 * (c[:, 0] * d[:, 0] ** 2 + c[:, 2] * d[:, 1] ** 2) + c[:, 1] * d[:, 0] * d[:, 1]
    raw = opacities[g] * torch.exp(-sigma)
    alpha = torch.clamp_max(raw, ALPHA_MAX)
    alpha = torch.where((sigma >= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros((), dtype=dt))
    return d, raw, alpha


def _segments(pix: Tensor) -> tuple[Tensor, Tensor]:
    """Start index and length of each run of equal values in sorted `pix`."""
    _, counts = torch.unique_consecutive(pix, return_counts=True)
    return torch.cumsum(counts, 0) - counts, counts


def _contributing_pairs(means2d, conics, opacities, rows, width: int, height: int, budget: int):
    """(gaussian, pixel) pairs that contribute, found chunk by chunk in depth order so that
    pixels whose transmittance is spent stop costing anything (heavy overdraw).

    rows: output of `_row_spans` (depth-ordered). -> (g [P], pix [P]) in depth order per pixel.
    """
    gid, y, x0, ncols = rows
    n_pix = width * height
    log_T = torch.zeros(n_pix, dtype=torch.float64, device=gid.device)
    done = torch.zeros(n_pix, dtype=torch.bool, device=gid.device)
    kept_g, kept_pix = [], []
    ends = torch.cumsum(ncols, 0)
    start_row = 0
    while start_row < gid.shape[0]:
        base = int(ends[start_row - 1]) if start_row else 0
        stop_row = int(torch.searchsorted(ends, base + budget, right=True))
        stop_row = max(stop_row, start_row + 1)
        sl = slice(start_row, stop_row)
        start_row = stop_row
        cg, cy, cx0, cn = gid[sl], y[sl], x0[sl], ncols[sl]
        # Drop rows whose pixels are all done (prefix sums of not-done pixels along each row).
        open_cs = torch.nn.functional.pad(torch.cumsum((~done).reshape(height, width).int(), 1), (1, 0))
        lo = cx0.clamp(0, width)
        live_row = (cn > 0) & (open_cs[cy, (lo + cn).clamp_max(width)] - open_cs[cy, lo] > 0)
        g, pix = _expand_rows(cg[live_row], cy[live_row], cx0[live_row], cn[live_row], width)
        _, _, alpha = _pair_alpha(means2d, conics, opacities, g, pix, width)
        ok = (alpha > 0) & ~done[pix]
        g, pix, alpha = g[ok], pix[ok], alpha[ok]
        pix, order = torch.sort(pix, stable=True)
        g, alpha = g[order], alpha[order]
        seg_start, seg_counts = _segments(pix)
        log1m = torch.log1p(-alpha.to(torch.float64))
        T = torch.exp(log_T[pix] + _segment_cumsum_exclusive(log1m, seg_start, seg_counts))
        alive = T * (1 - alpha) > TRANSMITTANCE_MIN
        done[pix[~alive]] = True
        log_T.index_add_(0, pix[alive], log1m[alive])
        kept_g.append(g[alive])
        kept_pix.append(pix[alive])
    g, pix = torch.cat(kept_g), torch.cat(kept_pix)
    pix, order = torch.sort(pix, stable=True)
    return g[order], pix


def _segment_cumsum_exclusive(x: Tensor, seg_start: Tensor, seg_counts: Tensor) -> Tensor:
    """Exclusive cumulative sum within consecutive segments. x: [P] float64 -> [P]."""
    excl = torch.cumsum(x, 0) - x
    return excl - excl[seg_start].repeat_interleave(seg_counts)


class _Composite(torch.autograd.Function):
    """Per-pair compositing with a hand-derived backward (autograd through a generic graph of
    [P]-sized temporaries is several times slower on CPU).

    For pixel p with pairs i in depth order: w_i = α_i T_i, T_i = Π_{j<i} (1 − α_j),
    out_p = Σ w_i v_i, acc_p = Σ w_i. With e_i = <∂L/∂out_p, v_i> + ∂L/∂acc_p:
    ∂L/∂α_i = e_i T_i − (Σ_{k>i} e_k w_k) / (1 − α_i).
    """

    @staticmethod
    def forward(ctx, means2d, conics, opacities, values, g, pix, width, height, absgrad_buf):
        dt = means2d.dtype
        image = values.new_zeros((height * width, values.shape[-1]))
        acc = values.new_zeros(height * width)
        if g.numel() == 0:
            ctx.empty = True
            ctx.save_for_backward(means2d, conics, opacities, values)
            return image, acc
        ctx.empty = False
        d, raw, alpha = _pair_alpha(means2d, conics, opacities, g, pix, width)
        seg_start, seg_counts = _segments(pix)
        T = torch.exp(_segment_cumsum_exclusive(torch.log1p(-alpha.to(torch.float64)), seg_start, seg_counts)).to(dt)
        w = alpha * T
        w = torch.where(T * (1 - alpha) > TRANSMITTANCE_MIN, w, torch.zeros((), dtype=dt))
        image.index_add_(0, pix, w[:, None] * values[g])
        acc.index_add_(0, pix, w)
        # dα/dσ and dα/do vanish where alpha was clamped or rejected.
        live = (alpha > 0) & (raw < ALPHA_MAX)
        ctx.save_for_backward(means2d, conics, opacities, values, g, pix, d, alpha, T, w, live, seg_start, seg_counts)
        ctx.absgrad_buf = absgrad_buf
        return image, acc

    @staticmethod
    def backward(ctx, d_image, d_acc):
        if ctx.empty:
            return tuple(torch.zeros_like(t) for t in ctx.saved_tensors) + (None,) * 5
        means2d, conics, opacities, values, g, pix, d, alpha, T, w, live, seg_start, seg_counts = ctx.saved_tensors
        dI = d_image[pix]  # [P, D]
        val = values[g]
        e = (dI * val).sum(-1) + d_acc[pix]
        ew = (e * w).to(torch.float64)
        # Σ_{k>i} e_k w_k within the pixel: segment total minus inclusive prefix.
        incl = _segment_cumsum_exclusive(ew, seg_start, seg_counts) + ew
        total = incl[seg_start + seg_counts - 1].repeat_interleave(seg_counts)
        suffix = (total - incl).to(w.dtype)
        d_alpha = (e * T * (w > 0) - suffix / (1 - alpha)) * live
        # α = o exp(−σ): ∂α/∂o = α/o, ∂α/∂σ = −α.
        op = opacities[g]
        d_op = d_alpha * alpha / op
        d_sigma = -d_alpha * alpha
        c = conics[g]
        dx, dy = d[:, 0], d[:, 1]
        d_m2d = torch.stack((c[:, 0] * dx + c[:, 1] * dy, c[:, 2] * dy + c[:, 1] * dx), -1) * d_sigma[:, None]
        d_con = torch.stack((0.5 * dx * dx, dx * dy, 0.5 * dy * dy), -1) * d_sigma[:, None]
        if ctx.absgrad_buf is not None:
            ctx.absgrad_buf.index_add_(0, g, d_m2d.abs())
        grad_m2d = torch.zeros_like(means2d).index_add_(0, g, d_m2d)
        grad_con = torch.zeros_like(conics).index_add_(0, g, d_con)
        grad_op = torch.zeros_like(opacities).index_add_(0, g, d_op)
        grad_val = torch.zeros_like(values).index_add_(0, g, w[:, None] * dI)
        return grad_m2d, grad_con, grad_op, grad_val, None, None, None, None, None


def composite(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    values: Tensor,
    depths: Tensor,
    radii: Tensor,
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
    means2d_absgrad: Optional[Tensor] = None,
    pair_budget: int = 1_000_000,
) -> tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of one camera's projected Gaussians.

    means2d: [N, 2] pixels; conics: [N, 3] (a, b, c of the inverse 2D covariance [[a, b], [b, c]]);
    opacities: [N]; values: [N, D] per-Gaussian channels to composite; depths: [N] camera z (sort key);
    radii: [N] int, 0 = culled.
    means2d_absgrad: optional [N, 2] buffer; after backward it holds Σ over pixels of |∂L/∂means2d|.
    pair_budget: above this many candidate (pixel, Gaussian) pairs, and when overdraw is heavy or the
    pairs exceed 8x this, a chunked visibility pass first drops the pairs behind saturated pixels
    (bounds memory; same result).
    -> (image [H, W, D], alpha [H, W, 1]), both differentiable w.r.t. means2d, conics, opacities, values.
    """
    D = values.shape[-1]
    with torch.no_grad():
        ids = ((radii > 0) & (opacities >= ALPHA_MIN)).nonzero().squeeze(-1)
        # Depth order first; stable sorts by pixel below keep it within each pixel.
        ids = ids[torch.sort(depths[ids], stable=True).indices]
        m2d, con, op = means2d[ids], conics[ids], opacities[ids]
        rows = _row_spans(m2d, con, op, radii[ids], width, height, tile_size)
        n_pairs = int(rows[3].sum())
        # The visibility pass pays off under heavy overdraw (pairs hidden behind saturated pixels)
        # and bounds memory; otherwise one pass over all candidates is faster.
        if n_pairs <= pair_budget or (n_pairs <= 8 * pair_budget and n_pairs < OVERDRAW_FOR_VISIBILITY_PASS * width * height):
            local, pix = _expand_rows(*rows, width)
            pix, order = torch.sort(pix, stable=True)
            local = local[order]
        else:
            local, pix = _contributing_pairs(m2d, con, op, rows, width, height, pair_budget)
        g = ids[local]
    image, acc = _Composite.apply(means2d, conics, opacities, values.to(means2d.dtype), g, pix, width, height, means2d_absgrad)
    return image.reshape(height, width, D), acc.reshape(height, width, 1)
