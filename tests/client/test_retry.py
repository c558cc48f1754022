"""The retry rules: the server's Retry-After read as seconds, and the wait before each retry
(tests/client/test_sdk.py checks the clients follow them against a scripted server)."""
from __future__ import annotations

from datetime import datetime, timedelta, timezone
from email.utils import format_datetime

from yolo3d.client.retry import retry_after_seconds, retry_delay


def test_header_helpers():
    assert retry_after_seconds("3") == 3.0 and retry_after_seconds(" 1.5 ") == 1.5
    assert retry_after_seconds("-2") == 0.0
    assert retry_after_seconds(None) is None and retry_after_seconds("soon") is None
    now = datetime(2026, 1, 1, 12, 0, 0, tzinfo=timezone.utc)
    assert retry_after_seconds(format_datetime(now + timedelta(seconds=7), usegmt=True),
                               now=now) == 7.0
    assert retry_delay(0, 0.5, None, 30) == 0.5 and retry_delay(3, 0.5, None, 30) == 4.0
    assert retry_delay(10, 0.5, None, 30) == 30 and retry_delay(0, 0.5, 120.0, 30) == 30
    assert retry_delay(2, 0.5, 0.0, 30) == 0.0
