"""Benchmark: the NumPy voxelizer against spconv's C++ PointToVoxel and a numba one, on KITTI.

    /work/bench-venv/bin/python benchmarks/bench_voxelize.py            # with spconv
    /work/numba_env/bin/python benchmarks/bench_voxelize.py             # with numba
    .venv/bin/python benchmarks/bench_voxelize.py                       # NumPy and floor only

For each preset and frame, in interleaved order (the variants of one round run back to back, in
an order that rotates from round to round), it times:
- numpy:   model.voxelize.voxelize (crop, group, sample, cap, 7 features), the whole job.
- spconv:  spconv.pytorch.utils.PointToVoxel on CPU (crop, group, first T points per voxel,
           4 raw features), then model.voxelize.point_rows on its output, so both columns
           produce the same (P, 7) point features and voxel index. Its two parts are also reported apart.
- numba:   benchmarks/numba_voxelizer.py, a compiled SECOND-style single pass over the points
           (crop, dense voxel -> slot grid, first T points per voxel in input order, first
           max_voxels voxels to appear), then model.voxelize.point_rows on its output, like
           spconv. Its two parts are also reported apart. It is compiled (JIT) before timing.
- numpy alone: the same function frame after frame with nothing in between, in a fresh
           process that has loaded only NumPy: how a server or the training loader calls it.
           If the allocator hands memory back between frames, the page faults show here.
- floor:   the memory traffic of the job and nothing else: copying the frame's points once and
           writing an output-sized array once, into buffers allocated beforehand.
Medians over all rounds and frames, in ms per frame, one thread, with the minor page faults per
frame beside them (fresh pages are expensive on this VM and show up as time). spconv is
installed only in its own virtual environment (see docs/voxelizer.md), never as a project
dependency; without it the table says so and leaves its rows out. numba likewise lives only in
an environment of its own, never a project dependency:

    python3 -m venv /work/numba_env
    /work/numba_env/bin/pip install -c requirements-lock.txt numpy tqdm matplotlib
    /work/numba_env/bin/pip install numba          # one that supports the locked NumPy
    /work/numba_env/bin/pip install --no-deps -e .

and without it the table says so and leaves its rows out. Each of spconv and numba is used
wherever it imports, so an environment with both measures both.
"""
from __future__ import annotations

import os

# One thread everywhere, set before NumPy or torch load their thread pools.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import cpu_name  # noqa: E402
from yolo3d.model.config import get_config  # noqa: E402
from yolo3d.model.kitti import FramePaths, frame_ids, read_velodyne  # noqa: E402
from yolo3d.model.voxelize import point_rows, voxelize  # noqa: E402


def load_spconv():
    """(torch, PointToVoxel) or (None, reason)."""
    try:
        import torch
        from spconv.pytorch.utils import PointToVoxel
    except Exception as e:  # ImportError, or a broken binary wheel
        return None, f"{type(e).__name__}: {e}"
    torch.set_num_threads(1)
    return torch, PointToVoxel


def load_numba():
    """(benchmarks.numba_voxelizer, numba version) or (None, reason)."""
    try:
        import numba

        from benchmarks import numba_voxelizer
    except Exception as e:  # ImportError, or a numba that does not support this NumPy
        return None, f"{type(e).__name__}: {e}"
    return numba_voxelizer, numba.__version__


def time_alone(preset: str, frames: list[np.ndarray], rounds: int) -> tuple[float, float]:
    """voxelize frame after frame with nothing in between -> (median ms, page faults per frame)."""
    cfg = get_config(preset)
    for pts in frames:  # warm-up
        voxelize(pts, cfg)
    times = []
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(rounds):
        for pts in frames:
            t0 = time.perf_counter()
            voxelize(pts, cfg)
            times.append(time.perf_counter() - t0)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
    return 1e3 * float(np.median(times)), faults / (rounds * len(frames))


def alone_in_a_fresh_process(preset: str, kitti_root: Path, rounds: int) -> tuple[float, float]:
    """time_alone in a new Python that has imported nothing but NumPy and the voxelizer: what
    the allocator does between frames depends on what the process did before, and in this one
    spconv and torch have already grown the heap."""
    out = subprocess.run([sys.executable, __file__, "--alone", preset, "--kitti-root",
                          str(kitti_root), "--rounds", str(rounds)],
                         capture_output=True, text=True, check=True).stdout
    ms, faults = json.loads(out.strip().splitlines()[-1])
    return ms, faults


