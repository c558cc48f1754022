"""The served pipeline against this machine's limits: a roofline table per bundle and runtime.

    .venv/bin/python benchmarks/bench_roofline.py [--runs 20]        # CPU EP: fast, and paper
    PYTHONPATH=. OV_ENV/bin/python benchmarks/bench_roofline.py --provider openvino \\
        --precision bf16 --model server/bundles/default --model PAPER_BUNDLE

Every stage the service runs on a request, on the three real KITTI frames of samples/ (median
ms over rounds x frames, after a warm-up round): parsing the .bin body (parse_points, as
/v1/detect does for a .bin; its reflectance-scale check after it is another ~0.1 ms),
voxelize (with the ground fit), vfe.onnx, 3dnet.onnx, decode + NMS, timed by `Pipeline.run`
itself. Beside each, its floor on this machine, measured in the same run:

- memory: the bytes the stage cannot avoid moving (below), at the best copy bandwidth NumPy
  reaches here with 1 or all cores;
- compute: the FLOPs it must do, at the peak of a large fp32 MatMul on the same runtime, precision
  and thread count as the pipeline's graphs (the best any of their layers could hope for).

The floor is the larger of the two; ratio = measured / floor. What each stage must move or do:

| stage | bytes | FLOPs |
| --- | --- | --- |
| parse | read the body's N x 16 bytes, write N x 16 | - |
| voxelize | read the points once, write the voxels once (P x 7 floats and P voxel indices, counts, coords) | - |
| vfe | read its input, write its output, and each layer's per-point output written and read once (P real points) | 2 x MACs of every layer on the P real points (the pooled halves on the V voxels) |
| 3dnet | every layer's output written and read once, the weights read once | 2 x MACs: the first conv on the V voxels only (the graph's sparse front), the rest dense |
| decode+NMS | read the head once | - |

Without --model: the shipped bundle and, where torch is installed, an untrained export of the
`paper` preset (its speed is the architecture's).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import cpu_name, load_average  # noqa: E402
from yolo3d.model.ground import level_points  # noqa: E402
from yolo3d.model.model_info import layer_table  # noqa: E402
from yolo3d.server.pipeline import Pipeline, graph_session  # noqa: E402
from yolo3d.server.request import parse_points  # noqa: E402

SAMPLES = Path(__file__).resolve().parents[1] / "samples" / "kitti" / "training" / "velodyne"
F32 = 4


def cpu_features() -> str:
    """'AVX2', 'AVX-512', 'AVX-512 + AMX' from /proc/cpuinfo's flags."""
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines()
                     if line.startswith("flags")).split()
    except (OSError, StopIteration):
        return "unknown"
    have = [name for flag, name in (("avx2", "AVX2"), ("avx512f", "AVX-512"),
                                    ("amx_tile", "AMX")) if flag in flags]
    return " + ".join(have) or "no AVX2"


def copy_bandwidth(mb: int = 256, rounds: int = 7) -> dict[int, float]:
    """Bytes moved per second (read + write) by np.copyto of an mb-MB array, with 1 thread and
    with one thread per core on equal parts (NumPy releases the GIL in copies): {threads: B/s}."""
    src = np.ones(mb << 18, dtype=np.float32)
    dst = np.empty_like(src)
    out = {}
    for threads in sorted({1, os.cpu_count() or 1}):
        parts = np.array_split(np.arange(len(src)), threads)
        bounds = [(p[0], p[-1] + 1) for p in parts]

        def one(lo, hi):
            np.copyto(dst[lo:hi], src[lo:hi])

        times = []
        for _ in range(rounds):
            workers = [threading.Thread(target=one, args=b) for b in bounds]
            t0 = time.perf_counter()
            for w in workers:
                w.start()
            for w in workers:
                w.join()
            times.append(time.perf_counter() - t0)
        out[threads] = 2 * src.nbytes / float(np.median(times))
    return out


