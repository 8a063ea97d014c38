#!/usr/bin/env python
"""Relevancy heat maps of a text query over a capture's images, from dense CLIP features.

For a user with CLIP weights (open_clip's cache or --weights): encodes the images of a
nerfstudio-format capture (transforms.json + images) with the `openclip` encoder (features cached
under OUTPUT/features), computes LERF relevancy of --query per pixel against the canonical
negatives, writes OUTPUT/relevancy_<frame>.png (heat map over the image) and prints per-image
statistics. It is a tool to look at; it measures nothing about CLIP's quality.

    .venv/bin/python scripts/check_clip_relevancy.py /work/shared/data/fox --images-dir images_8 --query fox
    HF_HUB_OFFLINE=1 ... : never download; without weights it stops with EncoderWeightsMissing (exit 2).
    --random-weights: the same pipeline with untrained weights (plumbing only; the maps mean nothing).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path, PurePosixPath

import numpy as np
import torch

from siren_ns.images import save_png
from siren_ns.semantics import (
    CANONICAL_NEGATIVES,
    EncoderWeightsMissing,
    FeatureCache,
    get_encoder,
    read_image,
    relevancy,
    upsample,
)


def capture_images(data: Path, images_dir: str | None) -> list[Path]:
    """Image files of a nerfstudio capture, in transforms.json order; `images_dir` replaces the
    first folder of each frame's file_path (e.g. images -> images_8)."""
    meta_path = data / "transforms.json"
    try:
        frames = json.loads(meta_path.read_text())["frames"]
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"{meta_path}: not a nerfstudio transforms.json with frames ({e})")
    paths = []
    for fr in frames:
        rel = PurePosixPath(fr["file_path"])
        if images_dir is not None:
            rel = PurePosixPath(images_dir, *rel.parts[1:]) if len(rel.parts) > 1 else PurePosixPath(images_dir, rel)
        paths.append(data / rel)
    return paths


def heat_overlay(image: torch.Tensor, rel: torch.Tensor) -> torch.Tensor:
    """image [H, W, 3] in [0, 1], relevancy [H, W] in [0, 1] -> [H, W, 3]: relevancy 0.5 → 1 in
    a red-yellow ramp over a darkened image (below 0.5: the query loses to some negative)."""
    a = ((rel - 0.5) / 0.5).clamp(0, 1)
    heat = torch.stack((torch.ones_like(a), a, torch.zeros_like(a)), -1)
    a = a[..., None]
    return (0.5 * image * (1 - a) + a * heat).clamp(0, 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="capture folder with transforms.json")
    ap.add_argument("--query", required=True, help="text query, e.g. 'fox'")
    ap.add_argument("--images-dir", default=None, help="image folder replacing 'images' in file_path (e.g. images_8)")
    ap.add_argument("--output-dir", type=Path, default=Path("clip_relevancy"))
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--model", default="ViT-B-16")
    ap.add_argument("--pretrained", default="laion2b_s34b_b88k", help="open_clip pretrained tag")
    ap.add_argument("--weights", type=Path, default=None, help="local open_clip checkpoint file")
    ap.add_argument("--clip-cache-dir", type=Path, default=None, help="open_clip / Hugging Face cache to look in")
    ap.add_argument("--short-side", type=int, default=448)
    ap.add_argument("--no-download", action="store_true", help="never download weights")
    ap.add_argument("--random-weights", action="store_true", help="untrained weights: plumbing check only")
    args = ap.parse_args(argv)

    try:
        encoder = get_encoder(
            "openclip",
            model=args.model,
            pretrained=None if args.random_weights else args.pretrained,
            weights=args.weights,
            cache_dir=args.clip_cache_dir,
            allow_download=not args.no_download,
            short_side=args.short_side,
        )
    except EncoderWeightsMissing as e:
        print(f"EncoderWeightsMissing: {e}", file=sys.stderr)
        return 2
    paths = capture_images(args.data, args.images_dir)[: args.max_images]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        print(f"{len(missing)} image(s) missing, e.g. {missing[0]}", file=sys.stderr)
        return 1
    print(f"encoder: {encoder.settings()}")
    if args.random_weights:
        print("RANDOM WEIGHTS: the heat maps below test the pipeline only; they mean nothing.")

    t0 = time.perf_counter()
    fmaps = FeatureCache(args.output_dir / "features").get(paths, encoder)
    t_feat = time.perf_counter() - t0
    text = encoder.encode_text([args.query, *CANONICAL_NEGATIVES])
    query, negatives = text[0], text[1:]

    rows = []
    for path, fmap in zip(paths, fmaps):
        image = read_image(path)
        H, W = image.shape[:2]
        rel = relevancy(upsample(fmap, H, W), query, negatives)  # [H, W]
        save_png(args.output_dir / f"relevancy_{path.stem}.png", heat_overlay(image, rel))
        r = rel.flatten()
        rows.append((path.name, r.mean().item(), torch.quantile(r, 0.95).item(), r.max().item(), (r > 0.5).float().mean().item()))

    print(f"query {args.query!r}, negatives {list(CANONICAL_NEGATIVES)}; features {t_feat:.1f} s for {len(paths)} images")
    print(f"{'image':>16} {'mean':>6} {'p95':>6} {'max':>6} {'>0.5':>6}")
    for name, mean, p95, mx, frac in rows:
        print(f"{name:>16} {mean:6.3f} {p95:6.3f} {mx:6.3f} {frac:6.1%}")
    arr = np.array([r[1:] for r in rows])
    print(f"{'all (mean)':>16} " + " ".join(f"{v:6.3f}" if i < 3 else f"{v:6.1%}" for i, v in enumerate(arr.mean(0))))
    print(f"heat maps: {args.output_dir}/relevancy_*.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
