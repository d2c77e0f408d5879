"""Real rendering checks: HTML in headless Chromium, PDF pages through pdftoppm. Tests skip
when the programs are absent (Debian packages ``chromium`` and ``poppler-utils``)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PDFTOPPM = shutil.which("pdftoppm")

_PROBE = (
    "<script>window.addEventListener('load', () => {"
    "const imgs = [...document.images];"
    "document.body.dataset.images = imgs.length;"
    "document.body.dataset.broken = imgs.filter(i => !(i.complete && i.naturalWidth > 0)).length;"
    "});</script>"
)


def chromium_images(html_path: Path, tmp_path: Path) -> tuple[int, int]:
    """(images, broken images) of the page once Chromium has loaded it (a copy of the page
    with a probe script appended; the report itself has no script)."""
    if CHROMIUM is None:
        pytest.skip("chromium not installed (Debian package chromium)")
    probe = tmp_path / f"probe_{html_path.name}"
    probe.write_text(html_path.read_text().replace("</body>", _PROBE + "</body>"))
    out = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--virtual-time-budget=10000",
            f"--user-data-dir={tmp_path / 'chromium-profile'}",
            "--dump-dom",
            probe.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    images = re.search(r'data-images="(\d+)"', out)
    broken = re.search(r'data-broken="(\d+)"', out)
    assert images and broken, "the page did not finish loading in Chromium"
    return int(images.group(1)), int(broken.group(1))


def pdf_pages_as_png(pdf_path: Path, out_dir: Path, dpi: int = 40) -> list[Path]:
    """Render every page of the PDF to PNG with pdftoppm; the PNG paths, in page order."""
    if PDFTOPPM is None:
        pytest.skip("pdftoppm not installed (Debian package poppler-utils)")
    out_dir.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        [PDFTOPPM, "-r", str(dpi), "-png", str(pdf_path), str(out_dir / "page")],
        check=True,
        capture_output=True,
        timeout=120,
    )
    return sorted(out_dir.glob("page-*.png"))
