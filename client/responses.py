"""Reading the server's answers: a success's body into the client's models, an error status
into a `Yolo3DHTTPError` carrying the server's own sentence."""
from __future__ import annotations

import httpx
from pydantic import ValidationError

from yolo3d.client.errors import Yolo3DError, Yolo3DHTTPError
from yolo3d.client.models import DetectResponse
from yolo3d.client.payload import DETECT_PATH
from yolo3d.client.retry import retry_after_seconds


def _error_detail(resp: httpx.Response) -> str:
    """The server's sentence from a `{"detail": ...}` body; FastAPI's list-of-errors form and
    non-JSON bodies (a proxy's HTML page) are flattened into one line too."""
    try:
        detail = resp.json().get("detail")
    except (ValueError, AttributeError):
        detail = None
    if isinstance(detail, str) and detail:
        return detail
    if isinstance(detail, list):
        parts = []
        for err in detail:
            if isinstance(err, dict):
                loc = ".".join(str(x) for x in err.get("loc", ()) if x not in ("query", "body"))
                parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
            else:
                parts.append(str(err))
        return "; ".join(parts)
    text = " ".join(resp.text.split())[:200]
    return text or resp.reason_phrase or "no detail given"


def _check_response(resp: httpx.Response) -> None:
    """Raise the Yolo3DHTTPError of an error status; a success passes."""
    if resp.is_success:
        return
    raise Yolo3DHTTPError(resp.status_code, _error_detail(resp),
                          retry_after_seconds(resp.headers.get("retry-after")))


def _parse_detect(resp: httpx.Response) -> DetectResponse:
    """A success's body -> the DetectResponse, or a Yolo3DError when it is not in the wire
    format (a proxy's page, another service on the port)."""
    try:
        return DetectResponse.model_validate(resp.json())
    except (ValueError, ValidationError) as e:  # JSONDecodeError is a ValueError
        raise Yolo3DError(f"the server's answer to {DETECT_PATH} is not a DetectResponse: "
                          f"{str(e).splitlines()[0]}") from None


def _parse_json(resp: httpx.Response, path: str) -> dict:
    """A success's body (the answer to `path`) -> the JSON object, or a Yolo3DError."""
    try:
        data = resp.json()
    except ValueError:
        raise Yolo3DError(f"the server's answer to {path} is not JSON") from None
    if not isinstance(data, dict):
        raise Yolo3DError(f"the server's answer to {path} is not a JSON object")
    return data
