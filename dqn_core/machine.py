"""What the trainer asks of the machine: the device, the CPU's bf16 units, the usable cores,
and glibc's handling of freed memory. Probing lives here so the trainer holds only the loop."""

from __future__ import annotations

import ctypes
import logging
import os
import sys
from pathlib import Path
from typing import Literal

import torch

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameters, from glibc's malloc.h


def pick_device(choice: str) -> torch.device:
    if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()):
        return torch.device("cuda")
    return torch.device("cpu")


def cpu_info(field: str) -> str:
    """A field of the first CPU in Linux's /proc/cpuinfo ("" elsewhere or if unreadable)."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="ascii", errors="replace")
    except OSError:
        return ""
    for line in text.splitlines():
        if line.startswith(field):
            return line.split(":", 1)[1].strip()
    return ""


def cpu_flags() -> set[str]:
    """The CPU feature flags Linux reports (empty elsewhere)."""
    return set(cpu_info("flags").split())


def device_name(device: torch.device) -> str:
    """``cuda:NVIDIA H100 80GB HBM3 (sm_90)`` or ``cpu:<model>``: what a checkpoint records."""
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        return f"cuda:{torch.cuda.get_device_name(device)} (sm_{major}{minor})"
    return f"cpu:{cpu_info('model name') or 'unknown'}"


def bf16_native(device: torch.device) -> bool:
    """Whether bf16 runs on units built for it: bf16 tensor cores on CUDA, AMX or AVX512-BF16
    on the CPU. Without them oneDNN has no bf16 convolution and torch takes a reference kernel
    instead: 311 ms per update against 49 ms in fp32 on an AVX2 EPYC (measured here)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported(including_emulation=False)  # a T4's or V100's is emulated
    return bool(cpu_flags() & {"amx_bf16", "avx512_bf16"})


def precision_for(requested: Literal["fp32", "bf16"], device: torch.device) -> Literal["fp32", "bf16"]:
    """``agent.precision``, or fp32 with a warning where bf16 would be slower than fp32."""
    if requested == "bf16" and not bf16_native(device):
        where = (
            torch.cuda.get_device_name(device)
            if device.type == "cuda"
            else "this CPU (no AMX or AVX512-BF16)"
        )
        log.warning(
            "agent.precision=bf16, but %s has no bf16 units: the update runs in fp32, faster here", where
        )
        return "fp32"
    return requested


def usable_threads(wanted: int, explicit: bool) -> int:
    """``wanted`` threads capped by the cores this process may use: more threads than cores
    spin against each other in every reduction (many times slower). ``explicit``: the user
    asked for that many (``agent.torch_threads``), so a cap is worth a warning."""
    usable = len(os.sched_getaffinity(0))
    if explicit and wanted > usable:
        log.warning(
            "agent.torch_threads=%d, but this process may use %d cores: using %d", wanted, usable, usable
        )
    return max(1, min(wanted, usable))


def keep_freed_memory() -> None:
    """Ask glibc to keep freed memory for reuse instead of handing it back to the OS: each
    update allocates ~10 MB of activations and gradients, and without this every update pays
    ~2,500 page faults (~20% of an update here, make bench). Allocations above 32 MB (the
    replay) are still mapped and released on their own. A no-op where libc is not glibc."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20)  # glibc's largest
        libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30)
    except (OSError, AttributeError):
        log.debug("mallopt unavailable; page faults per update stay")
