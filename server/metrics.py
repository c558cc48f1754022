"""Prometheus metrics of the service, kept and rendered by prometheus-client.

    yolo3d_requests_total{endpoint, status}     counter
    yolo3d_stage_seconds{stage}                 histogram of each /v1/detect stage
    yolo3d_request_seconds{endpoint}            histogram of whole requests
    yolo3d_in_flight                            gauge: inferences running or queued
    yolo3d_rejected_total{reason}               counter: 503s for overload, 413s for size ...

One `Metrics` object lives on each app, in one of two modes, chosen when it is made:

- one process (PROMETHEUS_MULTIPROC_DIR unset: `yolo3d serve` with one worker, an app built
  in-process by create_app): the values live in the object, registered in its own
  CollectorRegistry (none is global), so two apps in one process count apart;
- several processes (PROMETHEUS_MULTIPROC_DIR set before the process started, as `yolo3d serve
  --workers N` does for its workers): prometheus-client keeps every process's values in files in
  that directory, and a scrape, whichever worker answers it, adds up all of them: the whole
  server, not the one worker that happened to answer.

Either way the object's registry collects, prometheus-client counts and adds up, and `_text`
writes the same text: the same families in the same order, the labels in the order this
service always wrote them, and no `_created` series (the one-process mode would add them, the
other cannot).
"""
from __future__ import annotations

import glob
import os

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client import multiprocess, values
from prometheus_client.samples import Sample
from prometheus_client.utils import floatToGoString

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
# Seconds: fine steps around a 60-150 ms frame, coarse ones for overload.
BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.5,
           5.0, 10.0)


class Metrics:
    """The service's counters, histograms and gauge; `directory` is the multiprocess directory,
    or None in the one-process mode."""

    def __init__(self) -> None:
        """Takes nothing: the mode follows PROMETHEUS_MULTIPROC_DIR. RuntimeError when that
        variable was set after prometheus-client was imported (its values would stay in memory,
        where no other worker's scrape sees them)."""
        self.directory = os.environ.get(MULTIPROC_ENV) or None
        if self.directory and values.ValueClass is values.MutexValue:
            raise RuntimeError(f"{MULTIPROC_ENV} is set, but was not when prometheus_client was "
                               "first imported: set it before the process starts")
        self.registry = CollectorRegistry()
        # In the multiprocess mode the values go to the files whatever the registry; registering
        # them too would render this process's values beside the sum that already holds them.
        own = None if self.directory else self.registry
        self._labels: dict[str, tuple[str, ...]] = {}

        def made(kind, name: str, help_: str, labels: tuple[str, ...] = (), **kw):
            """A `kind` (Counter, Gauge, Histogram) of that name, help and label names, with
            `kw` for its constructor; -> it, its label names recorded for the text."""
            self._labels[name] = labels
            return kind(name, help_, labels, registry=own, **kw)

        # Declared in the order they are rendered.
        self.requests = made(Counter, "yolo3d_requests", "Requests by endpoint and HTTP status.",
                             ("endpoint", "status"))
        self.rejected = made(Counter, "yolo3d_rejected",
                             "Requests refused before inference, by reason.", ("reason",))
        # livesum: the server's count is the sum over the workers alive now; an exited worker's
        # requests are no longer in flight.
        self.in_flight = made(Gauge, "yolo3d_in_flight",
                              "Inferences running or waiting for their turn.",
                              multiprocess_mode="livesum")
        self.stages = made(Histogram, "yolo3d_stage_seconds", "Time per stage of /v1/detect.",
                           ("stage",), buckets=BUCKETS)
        self.latency = made(Histogram, "yolo3d_request_seconds",
                            "Time per request, from the first byte read to the answer.",
                            ("endpoint",), buckets=BUCKETS)
        self._declared = (self.requests, self.rejected, self.in_flight, self.stages, self.latency)
        if self.directory:
            multiprocess.MultiProcessCollector(self.registry, self.directory)

    def request(self, endpoint: str, status: int, seconds: float) -> None:
        """Counts one answer of `endpoint` with HTTP `status`, which took `seconds`; -> None."""
        self.requests.labels(endpoint, str(status)).inc()
        self.latency.labels(endpoint).observe(seconds)

    def reject(self, reason: str) -> None:
        """Counts one request refused for `reason` (a status code, or `overloaded`); -> None."""
        self.rejected.labels(reason).inc()

    def stage_times(self, timings_ms: dict[str, float]) -> None:
        """Observes one answered detection's stage timings ({stage: milliseconds}); -> None."""
        for stage, ms in timings_ms.items():
            self.stages.labels(stage).observe(ms / 1e3)

    def set_in_flight(self, n: int) -> None:
        """This process's count of admitted detection requests, `n`, into the gauge; -> None.
        Kept up to date as the count changes, so that another worker's scrape sees it."""
        self.in_flight.set(n)

    def render(self, in_flight: int) -> str:
        """The exposition text of the whole server; `in_flight` is this process's admission
        gate's count, read at the time."""
        self.set_in_flight(in_flight)
        if self.directory:
            _forget_dead_processes(self.directory)
        return _text(self)

    def close(self) -> None:
        """At this process's shutdown: drops its live gauges from the multiprocess directory,
        so that they stop adding to the server's (a no-op in the one-process mode); -> None."""
        if self.directory:
            multiprocess.mark_process_dead(os.getpid(), self.directory)


