#!/usr/bin/env python3
"""Time per training iteration: our semantic-splatfacto against nerfstudio's stock splatfacto.

Both are trained through nerfstudio's own Trainer (TrainerConfig.setup(); trainer.setup();
trainer.train(), vis="tensorboard", as ns-train does) on the same data, downscale factor, seed and
number of iterations. Each method runs in its own subprocess, so that its peak GPU memory is its own.

Timed: from the first BEFORE_TRAIN_ITERATION callback to the last AFTER_TRAIN_ITERATION callback of
every step (pipeline callbacks, forward, loss, backward, optimizer steps, densification), with
torch.cuda.synchronize() at both ends; mean (and median) over the steps after --warmup. The one-off
set-up (image loading and undistortion, our 2D feature extraction, into a fresh cache) is timed
separately and not counted. `loop_ms` is the wall time from one step's start to the next's, which
also holds nerfstudio's logging and eval checks.

Peak memory: torch.cuda.max_memory_allocated, reset after set-up (`peak_train_mib`: the largest of
every step's own peak, the peaks between steps and the peak after the last step, which holds the
final checkpoint's save); the peak of set-up alone is `peak_setup_mib`. Per window, the largest step
peak (`windows[...].peak_mib`); `memory.top_steps` names the steps with the highest peaks.

    python scripts/bench_train.py --data /path/to/fox --downscale 4 --iters 600 --json out.json
    python scripts/bench_train.py --device cpu --data fox --downscale 8 --iters 5   # ours only

Stock splatfacto calls .cuda(), so on a CPU only semantic-splatfacto runs.

Diagnostics (CUDA), on the last steps, which are then left out of the timing: `--sync-steps M`
counts the host-device synchronisations per step (torch.cuda.set_sync_debug_mode, with the source
lines that caused them), and `--profile K` runs torch.profiler over the last K steps and writes the
top operators and kernels, launch and sync counts per step (and a gzipped Chrome trace with
--trace) into `--profile-dir`. `--memory-steps K` (CUDA) records the allocator's history over K
steps (from `--memory-from`, default just before the sync-counted steps; those steps are not timed
either) and reports what is alive at that window's peak: the persistent part (parameters, gradients
and optimizer state per optimizer group, cached images and features) and the allocations made inside
the window, grouped by the Python line that made them (`diagnostics.memory_window`, and a table
`memory_<method><tag>.txt` in `--profile-dir`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from copy import deepcopy
from pathlib import Path

METHODS = ("splatfacto", "semantic-splatfacto")
BIG = 10**9


def _parse(value: str):
    for cast in (int, float):
        try:
            return cast(value)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(value.lower(), value)


def build_config(method: str, data: Path, downscale: int, iters: int, device: str, out_dir: Path,
                 cache_dir: Path, seed: int, encoder: str, model_sets=(), opt_sets=()):
    if method == "splatfacto":
        from nerfstudio.configs.method_configs import method_configs

        cfg = deepcopy(method_configs["splatfacto"])
    elif method == "semantic-splatfacto":
        from siren_ns.method.config import semantic_splatfacto_config

        cfg = semantic_splatfacto_config()
        cfg.pipeline.datamanager.feature_cache_dir = cache_dir
        cfg.pipeline.datamanager.encoder = encoder
        for kv in model_sets:
            key, value = kv.split("=", 1)
            if not hasattr(cfg.pipeline.model, key):
                raise ValueError(f"--set {kv}: the model config has no field {key!r}")
            setattr(cfg.pipeline.model, key, _parse(value))
    else:
        raise ValueError(method)
    for kv in opt_sets:  # GROUP.FIELD=VALUE on an optimizer config, e.g. semantic_field.fused=false
        key, value = kv.split("=", 1)
        group, name = key.split(".", 1)
        opt = cfg.optimizers[group]["optimizer"]
        if not hasattr(opt, name):
            raise ValueError(f"--opt {kv}: the {group} optimizer config has no field {name!r}")
        setattr(opt, name, _parse(value))
    cfg.machine.device_type = device
    cfg.machine.seed = seed
    cfg.machine.num_devices = 1
    cfg.max_num_iterations = iters
    cfg.steps_per_save = BIG
    cfg.steps_per_eval_batch = BIG
    cfg.steps_per_eval_image = BIG
    cfg.steps_per_eval_all_images = BIG
    cfg.save_only_latest_checkpoint = True
    cfg.vis = "tensorboard"
    cfg.viewer.quit_on_train_completion = True
    cfg.output_dir = out_dir
    cfg.data = data
    dm = cfg.pipeline.datamanager
    dm.data = data
    dm.dataparser.data = data
    dm.dataparser.downscale_factor = downscale
    return cfg


def _sync(device: str) -> None:
    if device == "cuda":
        import torch

        torch.cuda.synchronize()


class Diagnostics:
    """Sync counting (steps sync_from … prof_from − 1) and profiling (prof_from … iters − 1)."""

    def __init__(self, args, sync_from: int, prof_from: int):
        self.args, self.sync_from, self.prof_from = args, sync_from, prof_from
        self.syncs: dict[int, list] = {}
        self.prof = None
        self._warn_cm = None
        self._current = None

    def _on_warning(self, message, category, filename, lineno, file=None, line=None):
        import traceback

        text = str(message)
        if "synchroniz" not in text:
            return
        frames = [f for f in traceback.extract_stack()[:-1] if "warnings" not in f.filename]
        where = [f"{Path(f.filename).parent.name}/{Path(f.filename).name}:{f.lineno} {f.name}" for f in frames[-4:]]
        self.syncs.setdefault(self._current, []).append(" <- ".join(reversed(where)))

    def begin(self, step: int) -> None:
        import torch

        self._current = step
        if step == self.sync_from and self.prof_from > self.sync_from:
            import warnings

            self._warn_cm = warnings.catch_warnings()
            self._warn_cm.__enter__()
            warnings.simplefilter("always")
            warnings.showwarning = self._on_warning
            torch.cuda.set_sync_debug_mode("warn")
        if step == self.prof_from and self.args.profile:
            if self._warn_cm is not None:
                torch.cuda.set_sync_debug_mode(0)
                self._warn_cm.__exit__(None, None, None)
                self._warn_cm = None
            from torch.profiler import ProfilerActivity, profile

            acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.cuda.is_available() else [])
            self.prof = profile(activities=acts)
            self.prof.__enter__()

    def end(self, step: int) -> None:
        import torch

        if step == self.args.iters - 1:
            if self._warn_cm is not None:
                torch.cuda.set_sync_debug_mode(0)
                self._warn_cm.__exit__(None, None, None)
                self._warn_cm = None
            if self.prof is not None:
                if torch.cuda.is_available():
                    torch.cuda.synchronize()
                self.prof.__exit__(None, None, None)

    def summary(self) -> dict:
        out: dict = {}
        n_sync = self.prof_from - self.sync_from
        if n_sync > 0:
            from collections import Counter

            per_step = [len(self.syncs.get(s, [])) for s in range(self.sync_from, self.prof_from)]
            where = Counter(w for s in self.syncs.values() for w in s)
            out["syncs_per_step"] = per_step
            out["sync_sites"] = [{"count_per_step": c / n_sync, "stack": w} for w, c in where.most_common(25)]
        if self.prof is not None:
            out["profile"] = self._profile_summary()
        return out

    def _profile_summary(self) -> dict:
        import gzip
        import shutil

        k = self.args.profile
        events = self.prof.key_averages()

        def dev(e):
            return getattr(e, "self_device_time_total", None) or getattr(e, "self_cuda_time_total", 0)

        rows = [{"name": e.key, "count": e.count / k, "self_cpu_us": e.self_cpu_time_total / k,
                 "cpu_total_us": e.cpu_time_total / k, "self_device_us": dev(e) / k} for e in events]
        api = {r["name"]: r for r in rows if r["name"].startswith("cuda") or r["name"].startswith("cu")}
        kernels_us = sum(r["self_device_us"] for r in rows)
        launches = sum(r["count"] for n, r in api.items() if "Launch" in n)
        summary = {
            "steps": k,
            "device_time_per_step_us": kernels_us,
            "kernel_launches_per_step": launches,
            "runtime_api_per_step": {n: {"count": r["count"], "self_cpu_us": r["self_cpu_us"]} for n, r in
                                     sorted(api.items(), key=lambda kv: -kv[1]["self_cpu_us"])[:12]},
            "top_device": sorted(rows, key=lambda r: -r["self_device_us"])[:30],
            "top_cpu_ops": sorted([r for r in rows if r["name"] not in api], key=lambda r: -r["cpu_total_us"])[:40],
        }
        d = self.args.profile_dir
        if d is not None:
            d.mkdir(parents=True, exist_ok=True)
            stem = f"profile_{self.args.worker}{self.args.tag}"
            (d / f"{stem}.txt").write_text(
                events.table(sort_by="self_cuda_time_total", row_limit=40) + "\n\n"
                + events.table(sort_by="cpu_time_total", row_limit=60))
            if self.args.trace:
                raw = d / f"{stem}.trace.json"
                self.prof.export_chrome_trace(str(raw))
                with open(raw, "rb") as f_in, gzip.open(f"{raw}.gz", "wb") as f_out:
                    shutil.copyfileobj(f_in, f_out)
                raw.unlink()
        return summary


MIB = 2**20


def _nbytes(t) -> int:
    import torch

    return t.numel() * t.element_size() if torch.is_tensor(t) and t.is_cuda else 0


def memory_breakdown(trainer) -> dict:
    """MiB on the GPU now: per optimizer group its parameters, gradients and optimizer state; the
    datamanager's cached images and features; what is left of torch.cuda.memory_allocated."""
    import torch

    groups, known = {}, 0
    for name, opt in trainer.optimizers.optimizers.items():
        params = [p for g in opt.param_groups for p in g["params"]]
        row = {"param": sum(_nbytes(p) for p in params), "grad": sum(_nbytes(p.grad) for p in params),
               "state": sum(_nbytes(t) for st in opt.state.values() for t in st.values())}
        known += sum(row.values())
        groups[name] = {k: v / MIB for k, v in row.items()}
    dm = trainer.pipeline.datamanager
    data = {}
    for attr in ("cached_train", "cached_eval"):
        items = dm.__dict__.get(attr) or []
        data[attr] = sum(_nbytes(v) for d in items for v in d.values()) / MIB
    for attr in ("train_features", "eval_features"):
        data[attr] = sum(_nbytes(t) for t in dm.__dict__.get(attr) or []) / MIB
    known += sum(data.values()) * MIB
    total = torch.cuda.memory_allocated()
    return {"allocated": total / MIB, "groups": groups, "data": data, "other": (total - known) / MIB}


