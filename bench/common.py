"""What the benchmarks share: a free loopback port and the line that states the machine."""
from __future__ import annotations

import os
import platform
import socket
from importlib.metadata import version
from pathlib import Path

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def machine() -> str:
    """Host, CPU model, cores, OS, the versions that matter and the load average now: figures from a
    shared machine mean little without it."""
    model = "unknown cpu"
    try:
        model = next(x.split(":", 1)[1].strip() for x in Path("/proc/cpuinfo").read_text().splitlines() if x.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{platform.node()} | {model} | os.cpu_count() = {os.cpu_count()} | {platform.platform()} | python "
            f"{platform.python_version()} | numpy {np.__version__} | eclipse-zenoh {version('eclipse-zenoh')} | "
            f"load average {os.getloadavg()[0]:.2f}")
