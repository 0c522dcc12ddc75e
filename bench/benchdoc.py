"""Helpers shared by the benchmark scripts: the machine line and docs/benchmarks.md.

    from benchdoc import emit, load, machine   # from a script in bench/
"""

from __future__ import annotations

import platform
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

DOC = Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md"


def machine(*packages: str) -> str:
    """``2-core "<lscpu model name>" (nproc = 2), Python x.y.z, <package> <version>, ...``."""
    cpu = "?"
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        found = re.search(r"Model name:\s*(.+)", lscpu)
        cpu = found.group(1).strip() if found else "?"
        nproc = subprocess.run(["nproc"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        nproc = "?"
    versions = "".join(f", {name} {metadata.version(name)}" for name in packages)
    return f'{nproc}-core "{cpu}" (`nproc` = {nproc}), Python {platform.python_version()}{versions}'


def load() -> str:
    """The 1-minute load average, as text ("?" where unknown)."""
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


def write_section(section: str, text: str, doc: Path = DOC) -> None:
    """Replace (or append) the ``section`` heading's block of ``doc``, keeping the others.

    The file is read right before it is written, so other sections edited meanwhile stay.
    """
    old = doc.read_text() if doc.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"^{re.escape(section)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(old):
        new = pattern.sub(lambda _: text.rstrip("\n") + "\n\n", old, count=1)
    else:
        new = old.rstrip("\n") + "\n\n" + text
    doc.write_text(new.rstrip("\n") + "\n")


def emit(section: str, text: str, write: bool, doc: Path = DOC) -> None:
    """Print a section's text on stdout and, with ``write``, put it into ``doc``."""
    print(text)
    if write:
        write_section(section, text, doc)
        print(f"updated {doc}", file=sys.stderr)
