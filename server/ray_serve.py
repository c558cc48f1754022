"""`yolo3d serve --ray`: the service's very app on Ray Serve, its replicas and its queue.

Each replica of the deployment builds the app with create_app (`@serve.ingress` with the app
built in the replica, `__serve_build_asgi_app__`), and Ray Serve runs the app's lifespan there:
every replica loads and warms its own Pipeline, and serves the same routes, error handlers and
wire schemas as `yolo3d serve` (POST /v1/detect, GET /v1/model, /healthz, /readyz, /metrics,
/docs, the Open Inference Protocol's /v2). Ray Serve's HTTP proxy takes the requests and routes
each to a replica.

Backpressure is Ray Serve's own, from the same settings (`ray_limits`):

    max_concurrent  -> max_ongoing_requests   requests one replica holds at once
    max_queue       -> max_queued_requests    requests waiting at the proxy for a free replica
    retry_after_s   -> backpressure_config    past both: 503 + Retry-After, as `yolo3d serve`

Each replica's own admission gate is sized never to refuse what Ray Serve lets through, so a
503 for overload comes from one place. Replicas: a fixed number, or autoscaling between
--replicas and --max-replicas on the requests in flight per replica.

    yolo3d serve --ray [ADDRESS] [--replicas N] [--max-replicas M] [--cpus-per-replica C]
    serve run yolo3d.server.ray_serve:app_builder [model=DIR] [replicas=N] [max_queue=Q] ...
"""
from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

from yolo3d.ray_cluster import Cluster, connected, import_ray, require_ray
from yolo3d.server.app import create_app
from yolo3d.server.settings import Settings

APP_NAME = "yolo3d"
# A replica whose model fails to load fails the same way again: retried a few times for a
# passing cause, then the deployment is reported failed rather than retried for minutes.
CONSTRUCTOR_RETRIES = 3
BUILDER_ARGS = ("replicas", "max_replicas", "cpus_per_replica")


def ray_limits(settings: Settings) -> tuple[int, int]:
    """The service's settings -> Ray Serve's (max_ongoing_requests per replica,
    max_queued_requests at the proxy): a replica holds as many requests as one `yolo3d serve`
    process runs at once, and the proxy queues as many as it would. With R replicas, R *
    max_ongoing + max_queued requests are in at once; the next is refused with 503."""
    return settings.max_concurrent, settings.max_queue


def replica_settings(settings: Settings, cpus_per_replica: int, max_ongoing: int) -> Settings:
    """The settings each replica's app runs with -> a copy of `settings`: onnxruntime on the
    replica's cpus_per_replica unless threads was set, the bundle's path made absolute (a
    replica's working folder is not the command's), and a gate that admits the max_ongoing
    requests Ray Serve may send it (its own 503 would otherwise come first)."""
    update: dict = {"max_queue": max(settings.max_queue, max_ongoing - settings.max_concurrent)}
    if settings.threads is None:
        update["threads"] = cpus_per_replica
    if settings.model is not None:
        update["model"] = Path(settings.model).resolve()
    return settings.model_copy(update=update)


def check_sizes(replicas: int, max_replicas: int | None, cpus_per_replica: int) -> None:
    """ValueError for a replica or CPU count below 1, or max_replicas below replicas."""
    if replicas < 1 or cpus_per_replica < 1:
        raise ValueError(f"--replicas and --cpus-per-replica must be >= 1, got {replicas} and "
                         f"{cpus_per_replica}")
    if max_replicas is not None and max_replicas < replicas:
        raise ValueError(f"--max-replicas {max_replicas} is below --replicas {replicas}")