def matmul_peak(provider: str, precision: str, threads: int | None, n: int = 2048,
                rounds: int = 5) -> float:
    """FLOP/s of an n x n x n fp32 MatMul on the pipeline's runtime (its session options)."""
    import onnx
    from onnx import TensorProto, helper

    rng = np.random.default_rng(0)
    b = rng.standard_normal((n, n)).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])], "peak",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])],
        [onnx.numpy_helper.from_array(b, "b")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "peak.onnx"
        onnx.save(model, str(path))
        sess = graph_session(path, "3dnet", provider, precision, threads)  # its settings
    a = rng.standard_normal((n, n)).astype(np.float32)
    sess.run(None, {"a": a})
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        sess.run(None, {"a": a})
        times.append(time.perf_counter() - t0)
    return 2 * n ** 3 / float(np.min(times))  # the peak: the best round


def stage_work(pipe: Pipeline, points: np.ndarray, vox) -> dict[str, tuple[float, float]]:
    """{stage: (bytes, flops)} that a frame's stages cannot avoid (the module docstring)."""
    cfg = pipe.config
    n = len(points)
    v = vox.num_voxels
    p = vox.points_in_voxels
    widths = (cfg.point_features, *cfg.vfe_widths)
    vfe_flops, vfe_act = 0.0, 0.0
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        half = b // 2
        k = a if i == 0 else a // 2  # later layers: a point half and a pooled half
        vfe_flops += 2 * (p * k * half + (v * k * half if i else 0))
        vfe_act += 2 * p * half * F32
    a, c = widths[-1], cfg.fln_out
    vfe_flops += 2 * (p * (a // 2) * c + v * (a // 2) * c)
    vfe_act += 2 * p * c * F32
    # in: the points (P, 7) float32, their voxel (P,) int64 and num_points (V,) int32
    vfe_bytes = p * cfg.point_features * F32 + p * 8 + v * 4 + v * c * F32 + vfe_act

    layers = [r for r in layer_table(cfg) if not r.name.startswith(("vfe", "fln", "scatter"))]
    net_flops, net_bytes = 0.0, 0.0
    first = True
    for r in layers:
        if r.kind.startswith("conv") and first:
            # the sparse front: each voxel's C features meet a k x k x F patch of weights
            f, k = r.out_shape[0], int(r.kind.split()[1].split("x")[0])
            net_flops += 2 * v * c * k * k * f
            first = False
        else:
            net_flops += 2 * r.macs
        net_bytes += 2 * float(np.prod(r.out_shape)) * F32 + r.params * F32
    head = cfg.head_channels * int(np.prod(cfg.output_grid)) * F32
    return {
        "parse": (2 * n * 16, 0.0),
        "voxelize": (n * 16 + p * (7 * F32 + 8) + v * (4 + 12), 0.0),
        "vfe": (vfe_bytes, vfe_flops),
        "3dnet": (net_bytes, net_flops),
        "decode_nms": (head, 0.0),
    }


def measure(pipe: Pipeline, bodies: list[bytes], runs: int) -> tuple[dict, dict]:
    """Medians over rounds x frames: ({stage: ms}, {stage: (bytes, flops)})."""
    times: dict[str, list[float]] = {}
    work: dict[str, list[tuple[float, float]]] = {}
    options = pipe.options()
    for r in range(runs + 1):
        for body in bodies:
            t0 = time.perf_counter()
            points = parse_points(body, 4, 1.0, 10 ** 8)
            parse_ms = (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            level_points(points, pipe.config)  # timed apart: voxelize's share that is the road
            ground_ms = (time.perf_counter() - t0) * 1e3
            result = pipe.run(points, options)
            if not r:
                continue
            ms = {"parse": parse_ms, **result.timings_ms, "ground": ground_ms}
            for stage, value in ms.items():
                times.setdefault(stage, []).append(value)
            for stage, value in stage_work(pipe, points, result.voxels).items():
                work.setdefault(stage, []).append(value)
    return ({s: float(np.median(v)) for s, v in times.items()},
            {s: tuple(np.median(np.array(v), axis=0)) for s, v in work.items()})


def table(pipe: Pipeline, ms: dict, work: dict, bandwidth: float, peak: float) -> str:
    rows = ["| stage | measured ms | bytes MB | GFLOP | memory floor ms | compute floor ms | "
            "bound | ratio |", "| --- | ---: | ---: | ---: | ---: | ---: | --- | ---: |"]
    for stage, (nbytes, flops) in work.items():
        mem, comp = nbytes / bandwidth * 1e3, flops / peak * 1e3
        floor = max(mem, comp)
        rows.append(f"| {stage} | {ms[stage]:.1f} | {nbytes / 1e6:.1f} | {flops / 1e9:.2f} | "
                    f"{mem:.2f} | {comp:.2f} | {'compute' if comp > mem else 'memory'} | "
                    f"{ms[stage] / floor:.1f}x |")
        if stage == "voxelize" and pipe.config.level_ground:
            rows.append(f"| (of which the ground fit and levelling, timed apart) | "
                        f"{ms['ground']:.1f} | | | | | | |")
    served = sum(ms[s] for s in work)  # the ground fit is inside voxelize
    rows.append(f"\nall stages {served:.1f} ms ({1e3 / served:.1f} fps in-process); "
                f"all stages / 3dnet = {served / ms['3dnet']:.2f}")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", default=None,
                    help="bundle folder (repeat for several; default: the shipped one, and an "
                         "untrained paper export where torch is installed)")
    ap.add_argument("--provider", default="cpu", help="cpu, openvino or cuda (default cpu)")
    ap.add_argument("--precision", default="auto")
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    ap.add_argument("--runs", type=int, default=20)
    args = ap.parse_args()
    bodies = [(SAMPLES / f"{i:06d}.bin").read_bytes() for i in range(3)]
    with tempfile.TemporaryDirectory() as tmp:
        models = args.model
        if models is None:
            models = [None]
            try:
                from benchmarks.bench_pipeline import export_temporary
                models.append(export_temporary(None, "paper", Path(tmp)))
            except ImportError as e:
                print(f"(no paper bundle: {e}; pass --model)")
        pipes = [Pipeline(m, provider=args.provider, precision=args.precision,
                          threads=args.threads) for m in models]
        import onnxruntime as ort

        bandwidth = copy_bandwidth()
        best_bw = max(bandwidth.values())
        peak = matmul_peak(pipes[0].provider, pipes[0].precision, args.threads)
        print(f"{cpu_name()} ({cpu_features()}), {os.cpu_count()} CPUs; load average "
              f"{load_average()} at the start; onnxruntime {ort.__version__}")
        print("copy bandwidth (read + write): " + ", ".join(
            f"{b / 1e9:.1f} GB/s with {t} thread{'s' if t > 1 else ''}"
            for t, b in bandwidth.items()) + f"; {pipes[0].runtime} MatMul 2048^3 peak "
            f"{peak / 1e9:.0f} GFLOP/s\n")
        for pipe in pipes:
            pipe.warmup()
            ms, work = measure(pipe, bodies, args.runs)
            print(f"### {pipe.config.preset} ({pipe.bundle.name}), {pipe.runtime}, "
                  f"{args.runs} rounds x 3 real frames\n")
            print(table(pipe, ms, work, best_bw, peak) + "\n")
        print(f"load average {load_average()} at the end")


if __name__ == "__main__":
    main()