def analyse_memory_history(snapshot: dict, base: int, top: int = 25) -> dict:
    """The allocator trace of a window (torch.cuda.memory._snapshot()): replay it from `base` bytes
    allocated at its start, find its peak, and group the blocks allocated inside the window and still
    alive then by the line that allocated them (innermost frame, and the innermost frame in our code,
    nerfstudio's or gsplat's)."""
    from collections import defaultdict

    trace = next((t for t in snapshot.get("device_traces", []) if t), [])
    cur = peak = base
    peak_i = -1
    for i, e in enumerate(trace):
        if e["action"] == "alloc":
            cur += e["size"]
            if cur > peak:
                peak, peak_i = cur, i
        elif e["action"] == "free_completed":
            cur -= e["size"]
    live, freed_before = {}, 0
    for e in trace[: peak_i + 1]:
        if e["action"] == "alloc":
            live[e["addr"]] = e
        elif e["action"] == "free_completed":
            if live.pop(e["addr"], None) is None:
                freed_before += e["size"]  # a block from before the window

    def where(f):
        return f"{'/'.join(Path(f['filename']).parts[-2:])}:{f['line']} {f['name']}"

    def key(frames):
        frames = [f for f in frames if f.get("filename") and not f["filename"].startswith("<")]
        if not frames:
            return "(no Python frame)"
        ours = next((f for f in frames if any(k in f["filename"] for k in
                                               ("siren_ns", "nerfstudio", "gsplat", "scripts"))), None)
        inner = where(frames[0])
        return inner if ours is None or ours is frames[0] else f"{inner} <- {where(ours)}"

    sizes, counts = defaultdict(int), defaultdict(int)
    for e in live.values():
        k = key(e.get("frames", []))
        sizes[k] += e["size"]
        counts[k] += 1
    rows = sorted(sizes, key=lambda k: -sizes[k])
    return {"events": len(trace), "base_mib": base / MIB, "peak_mib": peak / MIB,
            "base_alive_at_peak_mib": (base - freed_before) / MIB,
            "window_alive_at_peak_mib": sum(sizes.values()) / MIB,
            "at_peak": [{"mib": sizes[k] / MIB, "blocks": counts[k], "where": k} for k in rows[:top]]}


