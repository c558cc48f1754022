"""`yolo3d predict --ray`: the served Pipeline mapped over a split's frames with Ray Data.

The frames are a Dataset of frame ids. A fixed pool of actors (`--replicas`, each holding
`--cpus-per-replica` CPUs and running onnxruntime on as many threads) loads the bundle once per
actor and maps batches of ids to the text of their result files. Each actor reads its frames'
files itself and runs them through the very steps of `yolo3d predict --model`
(model.results.read_frame, Pipeline.detect, frame_results, kitti.format_labels), so the clouds
never cross Ray's object store: only ids go out and a few hundred bytes of text per frame come
back. The driver writes each file as its batch streams back, so --out ends up byte for byte as
the plain command writes it.

The map is stateless per frame (no shuffle, no order between frames), so it scales with the
actors until the reading of the files or the driver's writing limits it; the data folder and
the bundle must be at the same path on every node (the shipped bundle is, with yolo3d installed).

A frame whose files cannot be read (model.results.FRAME_ERRORS: a truncated .bin, a missing
calib) is reported by name and the others still finish, as on the plain path: FramesFailed at the
end names every such frame. Any other error stops the run.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from yolo3d.model import kitti
from yolo3d.model.results import FRAME_ERRORS, FramesFailed, frame_results, read_frame
from yolo3d.ray_cluster import Cluster, connected, require_ray

# Frames per batch handed to an actor: small, so that the frames spread evenly over the actors
# and the progress moves steadily; a frame takes ~100 ms or more, against about a millisecond
# of Ray's overhead per batch.
BATCH_SIZE = 2


class FrameDetector:
    """One actor of the pool: a Pipeline loaded once, mapping batches of frame ids to the text
    of their KITTI result files (Ray Data builds it; the driver never does)."""

    def __init__(self, root: str, model: str | None, provider: str, precision: str,
                 threads: int, score_threshold: float | None):
        """root: the KITTI-layout folder; model: a bundle folder (None: the shipped one);
        provider, precision: as Pipeline takes them; threads: onnxruntime's per session;
        score_threshold: None for the config's eval_score_threshold, as `yolo3d predict`."""
        from yolo3d.server.pipeline import Pipeline

        self.root = Path(root)
        self.pipeline = Pipeline(model, provider=provider, precision=precision, threads=threads)
        config = self.pipeline.config
        self.options = self.pipeline.options(
            config.eval_score_threshold if score_threshold is None else score_threshold)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """{"frame_id": (B,) str} -> {"frame_id": (B,) str, "text": (B,) str, the result
        file's content ("" for a frame without detections, or that failed), "error": (B,) str,
        why the frame's files could not be read ("" for none), "runtime": (B,) str}."""
        texts, errors = [], []
        for fid in batch["frame_id"]:
            try:
                frame = read_frame(self.root, str(fid))
            except FRAME_ERRORS as e:
                texts.append("")
                errors.append(str(e) or type(e).__name__)
                continue
            labels = frame_results(self._detect, *frame, self.pipeline.config)
            texts.append(kitti.format_labels(labels))
            errors.append("")
        n = len(batch["frame_id"])
        return {"frame_id": batch["frame_id"], "text": np.array(texts, dtype=object),
                "error": np.array(errors, dtype=object),
                "runtime": np.array([self.pipeline.runtime] * n, dtype=object)}

    def _detect(self, points: np.ndarray):
        """points (N, 4) float32 -> Detections, with the run's resolved options."""
        return self.pipeline.run(points, self.options).detections


@dataclass(frozen=True)
class RayRun:
    """What a run on Ray did: frames written, the replicas, and the runtimes they ran on."""

    frames: int
    replicas: int
    runtimes: tuple[str, ...]


