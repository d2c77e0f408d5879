"""Saying which step a long computation is in.

Long work shows progress: loops over many items have a tqdm bar; a sequence of steps says
each step as it starts, one line on stderr (``RUN: synchronising clocks``), written through
``tqdm.write`` so that open bars are redrawn below it. Silent when disabled (``--quiet``).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

from tqdm import tqdm


@dataclass(frozen=True)
class Steps:
    """``steps("writing report")`` prints ``SUBJECT: writing report`` on stderr when
    ``enabled``."""

    subject: str
    enabled: bool = True

    def __call__(self, step: str) -> None:
        if self.enabled:
            tqdm.write(f"{self.subject}: {step}", file=sys.stderr)

    def label(self, step: str) -> str:
        """The text of a bar for ``step`` (``SUBJECT: step``)."""
        return f"{self.subject}: {step}"