def worker(args) -> dict:
    """Train one method in this process; return its measurements."""
    import torch
    from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation

    from siren_ns.method.model import _no_lpips_download  # LPIPS needs AlexNet weights (a download)

    device = args.device
    tmp = Path(tempfile.mkdtemp(prefix=f"bench_{args.worker}_"))
    cfg = build_config(args.worker, Path(args.data), args.downscale, args.iters, device, tmp / "runs",
                       tmp / "features", args.seed, args.encoder, args.set, args.opt)
    cfg.set_timestamp()
    cfg.save_config()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    trainer = cfg.setup(local_rank=0, world_size=1)
    with _no_lpips_download():
        trainer.setup()
    _sync(device)
    setup_s = time.perf_counter() - t0
    peak_setup = torch.cuda.max_memory_allocated() if device == "cuda" else 0
    n_start = trainer.pipeline.model.num_points

    starts: dict[int, float] = {}
    iter_s: dict[int, float] = {}
    counts: dict[int, int] = {}
    cuda = device == "cuda"
    n_prof = args.profile  # CPU: operator times only
    n_sync = args.sync_steps if cuda else 0
    prof_from = args.iters - n_prof
    sync_from = prof_from - n_sync
    diag = Diagnostics(args, sync_from, prof_from) if (n_prof or n_sync) else None
    n_mem = args.memory_steps if cuda else 0
    mem_from = (args.memory_from if args.memory_from >= 0 else sync_from - n_mem) if n_mem else BIG
    untimed = set(range(sync_from, args.iters)) | set(range(mem_from, mem_from + n_mem))
    step_peak: dict[int, int] = {}
    mem: dict = {"gap_peak": 0}

    def begin(step: int) -> None:
        _sync(device)
        if cuda:
            mem["gap_peak"] = max(mem["gap_peak"], torch.cuda.max_memory_allocated())  # since the last step
            torch.cuda.reset_peak_memory_stats()
            if step == mem_from:
                mem["breakdown"] = memory_breakdown(trainer)
                mem["base"] = torch.cuda.memory_allocated()
                torch.cuda.memory._record_memory_history(max_entries=500_000, stacks="python")
        if diag:
            diag.begin(step)
        starts[step] = time.perf_counter()

    def end(step: int) -> None:
        _sync(device)
        iter_s[step] = time.perf_counter() - starts[step]
        if diag:
            diag.end(step)
        if cuda:
            step_peak[step] = torch.cuda.max_memory_allocated()
            if step == mem_from + n_mem - 1:
                snap = torch.cuda.memory._snapshot()
                torch.cuda.memory._record_memory_history(enabled=None)
                mem["window"] = {"steps": [mem_from, step], **analyse_memory_history(snap, mem["base"]),
                                 "breakdown_at_start": mem.pop("breakdown")}
        counts[step] = trainer.pipeline.model.num_points
        if args.progress and (step + 1) % args.progress == 0:
            print(f"  [{args.worker}] step {step + 1}/{args.iters}: {iter_s[step] * 1e3:.2f} ms, "
                  f"{counts[step]} Gaussians", flush=True)

    trainer.callbacks.insert(0, TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], begin))
    trainer.callbacks.append(TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], end))
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t1 = time.perf_counter()
    trainer.train()
    _sync(device)
    train_s = time.perf_counter() - t1
    peak_train = None
    if cuda:
        after_loop = torch.cuda.max_memory_allocated()  # after the last step: the final checkpoint's save
        peak_train = max([after_loop, mem["gap_peak"], *step_peak.values()])
        top_steps = sorted(step_peak, key=lambda s: -step_peak[s])[:8]
        memory = {"peak_after_loop_mib": after_loop / MIB, "peak_between_steps_mib": mem["gap_peak"] / MIB,
                  "peak_steps_mib_max": max(step_peak.values()) / MIB,
                  "top_steps": [{"step": s, "peak_mib": step_peak[s] / MIB} for s in top_steps],
                  "end": memory_breakdown(trainer), "reserved_end_mib": torch.cuda.memory_reserved() / MIB}

    steps = sorted(s for s in iter_s if s not in untimed)  # diagnosed steps are not timed
    warmup = args.warmup if any(s >= args.warmup for s in steps) else 0  # tiny dry runs: time every step
    timed = [s for s in steps if s >= warmup]
    ms = [iter_s[s] * 1e3 for s in timed]
    begins = [starts[s] for s in steps]
    loop_ms = [(b - a) * 1e3 for a, b, s in zip(begins, begins[1:], steps[1:]) if s > warmup]
    windows = {}
    for lo in range(0, args.iters, args.window):
        w = [iter_s[s] * 1e3 for s in steps if lo <= s < lo + args.window]
        if w:
            windows[f"{lo}-{min(lo + args.window, args.iters) - 1}"] = {
                "mean_ms": statistics.fmean(w), "gaussians_end": counts[min(lo + args.window, args.iters) - 1]
                if (min(lo + args.window, args.iters) - 1) in counts else None,
                "peak_mib": max((step_peak[s] for s in range(lo, lo + args.window) if s in step_peak),
                                default=0) / MIB}
    model = trainer.pipeline.model
    # splatfacto densifies from step warmup_length on (every refine_every steps): the two phases apart
    densify_from = getattr(model.config, "warmup_length", None)
    phases = None
    if densify_from is not None:
        pre = [iter_s[s] * 1e3 for s in timed if s < densify_from]
        post = [iter_s[s] * 1e3 for s in timed if s >= densify_from]
        phases = {"densify_from": densify_from, "before_ms": statistics.fmean(pre) if pre else None,
                  "before_steps": len(pre), "during_ms": statistics.fmean(post) if post else None,
                  "during_steps": len(post)}
    result = {
        "method": args.worker,
        "device": device,
        "device_name": torch.cuda.get_device_name() if device == "cuda" else "cpu",
        "iters": args.iters,
        "warmup": warmup,
        "timed_steps": len(ms),
        "iter_ms_mean": statistics.fmean(ms),
        "iter_ms_median": statistics.median(ms),
        "iter_ms_min": min(ms),
        "iter_ms_max": max(ms),
        "loop_ms_mean": statistics.fmean(loop_ms) if loop_ms else None,
        "windows": windows,
        "phases": phases,
        "setup_s": setup_s,
        "train_s": train_s,
        "peak_setup_mib": peak_setup / 2**20,
        "peak_train_mib": None if peak_train is None else peak_train / MIB,
        "gaussians_start": n_start,
        "gaussians_end": model.num_points,
        "gaussians_mean_timed": statistics.fmean(counts[s] for s in timed),
        "image_hw": list(trainer.pipeline.datamanager.cached_train[0]["image"].shape[:2]),
        "n_train_images": len(trainer.pipeline.datamanager.train_dataset),
        "torch": torch.__version__,
    }
    if args.heldout:  # after every memory figure is read: the eval renders are not training
        from siren_ns.bench.training import heldout_metrics

        result["heldout"] = heldout_metrics(trainer)
    if args.worker == "semantic-splatfacto":
        result["model_overrides"] = list(args.set)
        result["semantic_field_impl"] = getattr(model.semantic_field, "implementation", None)
        result["feature_dim"] = model.feature_dim
        result["semantic_cuda_graphs"] = len(model.__dict__.get("_semantic_graphs", {}))
        result["semantic_cuda_graph_failed"] = bool(model.__dict__.get("_semantic_graph_failed"))
    if diag or cuda:
        result["diagnostics"] = diag.summary() if diag else {}
    if cuda:
        result["diagnostics"]["memory"] = memory
        if "window" in mem:
            result["diagnostics"]["memory_window"] = mem["window"]
            if args.profile_dir is not None:
                args.profile_dir.mkdir(parents=True, exist_ok=True)
                (args.profile_dir / f"memory_{args.worker}{args.tag}.txt").write_text(memory_table(result))
    try:
        from torch._dynamo.utils import counters

        result["dynamo_counters"] = {k: dict(v) for k, v in counters.items() if k in ("stats", "graph_break") and v}
    except Exception:  # noqa: BLE001 - informational only
        pass
    if args.list_modules:
        import importlib.metadata as md

        pd = md.packages_distributions()
        tops = sorted({m.split(".")[0] for m in list(sys.modules)})
        result["distributions"] = sorted({d for m in tops for d in pd.get(m, [])}, key=str.lower)
    return result


