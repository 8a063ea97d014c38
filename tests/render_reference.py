"""Slow, obvious per-pixel reference of gsplat 1.4.0's compositing, for tests only."""

from __future__ import annotations

import math

import torch


def reference_composite(means2d, conics, opacities, values, depths, radii, width, height, tile_size=16, per_pixel_means2d=None):
    """Loop over pixels; for each, walk the depth-sorted Gaussians of its tile front to back.

    means2d [N, 2], conics [N, 3], opacities [N], values [N, D], depths [N], radii [N].
    per_pixel_means2d: optional [H*W, N, 2] leaf tensor used instead of means2d for each pixel
    (to measure per-pixel gradients, e.g. gsplat's absgrad).
    -> image [H, W, D], alpha [H, W, 1]
    """
    N, D = values.shape
    order = torch.sort(depths.detach(), stable=True).indices
    r = radii.to(torch.float64)
    m = means2d.detach().to(torch.float64)
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    tmin = torch.stack(
        (torch.floor((m[:, 0] - r) / tile_size).clamp(0, tw), torch.floor((m[:, 1] - r) / tile_size).clamp(0, th)), -1
    )
    tmax = torch.stack(
        (torch.ceil((m[:, 0] + r) / tile_size).clamp(0, tw), torch.ceil((m[:, 1] + r) / tile_size).clamp(0, th)), -1
    )
    pixels_out, alpha_out = [], []
    for y in range(height):
        for x in range(width):
            tx, ty = x // tile_size, y // tile_size
            m2d = means2d if per_pixel_means2d is None else per_pixel_means2d[y * width + x]
            T = torch.ones((), dtype=values.dtype)
            out = torch.zeros(D, dtype=values.dtype)
            acc = torch.zeros((), dtype=values.dtype)
            for i in order.tolist():
                if radii[i] <= 0:
                    continue
                if not (tmin[i, 0] <= tx < tmax[i, 0] and tmin[i, 1] <= ty < tmax[i, 1]):
                    continue
                dx = m2d[i, 0] - (x + 0.5)
                dy = m2d[i, 1] - (y + 0.5)
                a, b, c = conics[i]
                sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                alpha = torch.clamp_max(opacities[i] * torch.exp(-sigma), 0.999)
                if sigma < 0 or alpha < 1.0 / 255.0:
                    continue
                next_T = T * (1 - alpha)
                if next_T <= 1e-4:
                    break
                out = out + alpha * T * values[i]
                acc = acc + alpha * T
                T = next_T
            pixels_out.append(out)
            alpha_out.append(acc)
    return torch.stack(pixels_out).reshape(height, width, D), torch.stack(alpha_out).reshape(height, width, 1)
