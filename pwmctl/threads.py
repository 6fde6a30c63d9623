"""Small dense linear algebra runs single-threaded: BLAS threads only cost time at this project's sizes.

The identification, the tuner and the loop work on matrices of a few rows (expm of 6x6 in the model fits, 40x8
QPs). A multithreaded OpenBLAS spends more on waking and synchronizing its threads than on the arithmetic, and
on a shared 2-core machine under load it is several times slower (``pwmctl identify``: 48 s against 23 s). The
public entry points that do such work run under :func:`single_threaded_blas`; a sweep's processes, one per core,
are the parallelism.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

from threadpoolctl import threadpool_limits

F = TypeVar("F", bound=Callable[..., Any])


def single_threaded_blas(func: F) -> F:
    """Run ``func`` with the BLAS thread pools limited to one thread (restored on return)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with threadpool_limits(limits=1, user_api="blas"):
            return func(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