def bench_preset(preset: str, frames: list[np.ndarray], rounds: int, spconv, numba,
                 kitti_root: Path) -> dict:
    cfg = get_config(preset)
    t = cfg.max_points_per_voxel
    variants = {}
    parts = {}  # the parts of the two-step variants, timed inside them
    compile_s = None

    def run_numpy(pts):
        return voxelize(pts, cfg)

    variants["numpy"] = run_numpy

    if spconv[0] is not None:
        torch, PointToVoxel = spconv
        gen = PointToVoxel(
            vsize_xyz=list(cfg.voxel_size),
            coors_range_xyz=[cfg.x_range[0], cfg.y_range[0], cfg.z_range[0],
                             cfg.x_range[1], cfg.y_range[1], cfg.z_range[1]],
            num_point_features=4,
            max_num_voxels=cfg.max_voxels,
            max_num_points_per_voxel=t,
        )
        parts.update({"spconv only": [], "features only": []})

        def run_spconv(pts):
            t0 = time.perf_counter()
            vox, coords, num = gen(torch.from_numpy(pts))
            t1 = time.perf_counter()
            feats = point_rows(vox.numpy(), num.numpy())
            t2 = time.perf_counter()
            parts["spconv only"].append(t1 - t0)
            parts["features only"].append(t2 - t1)
            return feats, coords, num

        variants["spconv+features"] = run_spconv

    if numba[0] is not None:
        numba_vox = numba[0].make_numba_voxelizer(cfg)
        t0 = time.perf_counter()
        numba_vox(frames[0])  # the JIT compiles on the first call
        compile_s = time.perf_counter() - t0
        parts.update({"numba only": [], "features only (numba)": []})

        def run_numba(pts):
            t0 = time.perf_counter()
            vox, coords, num = numba_vox(pts)
            t1 = time.perf_counter()
            feats = point_rows(vox, num)
            t2 = time.perf_counter()
            parts["numba only"].append(t1 - t0)
            parts["features only (numba)"].append(t2 - t1)
            return feats, coords, num

        variants["numba+features"] = run_numba

    # The floor: buffers allocated once, so only the traffic is timed.
    sizes = []
    for pts in frames:
        v = voxelize(pts, cfg)
        out = v.points.nbytes + v.voxel_of.nbytes + v.num_points.nbytes + v.coords.nbytes
        sizes.append((pts.nbytes, out))
    floor_bufs = [(np.empty_like(pts), np.empty(out // 4 + 1, dtype=np.float32))
                  for pts, (_, out) in zip(frames, sizes)]

    def run_floor(i):
        dst, out = floor_bufs[i]
        np.copyto(dst, frames[i])
        out.fill(0.0)

    names = list(variants) + ["floor"]
    times = {name: [] for name in names}
    faults = {name: 0 for name in names}
    counts = {name: [] for name in variants}
    for name, fn in variants.items():  # warm-up: first calls allocate and fault pages
        for pts in frames:
            fn(pts)
    for v in parts.values():
        v.clear()
    for r in range(rounds):
        for i, pts in enumerate(frames):
            order = names[r % len(names):] + names[: r % len(names)]
            for name in order:
                f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
                if name == "floor":
                    t0 = time.perf_counter()
                    run_floor(i)
                    times[name].append(time.perf_counter() - t0)
                    faults[name] += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
                    continue
                t0 = time.perf_counter()
                res = variants[name](pts)
                times[name].append(time.perf_counter() - t0)
                faults[name] += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
                if r == 0:
                    counts[name].append(res.num_voxels if name == "numpy" else len(res[2]))
                del res
    med = {name: 1e3 * float(np.median(v)) for name, v in times.items()}
    med.update({name: 1e3 * float(np.median(v)) for name, v in parts.items()})
    per_frame = {name: f / (rounds * len(frames)) for name, f in faults.items()}
    med["numpy alone"], per_frame["numpy alone"] = alone_in_a_fresh_process(preset, kitti_root,
                                                                            rounds)
    return {"config": cfg, "median_ms": med, "voxels": counts, "faults": per_frame,
            "points": [len(p) for p in frames], "numba_compile_s": compile_s}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti-root", type=Path, default=REPO / "samples" / "kitti",
                    help="KITTI layout with training/velodyne/*.bin (default: %(default)s)")
    ap.add_argument("--rounds", type=int, default=100, help="rounds over all frames (default 100)")
    ap.add_argument("--presets", nargs="+", default=["paper", "fast"])
    ap.add_argument("--alone", metavar="PRESET", help=argparse.SUPPRESS)  # the child process
    args = ap.parse_args(argv)

    ids = frame_ids(args.kitti_root)
    if not ids:
        print(f"no velodyne frames under {args.kitti_root}/training/velodyne", file=sys.stderr)
        return 2
    frames = [read_velodyne(FramePaths(args.kitti_root, i).velodyne) for i in ids]
    if args.alone:
        print(json.dumps(time_alone(args.alone, frames, args.rounds)))
        return 0
    spconv = load_spconv()
    numba = load_numba()

    load0 = os.getloadavg()
    print(f"# bench_voxelize: {len(frames)} KITTI frames ({', '.join(ids)}; "
          f"{min(map(len, frames))}-{max(map(len, frames))} points), {args.rounds} rounds")
    print(f"# {cpu_name()}, {os.cpu_count()} cores; Python {platform.python_version()}, "
          f"NumPy {np.__version__}; one thread")
    if spconv[0] is None:
        print(f"# spconv NOT available ({spconv[1]}): the spconv rows are not measured. "
              f"Install it in its own environment (docs/voxelizer.md) to compare.")
    else:
        import spconv as spconv_pkg
        print(f"# spconv {getattr(spconv_pkg, '__version__', '?')} (CPU PointToVoxel), "
              f"torch {spconv[0].__version__}")
    if numba[0] is None:
        print(f"# numba NOT available ({numba[1]}): the numba rows are not measured. Install it "
              f"in its own environment (this script's docstring) to compare.")
    else:
        print(f"# numba {numba[1]} (benchmarks/numba_voxelizer.py, JIT-compiled before timing)")
    print(f"# load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")

    results = [bench_preset(p, frames, args.rounds, spconv, numba, args.kitti_root)
               for p in args.presets]
    load1 = os.getloadavg()

    for res in results:
        cfg, med = res["config"], res["median_ms"]
        w, h, d = cfg.grid_size
        print()
        print(f"## preset {cfg.preset}: voxel {cfg.voxel_size} m, grid {w}x{h}x{d}, "
              f"T={cfg.max_points_per_voxel}, max_voxels={cfg.max_voxels}")
        print(f"voxels per frame: numpy {res['voxels']['numpy']}"
              + (f", spconv {res['voxels']['spconv+features']}" if spconv[0] is not None else "")
              + (f", numba {res['voxels']['numba+features']}" if numba[0] is not None else ""))
        if numba[0] is not None:
            print(f"numba first call, with the JIT compile if not done yet (not timed): "
                  f"{res['numba_compile_s']:.2f} s")
        print()
        print("| variant | median ms / frame | vs numpy | page faults / frame |")
        print("| --- | ---: | ---: | ---: |")
        flt = res["faults"]
        rows = [("numpy voxelize (all of it)", med["numpy"], flt["numpy"]),
                ("  the same, alone in a loop in a fresh process", med["numpy alone"],
                 flt["numpy alone"])]
        if spconv[0] is not None:
            rows += [("spconv PointToVoxel + point_rows", med["spconv+features"],
                      flt["spconv+features"]),
                     ("  of which spconv PointToVoxel", med["spconv only"], None),
                     ("  of which point_rows (NumPy)", med["features only"], None)]
        if numba[0] is not None:
            rows += [("numba voxelizer + point_rows", med["numba+features"],
                      flt["numba+features"]),
                     ("  of which the numba voxelizer", med["numba only"], None),
                     ("  of which point_rows (NumPy)", med["features only (numba)"], None)]
        rows.append(("memory floor (copy points + write output once)", med["floor"],
                     flt["floor"]))
        for name, ms, f in rows:
            f = "" if f is None else f"{f:.0f}"
            print(f"| {name} | {ms:.3f} | {ms / med['numpy']:.2f}x | {f} |")
        print()
        if spconv[0] is not None:
            ratio = med["numpy"] / med["spconv+features"]
            verdict = "meets" if ratio <= 0.8 else "misses"
            print(f"numpy / (spconv + features) = {ratio:.2f} ({verdict} the 0.8 target)")
        if numba[0] is not None:
            print(f"numpy / (numba + features) = {med['numpy'] / med['numba+features']:.2f}")
        print(f"numpy / floor = {med['numpy'] / med['floor']:.1f}x "
              f"({med['numpy'] - med['floor']:.2f} ms above the floor)")
    print()
    print(f"# load average at end: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