def deployment(settings: Settings, replicas: int = 1, max_replicas: int | None = None,
               cpus_per_replica: int = 1, max_ongoing_requests: int | None = None,
               max_queued_requests: int | None = None):
    """The service as a bound Ray Serve application -> ray.serve.Application, to serve.run.
    replicas: how many, or the fewest when max_replicas is given (autoscaling up to it on the
    requests in flight per replica); cpus_per_replica: the CPUs each holds. The limits default
    to ray_limits(settings). ValueError as check_sizes raises it."""
    check_sizes(replicas, max_replicas, cpus_per_replica)
    serve = import_ray("serve").serve
    from ray.serve.config import AutoscalingConfig, BackpressureConfig

    max_ongoing, max_queued = ray_limits(settings)
    max_ongoing = max_ongoing if max_ongoing_requests is None else max_ongoing_requests
    max_queued = max_queued if max_queued_requests is None else max_queued_requests
    scaling: dict = {"num_replicas": replicas}
    if max_replicas is not None:
        scaling = {"autoscaling_config": AutoscalingConfig(
            min_replicas=replicas, initial_replicas=replicas, max_replicas=max_replicas,
            # A replica is busy once it holds what it can run: more than that is waiting.
            target_ongoing_requests=max_ongoing)}

    @serve.deployment(
        name=APP_NAME, ray_actor_options={"num_cpus": cpus_per_replica},
        max_ongoing_requests=max_ongoing, max_queued_requests=max_queued,
        backpressure_config=BackpressureConfig(status_code=503,
                                               retry_after_s=settings.retry_after_s),
        max_constructor_retry_count=CONSTRUCTOR_RETRIES, **scaling)
    @serve.ingress()
    class Yolo3DService:
        """One replica: create_app's app over its own Pipeline, loaded by the app's lifespan."""

        def __init__(self, settings: Settings):
            """settings: the replica's (replica_settings)."""
            self.settings = settings

        def __serve_build_asgi_app__(self):
            """Ray Serve's hook, called once in the replica -> the FastAPI app to serve."""
            return create_app(self.settings)

    return Yolo3DService.bind(replica_settings(settings, cpus_per_replica, max_ongoing))


def app_builder(args: dict[str, str]):
    """`serve run yolo3d.server.ray_serve:app_builder key=value ...` -> the Application.
    args: the service's settings by field name (model, provider, precision, threads,
    max_concurrent, max_queue, retry_after_s, api_key, ...; YOLO3D_* variables fill the rest)
    and replicas, max_replicas, cpus_per_replica. ValueError, one line, for a bad value."""
    from yolo3d.server.serve import settings_from

    args = dict(args)
    sizes = {}
    for key in BUILDER_ARGS:
        if key in args:
            value = args.pop(key)
            try:
                sizes[key] = int(value)
            except ValueError:
                raise ValueError(f"{key} must be a whole number, got {value!r}") from None
    return deployment(settings_from(args), **sizes)


def _check(settings: Settings) -> str:
    """Load the settings' bundle on its runtime here, unwarmed, so that a bad bundle, runtime
    or graph is one line before any Ray starts -> the line naming the model. BundleError /
    ValueError when it cannot serve."""
    from yolo3d.server.pipeline import Pipeline

    pipeline = Pipeline(settings.model, provider=settings.provider, precision=settings.precision,
                        threads=1)
    bundle = pipeline.bundle
    return f"{bundle.name} ({bundle.preset}, {bundle.hash}) on {pipeline.runtime}"


def serve_on_ray(given: dict[str, object], address: str, replicas: int | None = None,
                 max_replicas: int | None = None, cpus_per_replica: int | None = None) -> int:
    """`yolo3d serve --ray ADDRESS`: serve until SIGTERM or SIGINT -> the exit status 0.
    given: the settings set on the command line (as serve.serve takes them); address as
    yolo3d.ray_cluster.connected takes it; replicas (default 1), max_replicas,
    cpus_per_replica (default 1) as deployment takes them. ValueError, one line, for anything
    wrong found before the deployment starts."""
    from yolo3d.server.serve import settings_from

    settings = settings_from(given)
    if settings.workers != 1:
        raise ValueError("--workers is uvicorn's; on Ray Serve, --replicas sets the copies")
    sizes = (1 if replicas is None else replicas, max_replicas,
             1 if cpus_per_replica is None else cpus_per_replica)
    check_sizes(*sizes)
    require_ray()
    model = _check(settings)
    with connected(address, ("serve",)) as cluster:  # the first import of ray: see connected
        _serve_until_stopped(cluster, deployment(settings, *sizes), settings, model)
    return 0


def _serve_until_stopped(cluster: Cluster, app, settings: Settings, model: str) -> None:
    """Run `app` on Ray Serve's proxy at settings.host:port on `cluster` until SIGTERM or
    SIGINT, then take it down: all of Serve on a Ray started for this command, only this
    application on a running cluster (other applications may share its Serve) -> None."""
    serve = cluster.ray.serve
    # On a cluster whose Serve already runs, its proxy's address stays what it is.
    serve.start(http_options={"host": settings.host, "port": settings.port})
    stop = threading.Event()
    try:
        serve.run(app, name=APP_NAME, route_prefix="/")  # returns once every replica is ready
        print(f"yolo3d serve: {model} on http://{settings.host}:{settings.port} (Ray Serve)",
              file=sys.stderr, flush=True)
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        while not stop.wait(1.0):
            pass
    finally:
        if cluster.local:
            serve.shutdown()
        else:
            serve.delete(APP_NAME)
