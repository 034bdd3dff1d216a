"""Large-data benchmark: lazy chunk sampling from on-disk data, its memory, and loader vs training speed.

1. Generates, streaming (never the whole dataset in RAM), a synthetic dataset of ``--steps`` steps
   x ``--dim`` dims (episodes of 50-300 steps, smooth random-walk actions) in three lazy formats:
   the catok memmap folder (``actions.npy`` + ``episode_ends.npy``), a robomimic-layout HDF5 file
   (``data/demo_N/actions``) and a Diffusion-Policy zarr replay buffer (``data/action``,
   ``meta/episode_ends``).
2. For each format, in a fresh subprocess (so its memory is its own): ``load_data`` it, split by
   episode, sample batches of ``--batch`` chunks (H = ``--horizon``) with ChunkDataset for
   ``--seconds`` seconds (loader batches/s), fit the normalizer like ``catok train`` does, run
   ``--train-steps`` training steps of the ``small`` preset (action_dim = ``--dim``) on that data
   (training steps/s: model compute alone, and with the loader in the loop), then time the NaN/inf
   scan that ``load_data(check=True)`` does. Memory is read from /proc/self/status: VmHWM (peak
   resident set, which counts the pages of memory-mapped files that were touched; the kernel can
   drop those at any time) and RssAnon (anonymous memory, what must really fit in RAM), sampled
   during the run.
3. Writes ``benchmarks/results/data_scale.json`` and ``.md`` and deletes the generated data
   unless ``--keep``.

Run: ``PYTHONPATH=src python benchmarks/data_scale.py`` (about 3-5 minutes on 2 cores, < 1 GB of disk).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
FORMATS = ("memmap", "hdf5", "zarr")


def proc_status() -> dict[str, int]:
    """VmHWM / VmRSS / RssAnon / RssFile in bytes (Linux); empty elsewhere."""
    out = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            key, _, val = line.partition(":")
            if key in ("VmHWM", "VmRSS", "RssAnon", "RssFile"):
                out[key] = int(val.split()[0]) * 1024
    except OSError:
        import resource

        out["VmHWM"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return out


def mib(n: float) -> float:
    return round(n / 2**20, 1)


def disk_size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


# ---- generation (streaming) ------------------------------------------------------------------------


def episode_lengths(steps: int, rng: np.random.Generator) -> np.ndarray:
    """Episode lengths in 50..300 until they add up to at least ``steps``."""
    lengths = rng.integers(50, 301, size=steps // 50 + 1)
    n = int(np.searchsorted(np.cumsum(lengths), steps)) + 1
    return lengths[:n]


def generate(out: Path, steps: int, dim: int, seed: int, formats: tuple[str, ...],
             group_rows: int = 262_144) -> dict:
    """Write the same synthetic episodes in each format, one group of episodes at a time."""
    rng = np.random.default_rng(seed)
    lengths = episode_lengths(steps, rng)
    ends = np.cumsum(lengths)
    n = int(ends[-1])
    paths = {"memmap": out / "data_memmap", "hdf5": out / "data.hdf5", "zarr": out / "data.zarr"}
    writers = {}
    t0 = time.perf_counter()
    if "memmap" in formats:
        paths["memmap"].mkdir(parents=True)
        writers["memmap"] = np.lib.format.open_memmap(paths["memmap"] / "actions.npy", mode="w+",
                                                      dtype=np.float32, shape=(n, dim))
        np.save(paths["memmap"] / "episode_ends.npy", ends.astype(np.int64))
    if "hdf5" in formats:
        import h5py

        writers["hdf5"] = h5py.File(paths["hdf5"], "w")
        writers["hdf5"].create_group("data").attrs["total"] = n
    if "zarr" in formats:
        import zarr

        root = zarr.open_group(str(paths["zarr"]), mode="w", zarr_format=2)
        writers["zarr"] = root.create_array("data/action", shape=(n, dim), chunks=(16_384, dim),
                                            dtype="float32")
        root.create_array("meta/episode_ends", shape=(len(ends),), dtype="int64")[:] = ends
    starts = ends - lengths
    e0 = 0
    while e0 < len(lengths):
        e1 = int(np.searchsorted(ends, starts[e0] + group_rows, side="left")) + 1
        e1 = min(max(e1, e0 + 1), len(lengths))
        lo, hi = int(starts[e0]), int(ends[e1 - 1])
        block = rng.normal(0.0, 0.04, size=(hi - lo, dim)).astype(np.float32)
        seg_start = np.repeat(starts[e0:e1] - lo, lengths[e0:e1])
        csum = np.cumsum(block, axis=0)
        base = np.concatenate([np.zeros((1, dim), np.float32), csum])[seg_start]
        block = np.clip(csum - base + rng.uniform(-0.5, 0.5, size=(1, dim)).astype(np.float32), -1, 1)
        block[:, -1] = np.where(block[:, -1] > 0, 1.0, -1.0)  # a binary gripper dim
        if "memmap" in writers:
            writers["memmap"][lo:hi] = block
        if "zarr" in writers:
            writers["zarr"][lo:hi] = block
        if "hdf5" in writers:
            g = writers["hdf5"]["data"]
            for e in range(e0, e1):
                a, b = int(starts[e]) - lo, int(ends[e]) - lo
                demo = g.create_group(f"demo_{e}")
                demo.attrs["num_samples"] = b - a
                demo.create_dataset("actions", data=block[a:b])
        e0 = e1
    if "memmap" in writers:
        writers["memmap"].flush()
        del writers["memmap"]
    if "hdf5" in writers:
        writers["hdf5"].close()
    gen_s = time.perf_counter() - t0
    return {"steps": n, "episodes": int(len(lengths)), "dim": dim, "raw_bytes": n * dim * 4,
            "episode_length": {"min": int(lengths.min()), "mean": float(lengths.mean()),
                               "max": int(lengths.max())},
            "generate_s": round(gen_s, 1),
            "paths": {f: str(paths[f]) for f in formats},
            "disk_bytes": {f: disk_size(paths[f]) for f in formats}}


# ---- one format, in its own process ----------------------------------------------------------------


def worker(args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    from catok.data import formats, load_data
    from catok.data.episodes import ChunkDataset, split_data
    from catok.model import CATokModel
    from catok.presets import get_preset
    from catok.train import _param_groups, fit_normalizer

    peak_anon = 0

    def sample_mem() -> dict:
        nonlocal peak_anon
        s = proc_status()
        peak_anon = max(peak_anon, s.get("RssAnon", 0))
        return s

    res: dict = {"format": args.worker}
    res["rss_after_imports"] = sample_mem()
    t = time.perf_counter()
    if args.worker == "zarr":
        data = formats.read_zarr(args.path, cache_bytes=args.zarr_cache_mib << 20)
        res["zarr_cache_mib"] = args.zarr_cache_mib
    else:
        data = load_data(args.path, check=False)
    res["load_s"] = round(time.perf_counter() - t, 2)
    res["actions_type"] = type(data.actions).__name__
    res["rss_after_load"] = sample_mem()
    split = split_data(data, 0.05, 0)
    train_eps = split.train
    res["split"] = {"seed": split.seed, "val_fraction": split.val_fraction, "by_source": split.by_source,
                    "train_episodes": len(split.train), "val_episodes": len(split.val),
                    "val_episode_ids": split.val.tolist()}
    ds = ChunkDataset(data, train_eps, args.horizon, 1)
    res["train_chunks"] = len(ds)
    rng = np.random.default_rng(0)
    ds.sample(rng, args.batch)  # warm-up
    n_batches, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < args.seconds:
        x = ds.sample(rng, args.batch)
        n_batches += 1
        if n_batches % 100 == 0:
            sample_mem()
    dt = time.perf_counter() - t0
    assert x.shape == (args.batch, args.horizon, data.action_dim)
    res["loader_batches_per_s"] = round(n_batches / dt, 1)
    res["loader_chunks_per_s"] = round(n_batches * args.batch / dt)
    res["rss_after_sampling"] = sample_mem()

    t = time.perf_counter()
    normalizer = fit_normalizer(data, train_eps, 0)
    res["fit_normalizer_s"] = round(time.perf_counter() - t, 2)
    res["rss_after_normalizer"] = sample_mem()

    preset = get_preset("small")
    cfg = preset.model.replace(action_dim=data.action_dim, horizon=args.horizon)
    torch.manual_seed(0)
    model = CATokModel(cfg)
    opt = torch.optim.AdamW(_param_groups(model, preset.train.weight_decay), lr=preset.train.lr)
    def step(x1: torch.Tensor) -> None:
        out = model.loss(x1)
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    step(normalizer.normalize(torch.from_numpy(ds.sample(rng, args.batch))))  # warm-up
    load_t = compute_t = 0.0
    for _ in range(args.train_steps):  # the loader and the model, timed separately in the same loop
        t = time.perf_counter()
        x1 = normalizer.normalize(torch.from_numpy(ds.sample(rng, args.batch)))
        t1 = time.perf_counter()
        step(x1)
        load_t += t1 - t
        compute_t += time.perf_counter() - t1
    res["train_steps_per_s_compute"] = round(args.train_steps / compute_t, 2)
    res["train_steps_per_s_with_loader"] = round(args.train_steps / (compute_t + load_t), 2)
    res["loader_share_of_step"] = round(load_t / (compute_t + load_t), 5)
    res["rss_after_training"] = sample_mem()

    t = time.perf_counter()
    data.check_finite()
    res["check_finite_s"] = round(time.perf_counter() - t, 2)
    final = sample_mem()
    res["rss_final"] = final
    res["peak_rss_bytes"] = final.get("VmHWM", 0)
    res["peak_anon_bytes"] = peak_anon
    return res


# ---- driver ----------------------------------------------------------------------------------------


def versions() -> dict:
    out = {"python": platform.python_version()}
    for mod in ("numpy", "torch", "h5py", "zarr", "pyarrow"):
        try:
            out[mod] = __import__(mod).__version__
        except ImportError:
            out[mod] = None
    return out


def machine() -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        mem = int(Path("/proc/meminfo").read_text().split("\n")[0].split()[1]) * 1024
    return {"platform": platform.platform(), "cpu": cpu, "cpu_count": os.cpu_count(),
            "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "ram_bytes": mem}


def write_markdown(res: dict, path: Path) -> None:
    ds = res["dataset"]
    lines = [
        "# Data at scale: lazy chunk sampling",
        "",
        f"Generated by `benchmarks/data_scale.py` on {res['machine']['cpu']} "
        f"({res['machine']['affinity']} usable cores, {res['machine']['ram_bytes'] / 2**30:.0f} GiB RAM; "
        f"other jobs were sharing the cores), torch threads = {res['args']['threads']}, "
        f"versions: {', '.join(f'{k} {v}' for k, v in res['versions'].items())}.",
        "",
        f"Dataset: {ds['steps']:,} steps x {ds['dim']} dims, {ds['episodes']:,} episodes "
        f"(length {ds['episode_length']['min']}-{ds['episode_length']['max']}, mean "
        f"{ds['episode_length']['mean']:.0f}), {mib(ds['raw_bytes'])} MiB of float32 actions; generated "
        f"streaming in {ds['generate_s']} s. Batches of {res['args']['batch']} chunks of "
        f"H={res['args']['horizon']}; training = the `small` preset (action_dim {ds['dim']}), "
        f"{res['args']['train_steps']} steps of loss + backward + "
        f"AdamW at batch {res['args']['batch']}.",
        "",
        "| format | on disk (MiB) | actions read as | load (s) | RSS after imports (MiB) "
        "| peak RSS VmHWM (MiB) | peak anonymous RSS (MiB) | loader batches/s | train steps/s (compute) "
        "| train steps/s (with loader) "
        "| loader / training | loader share of a step | fit normalizer (s) | NaN scan (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["formats"]:
        ratio = r["loader_batches_per_s"] / r["train_steps_per_s_compute"]
        name = r["format"] + (f" (cache {r['zarr_cache_mib']} MiB)" if "zarr_cache_mib" in r else "")
        lines.append(
            f"| {name} | {mib(ds['disk_bytes'][r['format']])} | {r['actions_type']} | {r['load_s']} "
            f"| {mib(r['rss_after_imports'].get('VmRSS', 0))} | {mib(r['peak_rss_bytes'])} "
            f"| {mib(r['peak_anon_bytes'])} | {r['loader_batches_per_s']} | {r['train_steps_per_s_compute']} "
            f"| {r['train_steps_per_s_with_loader']} | {ratio:.0f}x | {100 * r['loader_share_of_step']:.2f}% "
            f"| {r['fit_normalizer_s']} | {r['check_finite_s']} |")
    lines += [
        "",
        "Reading the table: *peak RSS* (VmHWM) counts every page of a memory-mapped file that was touched "
        "(the NaN scan touches all of them) — those pages are the kernel's page cache and are dropped under "
        "memory pressure, so they do not have to fit in RAM. *Peak anonymous RSS* is the memory the process "
        "really owns (interpreter, torch, the model, index arrays, the normalizer's 2M-row sample, the zarr "
        "block cache); apart from O(episodes) index arrays it does not depend on the number of steps, which "
        "is why a dataset many times larger than RAM can be trained on. *loader / training* = loader "
        "batches/s over compute-only training steps/s: how many times faster the loader is than the model "
        "consumes batches. Training was timed in each format's own process, in the same loop as the "
        "loader; on a shared machine its speed varies between rows, so the *loader share of a step* "
        "(loader time / (loader + compute) time in that loop) is the robust figure.",
        "",
        "Per format: *memmap* reads pages on demand (numpy fancy indexing on the mapped file). *hdf5* "
        "(robomimic layout, one dataset per demo) memory-maps each contiguous demo at its file offset; "
        "scanning the file's 28k demos at load costs the load time shown and leaves HDF5 holding a few KB "
        "of freed metadata per demo (in its free lists), which is why its anonymous RSS is higher — it "
        "grows with the number of demos in one file, not with the number of steps. *zarr* decompresses "
        "whole stored chunks (16384 rows here) through an LRU block cache; with a cache smaller than the "
        "data, random chunk sampling misses often, which is why it is the slowest loader, yet still far "
        "faster than training. The *NaN scan* is what `load_data(check=True)` adds at start-up.",
        "",
    ]
    path.write_text("\n".join(lines))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=5_000_000)
    p.add_argument("--dim", type=int, default=7)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--seconds", type=float, default=6.0, help="loader measurement per format")
    p.add_argument("--train-steps", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--zarr-cache-mib", type=int, default=64)
    p.add_argument("--formats", default=",".join(FORMATS))
    p.add_argument("--workdir", help="where to generate the data (default: a temp folder)")
    p.add_argument("--keep", action="store_true", help="keep the generated data")
    p.add_argument("--out", default=str(RESULTS / "data_scale.json"))
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--path", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        print(json.dumps(worker(args)))
        return 0

    fmts = tuple(f for f in args.formats.split(",") if f)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="catok-data-scale-"))
    work.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    try:
        print(f"generating {args.steps:,} steps x {args.dim} in {work} ...", flush=True)
        ds = generate(work, args.steps, args.dim, 0, fmts)
        print(f"  {ds['episodes']:,} episodes in {ds['generate_s']} s; on disk: "
              + ", ".join(f"{f} {mib(b)} MiB" for f, b in ds["disk_bytes"].items()), flush=True)
        results = []
        env = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
        for f in fmts:
            cmd = [sys.executable, __file__, "--worker", f, "--path", ds["paths"][f],
                   "--horizon", str(args.horizon), "--batch", str(args.batch), "--seconds", str(args.seconds),
                   "--train-steps", str(args.train_steps), "--threads", str(args.threads),
                   "--zarr-cache-mib", str(args.zarr_cache_mib)]
            print(f"measuring {f} ...", flush=True)
            out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
            if out.returncode:
                print(out.stderr, file=sys.stderr)
                raise SystemExit(f"worker for {f} failed")
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"  loader {r['loader_batches_per_s']} batches/s, training "
                  f"{r['train_steps_per_s_compute']} steps/s (compute) / "
                  f"{r['train_steps_per_s_with_loader']} (with loader), "
                  f"peak RSS {mib(r['peak_rss_bytes'])} MiB, peak anon {mib(r['peak_anon_bytes'])} MiB",
                  flush=True)
            results.append(r)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    ds.pop("paths")
    res = {"args": {k: v for k, v in vars(args).items() if k not in ("worker", "path")}, "machine": machine(),
           "versions": versions(), "dataset": ds, "formats": results,
           "total_s": round(time.perf_counter() - t_all, 1), "data_kept": bool(args.keep)}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    write_markdown(res, out.with_suffix(".md"))
    print(f"wrote {out} and {out.with_suffix('.md')} ({res['total_s']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
