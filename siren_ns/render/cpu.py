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
import warnings
from typing import Optional

import torch
from torch import Tensor

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
TRANSMITTANCE_MIN = 1e-4
TILE_SIZE = 16
# Raised once per process by the first sparse CSR tensor; `_pixel_sums` uses only its stable product with a dense
# matrix.
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state", category=UserWarning)
OVERDRAW_FOR_VISIBILITY_PASS = 64
"""Candidate pairs per pixel above which `composite` first drops pairs behind saturated pixels."""
VISIBILITY_CHUNK_PER_PIXEL = 16
"""The visibility pass takes the pairs in depth-ordered chunks of at most this many per pixel: the front chunks
saturate most pixels, so the rows behind them drop out sooner (a 90k-Gaussian map's 16 free-space views of
128×96, 2 cores: 3.45 → 2.34 s against chunks of the whole pair budget; 4 per pixel 3.13 s, 32 2.40 s)."""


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
    gid = torch.repeat_interleave(nrows)
    y = y0.index_select(0, gid) + _ranks_within(nrows, gid.shape[0])
    # In row y, ½(a dx² + 2b dx dy + c dy²) <= L with dx = mx - (x + ½), dy = my - (y + ½).
    per_row = lambda t: t.index_select(0, gid)  # noqa: E731
    dy = per_row(m[:, 1]) - y.to(m.dtype) - 0.5
    ag, bg = per_row(a).clamp_min(1e-12), per_row(b)
    disc = (bg * dy) ** 2 - ag * (per_row(cc) * dy * dy - 2 * per_row(L))
    half = torch.sqrt(disc.clamp_min(0)) / ag
    mid = per_row(m[:, 0]) + bg * dy / ag
    x0 = torch.maximum(per_row(tx0), torch.ceil(mid - half - eps - 0.5)).long()
    x1 = torch.minimum(per_row(tx1), torch.floor(mid + half + eps - 0.5)).long()
    ncols = torch.where(disc >= 0, (x1 - x0 + 1).clamp_min(0), torch.zeros_like(x0))
    return gid, y, x0, ncols


def _ranks_within(counts: Tensor, total: int) -> Tensor:
    """0, 1, .., counts[0] - 1, 0, 1, .., counts[1] - 1, ... [total] (total = counts.sum())."""
    starts = torch.cumsum(counts, 0) - counts
    return torch.arange(total, device=counts.device) - torch.repeat_interleave(starts, counts, output_size=total)


def _expand_rows(gid: Tensor, y: Tensor, x0: Tensor, ncols: Tensor, width: int) -> tuple[Tensor, Tensor]:
    """Row spans -> (gaussian [P], pixel index y * width + x [P]), in row order."""
    total = int(ncols.sum())
    rid = torch.repeat_interleave(ncols, output_size=total)
    first_pixel_minus_rank = y * width + x0 - (torch.cumsum(ncols, 0) - ncols)
    pix = first_pixel_minus_rank.index_select(0, rid) + torch.arange(total, device=gid.device)
    return gid.index_select(0, rid), pix


def _sort_by_pixel(pix: Tensor, n_pix: int) -> tuple[Tensor, Tensor]:
    """Stable sort of pixel indices (int32 keys where they fit: about twice as fast on CPU) -> (sorted, order).
    The sorted keys come from the sort itself, not from a gather through `order` (a fine-stage render of 12
    views at 320×240, 2 cores: 2.44 → 2.14 s, the same image)."""
    keys = pix.int() if n_pix < 2**31 else pix
    sorted_keys, order = torch.sort(keys, stable=True)
    return sorted_keys.long(), order


