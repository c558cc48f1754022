"""What several benchmarks print or start: the load average, a served model (tests/serving.py)."""
from __future__ import annotations

import os


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, as text ("n/a" where the OS has none)."""
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"