def memory_table(r: dict) -> str:
    """A text summary of a result's memory diagnostics."""
    m, w = r["diagnostics"]["memory"], r["diagnostics"].get("memory_window")
    lines = [f"{r['method']} {r.get('model_overrides', '')}: peak {r['peak_train_mib']:.1f} MiB (steps: "
             f"{m['peak_steps_mib_max']:.1f}, between steps {m['peak_between_steps_mib']:.1f}, after the loop "
             f"{m['peak_after_loop_mib']:.1f}); highest steps " +
             ", ".join(f"{t['step']}: {t['peak_mib']:.1f}" for t in m["top_steps"])]
    for label, b in (("at the end", m["end"]),) + ((("at the window's start", w["breakdown_at_start"]),) if w else ()):
        lines.append(f"allocated {label}: {b['allocated']:.1f} MiB; other {b['other']:.1f}; data " +
                     ", ".join(f"{k} {v:.1f}" for k, v in b["data"].items()))
        for g, row in sorted(b["groups"].items(), key=lambda kv: -sum(kv[1].values())):
            if sum(row.values()) > 0.05:
                lines.append(f"  {g:22s} param {row['param']:8.1f}  grad {row['grad']:8.1f}  state {row['state']:8.1f}")
    if w:
        lines.append(f"window steps {w['steps']}: peak {w['peak_mib']:.1f} MiB = from before the window "
                     f"{w['base_alive_at_peak_mib']:.1f} + allocated inside it {w['window_alive_at_peak_mib']:.1f}")
        for row in w["at_peak"]:
            lines.append(f"  {row['mib']:8.2f} MiB {row['blocks']:5d} blocks  {row['where']}")
    return "\n".join(lines) + "\n"


