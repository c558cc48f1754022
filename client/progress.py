"""The `progress` of detect_many: a callback of the caller's, or a tqdm bar on stderr."""
from __future__ import annotations

from collections.abc import Callable

# Called as progress(done, total) each time one request of `detect_many` finishes.
ProgressCallback = Callable[[int, int], None]


def _tqdm_progress(total: int, desc: str):
    """-> (callback, close): a tqdm bar on stderr fed by the callback."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="frame", leave=False)

    def update(done: int, total: int) -> None:
        bar.update(done - bar.n)

    return update, bar.close


def _progress_hooks(progress: bool | ProgressCallback, total: int
                    ) -> tuple[ProgressCallback | None, Callable[[], None] | None]:
    """detect_many's `progress` -> (callback or None, closer or None)."""
    if callable(progress):
        return progress, None
    if progress:
        return _tqdm_progress(total, "detect")
    return None, None
