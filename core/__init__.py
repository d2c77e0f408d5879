"""ELPS: ex-vivo lymphatic perfusion system software.

Stages: ``elps.acquisition`` (rig, controller, protocols, run directory writer),
``elps.processing``, ``elps.metrics`` and ``elps.reports``; this core holds what they share.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from elps.processing.pipeline import ProcessedRun

try:
    __version__ = version("elps")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

if TYPE_CHECKING:
    from elps.runs import open_run


def __getattr__(name: str) -> Any:
    """``elps.open_run``, imported on first use: ``elps.runs`` needs pandas and xarray
    (~0.4 s), which an acquisition does not."""
    if name == "open_run":
        from elps.runs import open_run

        return open_run
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def process_run(path: str | Path, **options: Any) -> ProcessedRun:
    """Process a run directory: ``elps.processing.pipeline.process_run`` (see its options),
    imported on first use so that the core does not import the processing stage."""
    from elps.processing.pipeline import process_run as _process_run

    return _process_run(path, **options)


__all__ = ["__version__", "open_run", "process_run"]