def _families(metrics: Metrics):
    """-> (family, its label names) of each metric `metrics` declares, in its order, from its
    registry; a family no process has written yet comes empty (the multiprocess collector
    only knows what is in the files), so that its HELP and TYPE are there all the same."""
    got = {family.name: family for family in metrics.registry.collect()}
    for declared in metrics._declared:
        (empty,) = declared.describe()
        yield got.get(empty.name, empty), metrics._labels[empty.name]


def _text(metrics: Metrics) -> str:
    """The exposition text (format 0.0.4) of `metrics`' registry. Not prometheus-client's
    generate_latest: that one sorts the labels by name (`le` before `stage`), and adds
    `_created` series in the one-process mode only; this keeps the labels in their declared
    order, `le` last, as this service always wrote them."""
    out = []
    for family, names in _families(metrics):
        name = family.name + ("_total" if family.type == "counter" else "")
        out += [f"# HELP {name} {_escape(family.documentation, quotes=False)}",
                f"# TYPE {name} {family.type}"]
        order = {label: i for i, label in enumerate(names + ("le",))}
        # The multiprocess collector's samples come in the order it read its files.
        for s in sorted(family.samples, key=lambda s: _sample_key(s, names)):
            if s.name.endswith("_created"):
                continue
            labels = ",".join(f'{k}="{_escape(str(v))}"' for k, v in
                              sorted(s.labels.items(), key=lambda kv: order.get(kv[0], 99)))
            out.append(f"{s.name}{{{labels}}} {floatToGoString(s.value)}" if labels
                       else f"{s.name} {floatToGoString(s.value)}")
    return "\n".join(out) + "\n"


def _escape(text: str, quotes: bool = True) -> str:
    """`text` escaped for the exposition format: backslashes, line breaks and (in a label
    value) double quotes; -> it."""
    text = text.replace("\\", "\\\\").replace("\n", "\\n")
    return text.replace('"', '\\"') if quotes else text


def _sample_key(s: Sample, names: tuple[str, ...]) -> tuple:
    """Where sample `s` goes among its family's, whose labels are `names`: by those labels'
    values, then a histogram's buckets by bound, its _count, its _sum."""
    le = s.labels.get("le")
    within = (0, float(le)) if le is not None else (
        1 if s.name.endswith("_count") else 2 if s.name.endswith("_sum") else 0, 0.0)
    return tuple(s.labels.get(n, "") for n in names), within


def _forget_dead_processes(directory: str) -> None:
    """Drops, from `directory`, the live gauges of processes that no longer exist (a worker that
    was killed never runs its shutdown, and uvicorn, which replaces it, has no hook to say so);
    -> None."""
    for path in glob.glob(os.path.join(directory, "gauge_live*_*.db")):
        pid = os.path.basename(path)[:-3].rsplit("_", 1)[1]
        if not pid.isdigit() or _alive(int(pid)):
            continue
        try:
            multiprocess.mark_process_dead(int(pid), directory)
        except FileNotFoundError:  # another worker's scrape got there first
            pass


def _alive(pid: int) -> bool:
    """Whether process `pid` exists (a zombie, not yet reaped, still does)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
