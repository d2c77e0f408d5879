"""The live console: a web page that shows a running acquisition (camera with its tracked
walls, pressures against their references, syringes, valve, diameter and contractions,
stage, warnings) and sends the operator's actions (mark, hold/resume, next stage, abort), or
reviews a finished run with a time slider (docs/monitor.md).

The server runs in its own process and reads the run's live feed (:mod:`elps.live`), so the
control loop never waits for a page. Starlette, uvicorn and websockets come with the
``monitor`` extra: :func:`missing_dependencies` says whether they are installed, without
importing them.
"""

from __future__ import annotations

import importlib.util

REQUIRED_MODULES = ("starlette", "uvicorn", "websockets")
"""What the server needs beyond the package's own dependencies (the ``monitor`` extra)."""

INSTALL_HINT = 'pip install "elps[monitor]" (from a checkout: pip install ".[monitor]")'


def missing_dependencies() -> str | None:
    """None when the server can run; else one line naming the missing modules and the extra
    that installs them."""
    missing = [m for m in REQUIRED_MODULES if importlib.util.find_spec(m) is None]
    if not missing:
        return None
    return f"the live console needs {', '.join(missing)}: install them with {INSTALL_HINT}"
