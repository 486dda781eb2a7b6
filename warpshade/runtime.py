"""Warp start-up: once per process, quiet, CPU; kernels load on a thread of their own (the
Warp thread).

Loading the kernels every render needs (`fixed_modules`) from Warp's kernel cache, or
compiling them there on a first run, depends on nothing in the stage. `start()` starts Warp's
native libraries, then begins those loads on the Warp thread and returns, so that the command
line reads the stage meanwhile; `init()` waits for them. Every kernel loads (`load`) on the
same thread: Warp builds its precompiled header once per thread, and the main thread, which
only waits, takes Ctrl-C at once even while a kernel compiles.

Two things stay on the thread that calls `start`: Warp's own start-up, whose native output is
filtered through a redirection of the process's stderr (another thread's message would be
caught in it), and the import of modules with native libraries (two threads loading native
libraries at once can deadlock in the dynamic loader, as USD's modules loading while NumPy's
did).

warpshade's kernels compile without adjoints, set on each of them and their modules, not in
Warp's global config, which belongs to the caller. Importing this module does not import Warp.

Compile tiers (docs/performance.md, "Compile tiers"): "full" is Warp's CPU default (-O2 for
the host CPU, LLVM's inlining thresholds raised); "quick" keeps -O2 for the host CPU with
LLVM's own thresholds: a tile kernel compiles in about 40% of the time and traces 15-25%
slower, to the same bits. The fixed modules compile quick (they run once per frame, and
share Warp's precompiled header, built once per thread and set of options, with a quick tile
kernel); a frame's tile kernel takes the tier its work calls for (render.compile_tier)."""
from __future__ import annotations

import concurrent.futures
import os
import tempfile
import threading

DEVICE = "cpu"
# Warp module options per compile tier.
TIERS = {"full": {}, "quick": {"cpu_compiler_flags": "-march=native"}}
_lock = threading.Lock()
_thread: concurrent.futures.ThreadPoolExecutor | None = None
_started: concurrent.futures.Future | None = None
# Printed by Warp's native library on machines without a CUDA driver; noise for a CPU renderer.
_NATIVE_NOISE = "Could not find or load the NVIDIA CUDA driver"


def start() -> None:
    """Start Warp, once per process, and begin loading the kernels every render needs on the
    Warp thread; returns without waiting for them."""
    global _started
    with _lock:
        if _started is None:
            _init_warp()
            _started = _warp_thread().submit(_load_fixed)


def init() -> None:
    """Wait until Warp has started and the kernels every render needs are loaded (starting
    them if `start` was not called). Raises what that raised."""
    start()
    if threading.current_thread() is not _owner:
        _started.result()


def load(module) -> None:
    """Load a Warp module for the CPU (compile it into Warp's kernel cache, or read it from
    there) on the Warp thread, and wait for it. Raises what Warp raises."""
    init()
    if threading.current_thread() is _owner:
        _load(module)
    else:
        _warp_thread().submit(_load, module).result()


def fixed_modules() -> list:
    """The Warp modules whose kernels every render launches, whatever its features: the
    triangles' set-up (read) and the wide BVH's collapse (build), in the quick tier."""
    import warp as wp

    from . import triangles, wide_bvh

    modules = [wp.get_module(triangles.__name__), wp.get_module(wide_bvh.__name__)]
    for module in modules:
        if any(module.options.get(key) != value for key, value in TIERS["quick"].items()):
            wp.set_module_options(TIERS["quick"], module=module)
    return modules


_owner: threading.Thread | None = None  # the Warp thread, once it runs


def _forget_thread() -> None:
    """In a forked child: the Warp thread stayed in the parent (Warp, if it had started, did
    not), so a new one starts on first use."""
    global _thread, _owner, _started
    _thread = _owner = None
    if _started is not None and not _started.done():
        _started = None


os.register_at_fork(after_in_child=_forget_thread)


def _warp_thread() -> concurrent.futures.ThreadPoolExecutor:
    global _thread
    if _thread is None:
        _thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="warp",
                                                        initializer=_own)
    return _thread


def _own() -> None:
    global _owner
    _owner = threading.current_thread()


def _load(module) -> None:
    import warp as wp

    wp.load_module(module, device=DEVICE)


def _init_warp() -> None:
    """Warp's start-up: its banner silenced, anything else its native library prints on stderr
    while starting passed through."""
    import warp as wp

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


def _load_fixed() -> None:
    for module in fixed_modules():
        _load(module)