def predict_on_ray(root: Path, frame_ids: list[str], out: Path, *, model: str | Path | None = None,
                   provider: str = "auto", precision: str = "auto",
                   score_threshold: float | None = None, replicas: int = 1,
                   cpus_per_replica: int = 1, progress: bool = True) -> RayRun:
    """Write one KITTI result file per frame of `frame_ids` into `out`, on the Ray this process
    is connected to (ray.init done by the caller) -> RayRun. replicas actors of
    cpus_per_replica CPUs each (onnxruntime threads); the other arguments as `yolo3d predict`
    takes them. FramesFailed after the others are written when some frames could not be read."""
    import ray
    import ray.data
    from tqdm import tqdm

    if replicas < 1 or cpus_per_replica < 1:
        raise ValueError(f"--replicas and --cpus-per-replica must be >= 1, got {replicas} and "
                         f"{cpus_per_replica}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not frame_ids:
        return RayRun(0, replicas, ())
    context = ray.data.DataContext.get_current()
    bars = context.enable_progress_bars
    # One bar, ours, counting frames as the plain path's does; a Dataset keeps a copy of the
    # context it was made under, so the driver's own is left as it was.
    context.enable_progress_bars = False
    try:
        ds = ray.data.from_items([{"frame_id": fid} for fid in frame_ids]).map_batches(
            FrameDetector, batch_size=BATCH_SIZE, batch_format="numpy",
            compute=ray.data.ActorPoolStrategy(size=replicas), num_cpus=cpus_per_replica,
            fn_constructor_kwargs=dict(
                root=str(Path(root).resolve()),
                model=None if model is None else str(Path(model).resolve()),
                provider=provider, precision=precision, threads=cpus_per_replica,
                score_threshold=score_threshold))
    finally:
        context.enable_progress_bars = bars
    failures, runtimes = {}, set()
    with tqdm(total=len(frame_ids), desc="predict", unit="frame", leave=False,
              disable=not progress) as bar:
        for batch in ds.iter_batches(batch_size=None, batch_format="numpy"):
            for fid, text, error, runtime in zip(batch["frame_id"], batch["text"],
                                                 batch["error"], batch["runtime"]):
                if error:
                    failures[str(fid)] = str(error)
                else:
                    # kitti.write_labels's own write: the same bytes as the plain path's
                    (out / f"{fid}.txt").write_text(str(text))
                runtimes.add(str(runtime))
            bar.update(len(batch["frame_id"]))
    if failures:
        # The order of the split, not of completion, as the plain path reports them.
        raise FramesFailed({f: failures[f] for f in frame_ids if f in failures},
                           len(frame_ids), out)
    return RayRun(len(frame_ids), replicas, tuple(sorted(runtimes)))


def replicas_for(cluster: Cluster, replicas: int | None, cpus_per_replica: int) -> int:
    """The pool's size: `replicas`, or as many as the cluster's CPUs hold (at least 1) when
    None. ValueError when a Ray started for this command cannot hold the pool (it would wait
    forever for CPUs that never come; a running cluster may be one that scales up)."""
    if cpus_per_replica < 1 or (replicas is not None and replicas < 1):
        raise ValueError(f"--replicas and --cpus-per-replica must be >= 1, got {replicas} and "
                         f"{cpus_per_replica}")
    if replicas is None:
        replicas = max(1, cluster.cpus // cpus_per_replica)
    if cluster.local and replicas * cpus_per_replica > cluster.cpus:
        raise ValueError(f"--replicas {replicas} x --cpus-per-replica {cpus_per_replica} needs "
                         f"{replicas * cpus_per_replica} CPUs; the Ray started here has "
                         f"{cluster.cpus}")
    return replicas


def predict_with_ray(address: str, root: Path, frame_ids: list[str], out: Path, *,
                     model: str | Path | None = None, provider: str = "auto",
                     precision: str = "auto", score_threshold: float | None = None,
                     replicas: int | None = None, cpus_per_replica: int | None = None,
                     progress: bool = True) -> RayRun:
    """`yolo3d predict --ray ADDRESS`: the bundle checked here first (one clear error before
    any Ray starts), then predict_on_ray on the cluster of `address` (yolo3d.ray_cluster:
    "local" starts one for the run) -> RayRun. replicas None: as many as the CPUs hold;
    cpus_per_replica None: 1."""
    from yolo3d.server.pipeline import Pipeline

    cpus_per_replica = 1 if cpus_per_replica is None else cpus_per_replica
    require_ray()

    # Loaded once here, unwarmed: a bad bundle, runtime or threshold is one line now rather
    # than an actor's traceback, and the line the plain path prints names the model.
    pipeline = Pipeline(model, provider=provider, precision=precision, threads=1)
    config = pipeline.config
    pipeline.options(config.eval_score_threshold if score_threshold is None else score_threshold)
    with connected(address, ("data",)) as cluster:
        n = replicas_for(cluster, replicas, cpus_per_replica)
        print(f"model {pipeline.bundle.name} ({config.preset}, {pipeline.bundle.hash}) on Ray: "
              f"{n} replica{'s' if n > 1 else ''} x {cpus_per_replica} CPU of {cluster.cpus}",
              file=sys.stderr)
        del pipeline
        run = predict_on_ray(root, frame_ids, out, model=model, provider=provider,
                             precision=precision, score_threshold=score_threshold, replicas=n,
                             cpus_per_replica=cpus_per_replica, progress=progress)
    print(f"ran on {', '.join(run.runtimes) or 'no frames'}", file=sys.stderr)
    return run
