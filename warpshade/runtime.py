"""Warp start-up: once per process, quiet, CPU. (warpshade's kernels compile without adjoints,
set on each of them and their modules, not in Warp's global config, which belongs to the
caller.)"""
from __future__ import annotations

import os
import tempfile
import threading

import warp as wp

DEVICE = "cpu"
_lock = threading.Lock()
_ready = False
# Printed by Warp's native library on machines without a CUDA driver; noise for a CPU renderer.
_NATIVE_NOISE = "Could not find or load the NVIDIA CUDA driver"


def init() -> None:
    """Initialise Warp once. Warp's own start-up banner is silenced; anything else its native
    library prints on stderr while starting is passed through."""
    global _ready
    with _lock:
        if _ready:
            return
        wp.config.log_level = wp.LOG_WARNING
        with tempfile.TemporaryFile(mode="w+b") as captured:
            saved = os.dup(2)
            os.dup2(captured.fileno(), 2)
            try:
                wp.init()
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            captured.seek(0)
            for line in captured.read().decode(errors="replace").splitlines(keepends=True):
                if _NATIVE_NOISE not in line:
                    os.write(2, line.encode())
        _ready = True
