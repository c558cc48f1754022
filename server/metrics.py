"""Prometheus metrics of the service, in the text exposition format (no client library needed).

    yolo3d_requests_total{endpoint, status}     counter
    yolo3d_stage_seconds{stage}                 histogram of each /v1/detect stage
    yolo3d_request_seconds{endpoint}            histogram of whole requests
    yolo3d_in_flight                            gauge: inferences running or queued
    yolo3d_rejected_total{reason}               counter: 503s for overload, 413s for size ...

One `Metrics` object lives on the app (no module-level registry), and is only touched from the
event loop's thread, so no lock is needed.
"""
from __future__ import annotations

import bisect
from collections import defaultdict

# Seconds: fine steps around a 60-150 ms frame, coarse ones for overload.
BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.5,
           5.0, 10.0)


class Histogram:
    def __init__(self) -> None:
        self.counts = [0] * (len(BUCKETS) + 1)  # the last one is +Inf
        self.sum = 0.0
        self.n = 0

    def observe(self, seconds: float) -> None:
        self.counts[bisect.bisect_left(BUCKETS, seconds)] += 1
        self.sum += seconds
        self.n += 1


class Metrics:
    def __init__(self) -> None:
        self.requests: dict[tuple[str, int], int] = defaultdict(int)
        self.rejected: dict[str, int] = defaultdict(int)
        self.stages: dict[str, Histogram] = defaultdict(Histogram)
        self.latency: dict[str, Histogram] = defaultdict(Histogram)

    def request(self, endpoint: str, status: int, seconds: float) -> None:
        self.requests[(endpoint, status)] += 1
        self.latency[endpoint].observe(seconds)

    def stage_times(self, timings_ms: dict[str, float]) -> None:
        for stage, ms in timings_ms.items():
            self.stages[stage].observe(ms / 1e3)

    def render(self, in_flight: int) -> str:
        """The exposition text; `in_flight` is the admission gate's count, read at the time."""
        out = ["# HELP yolo3d_requests_total Requests by endpoint and HTTP status.",
               "# TYPE yolo3d_requests_total counter"]
        for (endpoint, status), n in sorted(self.requests.items()):
            out.append(f'yolo3d_requests_total{{endpoint="{endpoint}",status="{status}"}} {n}')
        out += ["# HELP yolo3d_rejected_total Requests refused before inference, by reason.",
                "# TYPE yolo3d_rejected_total counter"]
        for reason, n in sorted(self.rejected.items()):
            out.append(f'yolo3d_rejected_total{{reason="{reason}"}} {n}')
        out += ["# HELP yolo3d_in_flight Inferences running or waiting for their turn.",
                "# TYPE yolo3d_in_flight gauge", f"yolo3d_in_flight {in_flight}"]
        out += _histograms("yolo3d_stage_seconds", "stage", self.stages,
                           "Time per stage of /v1/detect.")
        out += _histograms("yolo3d_request_seconds", "endpoint", self.latency,
                           "Time per request, from the first byte read to the answer.")
        return "\n".join(out) + "\n"


def _histograms(name: str, label: str, hists: dict[str, Histogram], help_: str) -> list[str]:
    out = [f"# HELP {name} {help_}", f"# TYPE {name} histogram"]
    for key, h in sorted(hists.items()):
        cumulative = 0
        for bound, count in zip(BUCKETS, h.counts):
            cumulative += count
            out.append(f'{name}_bucket{{{label}="{key}",le="{bound}"}} {cumulative}')
        out.append(f'{name}_bucket{{{label}="{key}",le="+Inf"}} {h.n}')
        out.append(f'{name}_sum{{{label}="{key}"}} {h.sum:.6f}')
        out.append(f'{name}_count{{{label}="{key}"}} {h.n}')
    return out
