"""What the numbers were measured on: CPU, cores, compiler, IPOPT and BLAS."""

from __future__ import annotations

import os
import platform
import re
import subprocess
from pathlib import Path


def _first_line(cmd: list[str]) -> str:
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=10).stdout.strip()
        return out.splitlines()[0] if out else "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


def describe() -> dict[str, str | int]:
    cpu = "unknown"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        m = re.search(r"^model name\s*:\s*(.+)$", cpuinfo.read_text(), re.M)
        cpu = m.group(1).strip() if m else cpu
    blas = "unknown"
    try:
        alt = subprocess.run(["update-alternatives", "--query", f"libblas.so.3-{platform.machine()}-linux-gnu"],
                             capture_output=True, text=True, timeout=10).stdout
        m = re.search(r"^Value:\s*(.+)$", alt, re.M)
        blas = m.group(1).strip() if m else blas
    except (OSError, subprocess.TimeoutExpired):
        pass
    ipopt = _first_line(["dpkg-query", "-W", "-f=${Version}", "coinor-libipopt1v5"])
    return {"cpu": cpu, "cores": os.cpu_count() or 1, "machine": platform.machine(), "os": platform.platform(),
            "python": platform.python_version(), "compiler": _first_line(["cc", "--version"]),
            "ipopt": f"coinor-libipopt1v5 {ipopt}", "blas": blas}
