"""ELPS: ex-vivo lymphatic perfusion system software.

Stages: ``elps.acquisition`` (rig, controller, protocols, run directory writer),
``elps.processing``, ``elps.metrics`` and ``elps.reports``; this core holds what they share.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("elps")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

from elps.runs import open_run  # noqa: E402

__all__ = ["__version__", "open_run"]