def _pair_alpha(means2d: Tensor, conics: Tensor, opacities: Tensor, g: Tensor, pix: Tensor, width: int, n_pix: int,
                offsets: bool = True):
    """Per pair: offset d = mean − pixel centre [P, 2] (None unless `offsets`), unclamped o·exp(−σ) [P], and alpha
    [P] (clamped at 0.999, zero where σ < 0 or alpha < 1/255). n_pix: the image's pixels (pix < n_pix)."""
    dt = means2d.dtype
    # One gather into contiguous rows: per-pair columns of a [P, 6] gather are strided, and elementwise ops on
    # strided operands run unvectorised (a 320×240 view's 1M pairs, 2 cores: 44 → 34 ms for this function).
    mx, my, a, b, c, o = torch.cat((means2d, conics, opacities[:, None]), 1).T.index_select(1, g)
    # The pixel centres as a gather from per-pixel tables: int64 division per pair costs twice as much.
    index = torch.arange(n_pix, device=pix.device)
    px = torch.remainder(index, width).to(dt).index_select(0, pix)
    py = torch.div(index, width, rounding_mode="floor").to(dt).index_select(0, pix)
    dx, dy = mx - px - 0.5, my - py - 0.5
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    raw = o * torch.exp(-sigma)
    alpha = torch.clamp_max(raw, ALPHA_MAX)
    alpha = torch.where((sigma >= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros((), dtype=dt))
    return (torch.stack((dx, dy), -1) if offsets else None), raw, alpha


def _pixel_starts(pix: Tensor, n_pix: int) -> Tensor:
    """Row pointers of sorted `pix` [P]: pixel p's pairs are [starts[p], starts[p + 1]) -> [n_pix + 1] int64."""
    return torch.nn.functional.pad(torch.cumsum(torch.bincount(pix, minlength=n_pix), 0), (1, 0))


def _cumsum_from_zero(x: Tensor) -> Tensor:
    """[0, x0, x0 + x1, ..., Σx] for x [P] -> [P + 1]."""
    c = x.new_empty(len(x) + 1)
    c[0] = 0
    torch.cumsum(x, 0, out=c[1:])
    return c


def _pixel_exclusive_cumsum(x: Tensor, pix: Tensor, starts: Tensor) -> Tensor:
    """Exclusive cumulative sum of x [P] (float64) within each pixel's run of sorted `pix` [P] (`_pixel_starts`)
    -> [P]."""
    c = _cumsum_from_zero(x)
    # Each pixel's running sum at its first pair, gathered per pixel and then per pair: one gather of P, not two.
    return c[:-1] - c.index_select(0, starts[:-1]).index_select(0, pix)


def _pixel_sums(values: Tensor, g: Tensor, w: Tensor, pix: Tensor, starts: Tensor) -> Tensor:
    """Σ over each pixel's pairs of w · values[g]: values [N, D]; g, w, pix [P] sorted by pixel -> [n_pix, D].
    On a CPU as a sparse (pixel × Gaussian) CSR product, which sums in pair order like a scatter but several
    times faster (2M pairs of 4 channels, 2 cores: 3.5 ms against 16 ms); a scatter elsewhere."""
    n_pix = len(starts) - 1
    if values.device.type != "cpu":
        return _pixel_sums_scattered(values, g, w, pix, n_pix)
    weights = torch.sparse_csr_tensor(starts, g, w, size=(n_pix, len(values)), check_invariants=False)
    return weights @ values


def _pixel_sums_scattered(values: Tensor, g: Tensor, w: Tensor, pix: Tensor, n_pix: int) -> Tensor:
    """`_pixel_sums` by a scatter, in any order of the pairs -> [n_pix, D]."""
    return values.new_zeros(n_pix, values.shape[-1]).index_add_(0, pix, w[:, None] * values.index_select(0, g))


def _pair_weights(means2d: Tensor, conics: Tensor, opacities: Tensor, g: Tensor, pix: Tensor, starts: Tensor,
                  width: int, offsets: bool = True):
    """`_pair_alpha`'s (d, raw, alpha), the transmittance T before each pair and its blending weight w = α T (0 from
    the pair that would take T below 1e-4 on) [P]; pairs sorted by pixel, depth-ordered within each."""
    dt = means2d.dtype
    d, raw, alpha = _pair_alpha(means2d, conics, opacities, g, pix, width, len(starts) - 1, offsets)
    T = torch.exp(_pixel_exclusive_cumsum(torch.log1p(-alpha.to(torch.float64)), pix, starts)).to(dt)
    w = torch.where(T * (1 - alpha) > TRANSMITTANCE_MIN, alpha * T, torch.zeros((), dtype=dt))
    return d, raw, alpha, T, w


def _contributing_pairs(means2d, conics, opacities, rows, width: int, height: int, budget: int):
    """(gaussian, pixel) pairs that contribute, found chunk by chunk in depth order so that
    pixels whose transmittance is spent stop costing anything (heavy overdraw).

    rows: output of `_row_spans` (depth-ordered), its Gaussians indexing means2d, conics and opacities.
    -> (g [P], pix [P]) in depth order per pixel.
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
        _, _, alpha = _pair_alpha(means2d, conics, opacities, g, pix, width, n_pix, offsets=False)
        ok = ((alpha > 0) & ~done.index_select(0, pix)).nonzero().squeeze(-1)
        g, pix, alpha = g.index_select(0, ok), pix.index_select(0, ok), alpha.index_select(0, ok)
        pix, order = _sort_by_pixel(pix, n_pix)
        g, alpha = g.index_select(0, order), alpha.index_select(0, order)
        log1m = torch.log1p(-alpha.to(torch.float64))
        T = torch.exp(log_T.index_select(0, pix) + _pixel_exclusive_cumsum(log1m, pix, _pixel_starts(pix, n_pix)))
        alive = T * (1 - alpha) > TRANSMITTANCE_MIN
        done[pix[~alive]] = True
        log_T.index_add_(0, pix[alive], log1m[alive])
        kept_g.append(g[alive])
        kept_pix.append(pix[alive])
    g, pix = torch.cat(kept_g), torch.cat(kept_pix)
    pix, order = _sort_by_pixel(pix, n_pix)
    return g.index_select(0, order), pix


class _Composite(torch.autograd.Function):
    """Per-pair compositing with a hand-derived backward (autograd through a generic graph of
    [P]-sized temporaries is several times slower on CPU).

    For pixel p with pairs i in depth order: w_i = α_i T_i, T_i = Π_{j<i} (1 − α_j),
    out_p = Σ w_i v_i, acc_p = Σ w_i. With e_i = <∂L/∂out_p, v_i> + ∂L/∂acc_p:
    ∂L/∂α_i = e_i T_i − (Σ_{k>i} e_k w_k) / (1 − α_i).
    """

    @staticmethod
    def forward(ctx, means2d, conics, opacities, values, g, pix, width, height, absgrad_buf):
        if g.numel() == 0:
            ctx.empty = True
            ctx.save_for_backward(means2d, conics, opacities, values)
            return values.new_zeros((height * width, values.shape[-1])), values.new_zeros(height * width)
        ctx.empty = False
        starts = _pixel_starts(pix, height * width)
        grads = any(ctx.needs_input_grad[:4])  # renders without autograd skip what only the backward reads
        d, raw, alpha, T, w = _pair_weights(means2d, conics, opacities, g, pix, starts, width, offsets=grads)
        # One product gives the image and, from a column of ones, the accumulated alpha.
        summed = _pixel_sums(torch.cat((values, values.new_ones(len(values), 1)), 1), g, w, pix, starts)
        image, acc = summed[:, :-1], summed[:, -1]
        # dα/dσ and dα/do vanish where alpha was clamped or rejected.
        live = (alpha > 0) & (raw < ALPHA_MAX) if grads else None
        ctx.save_for_backward(means2d, conics, opacities, values, g, pix, starts, d, alpha, T, w, live)
        ctx.absgrad_buf = absgrad_buf
        return image, acc

    @staticmethod
    def backward(ctx, d_image, d_acc):
        if ctx.empty:
            return tuple(torch.zeros_like(t) for t in ctx.saved_tensors) + (None,) * 5
        means2d, conics, opacities, values, g, pix, starts, d, alpha, T, w, live = ctx.saved_tensors
        dI = d_image.index_select(0, pix)  # [P, D]
        e = (dI * values.index_select(0, g)).sum(-1) + d_acc.index_select(0, pix)
        # Σ_{k>i} e_k w_k within the pixel: the running sum at the pixel's end minus the one after i.
        c = _cumsum_from_zero((e * w).to(torch.float64))
        suffix = (c.index_select(0, starts[1:]).index_select(0, pix) - c[1:]).to(w.dtype)
        d_alpha = (e * T * (w > 0) - suffix / (1 - alpha)) * live
        # α = o exp(−σ): ∂α/∂o = α/o, ∂α/∂σ = −α.
        c_o = torch.cat((conics, opacities[:, None]), 1).index_select(0, g)
        d_sigma = -d_alpha * alpha
        dx, dy = d[:, 0], d[:, 1]
        # One scatter of [P, 6] per-pair gradients (means2d, conics, opacity) instead of three.
        dxs, dys = dx * d_sigma, dy * d_sigma
        per_pair = torch.empty(len(g), 6, dtype=dxs.dtype, device=dxs.device)
        per_pair[:, 0] = c_o[:, 0] * dxs + c_o[:, 1] * dys
        per_pair[:, 1] = c_o[:, 2] * dys + c_o[:, 1] * dxs
        per_pair[:, 2] = 0.5 * dx * dxs
        per_pair[:, 3] = dx * dys
        per_pair[:, 4] = 0.5 * dy * dys
        per_pair[:, 5] = d_alpha * alpha / c_o[:, 3]
        if ctx.absgrad_buf is not None:
            ctx.absgrad_buf.index_add_(0, g, per_pair[:, :2].abs())
        grads = per_pair.new_zeros(len(means2d), 6).index_add_(0, g, per_pair)
        grad_val = torch.zeros_like(values).index_add_(0, g, w[:, None] * dI)
        return grads[:, :2], grads[:, 2:5], grads[:, 5], grad_val, None, None, None, None, None


@torch.no_grad()
def _pairs(means2d, conics, opacities, depths, radii, width: int, height: int, tile_size: int, pair_budget: int):
    """The (gaussian [P], pixel y * width + x [P]) pairs to composite, sorted by pixel, depth-ordered within each
    (see `composite`)."""
    ids = ((radii > 0) & (opacities >= ALPHA_MIN)).nonzero().squeeze(-1)
    # Depth order first; stable sorts by pixel below keep it within each pixel.
    ids = ids[torch.sort(depths[ids], stable=True).indices]
    m2d, con, op = means2d[ids], conics[ids], opacities[ids]
    local_row, y, x0, ncols = _row_spans(m2d, con, op, radii[ids], width, height, tile_size)
    rows = (ids.index_select(0, local_row), y, x0, ncols)
    n_pairs = int(ncols.sum())
    # The visibility pass pays off under heavy overdraw (pairs hidden behind saturated pixels)
    # and bounds memory; otherwise one pass over all candidates is faster.
    if n_pairs <= pair_budget or (n_pairs <= 8 * pair_budget and n_pairs < OVERDRAW_FOR_VISIBILITY_PASS * width * height):
        g, pix = _expand_rows(*rows, width)
        pix, order = _sort_by_pixel(pix, width * height)
        g = g.index_select(0, order)
    else:
        chunk = min(pair_budget, VISIBILITY_CHUNK_PER_PIXEL * width * height)
        g, pix = _contributing_pairs(means2d, conics, opacities, rows, width, height, chunk)
    return g, pix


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
    g, pix = _pairs(means2d, conics, opacities, depths, radii, width, height, tile_size, pair_budget)
    image, acc = _Composite.apply(means2d, conics, opacities, values.to(means2d.dtype), g, pix, width, height, means2d_absgrad)
    return image.reshape(height, width, D), acc.reshape(height, width, 1)


@torch.no_grad()
def blend_weights(means2d: Tensor, conics: Tensor, opacities: Tensor, depths: Tensor, radii: Tensor, width: int,
                  height: int, tile_size: int = TILE_SIZE,
                  pair_budget: int = 1_000_000) -> tuple[Tensor, Tensor, Tensor]:
    """The weights with which `composite` blends each Gaussian into each pixel, without compositing anything.

    Inputs as `composite`'s. -> (gaussian [P], pixel y * width + x [P], weight w = α T [P]), the pairs with w > 0;
    Σ over a Gaussian's pairs of w F(pix) is the gradient of Σ_p <F(p), composited(p)> w.r.t. its channels.
    """
    g, pix = _pairs(means2d, conics, opacities, depths, radii, width, height, tile_size, pair_budget)
    w = _pair_weights(means2d, conics, opacities, g, pix, _pixel_starts(pix, width * height), width, offsets=False)[4]
    keep = (w > 0).nonzero().squeeze(-1)
    return g.index_select(0, keep), pix.index_select(0, keep), w.index_select(0, keep)
