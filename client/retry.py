"""When the clients retry a request and how long they wait first.

A request that fails for a passing reason (the server unreachable, a timeout, 502/503/504) is
retried with exponential backoff, honouring the server's Retry-After; a 4xx is the caller's
mistake and never retried. The clients' request loops (client.sdk) ask these functions."""
from __future__ import annotations

import email.utils
from datetime import datetime, timezone

# Statuses that say "not now" rather than "not this": 503 is the service's own (overloaded, or
# the model still loading); 502 and 504 come from a proxy in front of a restarting server.
RETRY_STATUSES = frozenset({502, 503, 504})


def retry_after_seconds(value: str | None, now: datetime | None = None) -> float | None:
    """A Retry-After header (delay seconds, or an HTTP date) -> seconds from now, or None when
    absent or unreadable."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    now = now or datetime.now(timezone.utc)
    return max(0.0, (when - now).total_seconds())


def retry_delay(attempt: int, backoff: float, retry_after: float | None,
                max_delay: float) -> float:
    """Seconds to wait before retry number `attempt` (0 for the first): the server's
    Retry-After when it gave one, else backoff * 2**attempt; never more than max_delay, so a
    server asking for minutes cannot stall the caller past its own budget."""
    wait = retry_after if retry_after is not None else backoff * (2 ** attempt)
    return min(max(wait, 0.0), max_delay)
