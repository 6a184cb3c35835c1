"""Where the network runs, and how much memory it may take there."""
from __future__ import annotations

import torch

from .utils import CiderError


def pick_device(name: str = "auto") -> torch.device:
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise CiderError("--device cuda: no CUDA device is available (use --device cpu or auto)")
    if name == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise CiderError("--device mps: no MPS device is available (use --device cpu or auto)")
    if name not in ("cpu", "cuda", "mps"):
        raise CiderError(f"unknown device {name!r} (use auto, cpu, cuda or mps)")
    return torch.device(name)


def parse_memory(text) -> int | None:
    """Bytes of a memory size such as ``8G``, ``8GiB``, ``500M``, ``1.5g`` or plain bytes (None: None)."""
    if text is None:
        return None
    if isinstance(text, (int, float)):
        return int(text)
    t = str(text).strip().lower().replace("ib", "").replace("b", "")
    mult = {"k": 2 ** 10, "m": 2 ** 20, "g": 2 ** 30, "t": 2 ** 40}
    try:
        if t and t[-1] in mult:
            return int(float(t[:-1]) * mult[t[-1]])
        return int(float(t))
    except ValueError:
        raise CiderError(f"--max-memory: cannot read {text!r} (e.g. 8G, 500M)") from None


def available_memory() -> int:
    """Bytes the machine has free now (MemAvailable of /proc/meminfo; 8 GiB if unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 8 * 2 ** 30