def table(results: list[dict]) -> str:
    by = {r["method"]: r for r in results}
    rows = ["| method | ms/iter (mean) | median | loop ms | peak train MiB | peak setup MiB | Gaussians start → end | set-up s |",
            "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for m in METHODS:
        r = by.get(m)
        if r is None:
            continue
        pk = "—" if r["peak_train_mib"] is None else f"{r['peak_train_mib']:.0f}"
        ps = "—" if r["device"] != "cuda" else f"{r['peak_setup_mib']:.0f}"
        lp = "—" if r["loop_ms_mean"] is None else f"{r['loop_ms_mean']:.2f}"
        rows.append(f"| {m} | {r['iter_ms_mean']:.2f} | {r['iter_ms_median']:.2f} | {lp} | {pk} | {ps} | "
                    f"{r['gaussians_start']} → {r['gaussians_end']} | {r['setup_s']:.1f} |")
    if "splatfacto" in by and "semantic-splatfacto" in by:
        a, b = by["semantic-splatfacto"], by["splatfacto"]
        rows.append("")
        rows.append(f"ratio semantic-splatfacto / splatfacto: {a['iter_ms_mean'] / b['iter_ms_mean']:.3f}x (mean), "
                    f"{a['iter_ms_median'] / b['iter_ms_median']:.3f}x (median); goal ≤ 1.3x")
    for r in results:
        if r.get("heldout"):
            h = r["heldout"]
            cos = "" if h["feature_cosine"] is None else f", feature cosine {h['feature_cosine']:.4f}"
            rows.append(f"{r['method']} held out ({len(h['psnr_per_image'])} images): PSNR {h['psnr']:.2f} dB{cos}")
    r0 = results[0]
    rows.append(f"device {r0['device_name']}, torch {r0['torch']}, {r0['iters']} iterations, mean over steps ≥ "
                f"{r0['warmup']}, images {r0['image_hw'][1]}x{r0['image_hw'][0]} ({r0['n_train_images']} train)")
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="nerfstudio dataset folder (transforms.json, images_N/)")
    p.add_argument("--downscale", type=int, default=4)
    p.add_argument("--iters", type=int, default=600)
    p.add_argument("--warmup", type=int, default=100, help="steps left out of the mean")
    p.add_argument("--window", type=int, default=100, help="steps per window in the per-window means")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--encoder", default="xfeat")
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda if available)")
    p.add_argument("--methods", default=None, help="comma-separated (default: both on CUDA, ours only on CPU)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a semantic-splatfacto model config field (repeatable)")
    p.add_argument("--opt", action="append", default=[], metavar="GROUP.FIELD=VALUE",
                   help="override a field of one optimizer group's config (repeatable)")
    p.add_argument("--sync-steps", type=int, default=0, help="count host syncs over this many steps (CUDA)")
    p.add_argument("--profile", type=int, default=0, help="torch.profiler over the last this many steps")
    p.add_argument("--profile-dir", type=Path, default=None, help="where profile tables (and traces) go")
    p.add_argument("--trace", action="store_true", help="also write a gzipped Chrome trace of the profile")
    p.add_argument("--memory-steps", type=int, default=0, help="record the allocator's history over this many steps (CUDA)")
    p.add_argument("--memory-from", type=int, default=-1,
                   help="first of those steps (default: just before the sync-counted steps)")
    p.add_argument("--tag", default="", help="suffix for profile file names")
    p.add_argument("--heldout", action="store_true",
                   help="after training, PSNR (and our feature cosine) on the dataparser's eval split")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--progress", type=int, default=100, help="print every this many steps (0: never)")
    p.add_argument("--timeout", type=float, default=None, help="seconds per method's subprocess")
    p.add_argument("--list-modules", action="store_true", help="record the distributions imported (JSON)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--worker-json", type=Path, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.device is None:
        import torch

        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    args.data = args.data.resolve()

    if args.worker:
        result = worker(args)
        args.worker_json.write_text(json.dumps(result, indent=2))
        return

    if args.methods:
        methods = [m.strip() for m in args.methods.split(",")]
    else:
        methods = list(METHODS) if args.device == "cuda" else ["semantic-splatfacto"]
    if args.device != "cuda" and "splatfacto" in methods:
        sys.exit("stock splatfacto calls .cuda(): it cannot run on a CPU")
    if args.device != "cuda":
        print("CPU: stock splatfacto cannot run here (it calls .cuda()); timing semantic-splatfacto only", flush=True)

    results, failures = [], {}
    for m in methods:
        with tempfile.TemporaryDirectory() as d:
            wj = Path(d) / "result.json"
            cmd = [sys.executable, os.path.abspath(__file__), "--worker", m, "--worker-json", str(wj),
                   "--data", str(args.data), "--downscale", str(args.downscale), "--iters", str(args.iters),
                   "--warmup", str(args.warmup), "--window", str(args.window), "--seed", str(args.seed),
                   "--encoder", args.encoder, "--device", args.device, "--progress", str(args.progress)]
            if args.list_modules:
                cmd.append("--list-modules")
            for kv in args.set:
                cmd += ["--set", kv]
            for kv in args.opt:
                cmd += ["--opt", kv]
            cmd += ["--sync-steps", str(args.sync_steps), "--profile", str(args.profile), "--tag", args.tag,
                    "--memory-steps", str(args.memory_steps), "--memory-from", str(args.memory_from)]
            if args.profile_dir is not None:
                cmd += ["--profile-dir", str(args.profile_dir.resolve())]
            if args.trace:
                cmd.append("--trace")
            if args.heldout:
                cmd.append("--heldout")
            print(f"== {m}: {args.iters} iterations on {args.device}", flush=True)
            t0 = time.perf_counter()
            try:
                rc = subprocess.run(cmd, timeout=args.timeout).returncode
            except subprocess.TimeoutExpired:
                rc = "timeout"
            print(f"== {m}: exit {rc} after {time.perf_counter() - t0:.1f} s", flush=True)
            if rc == 0 and wj.is_file():
                results.append(json.loads(wj.read_text()))
            else:
                failures[m] = rc
    out = {"results": results, "failures": failures, "args": {k: str(v) for k, v in vars(args).items()}}
    if len(results) == 2:
        a, b = results[methods.index("semantic-splatfacto")], results[methods.index("splatfacto")]
        out["ratio_mean"] = a["iter_ms_mean"] / b["iter_ms_mean"]
        out["ratio_median"] = a["iter_ms_median"] / b["iter_ms_median"]
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    if results:
        print(table(results))
    if failures:
        print(f"FAILED: {failures}")
        sys.exit(1)


if __name__ == "__main__":
    main()
