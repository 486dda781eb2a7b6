"""Warp start-up: once per process, quiet, CPU; kernels load on a thread of their own (the
Warp thread).

Loading the kernels every render needs (`fixed_modules`) from Warp's kernel cache, or
compiling them there on a first run, depends on nothing in the stage. `start()` starts Warp's
native libraries, then begins those loads on the Warp thread and returns, so that the command
line reads the stage meanwhile; `init()` waits for them. Every kernel loads (`load`) on the
same thread, so that the main thread, which only waits, takes Ctrl-C at once even while a
kernel compiles.

Two things stay on the thread that calls `start`: Warp's own start-up, whose native output is
filtered through a redirection of the process's stderr (another thread's message would be
caught in it), and the import of modules with native libraries (two threads loading native
libraries at once can deadlock in the dynamic loader, as USD's modules loading while NumPy's
did).

Warp's precompiled header (its headers parsed once, ≈2.3 s of the first compile of a process on
the 2-core machine) lives in a temporary folder per thread, built again by every process that
compiles anything. The threads warpshade compiles on (the Warp thread, `warmup`'s) keep theirs
in Warp's kernel cache instead (`share_precompiled_header`), so that only the first process
that compiles builds it.

warpshade's kernels compile without adjoints, set on each of them and their modules, not in
Warp's global config, which belongs to the caller. Importing this module does not import Warp.

Compile tiers (docs/performance.md, "Compile tiers"): "full" is Warp's CPU default (-O2 for
the host CPU, LLVM's inlining thresholds raised); "quick" keeps -O2 for the host CPU with
LLVM's own thresholds: a tile kernel compiles in about 40% of the time and traces 15-25%
slower, to the same bits. The fixed modules compile quick (they run once per frame, and
share Warp's precompiled header, one per set of options, with a quick tile kernel); a frame's
tile kernel takes the tier its work calls for (render.compile_tier).

Every tier's flags also define WP_NO_BFLOAT16 (`tier_options`). Warp leaves its headers'
bfloat16 overloads out of a module whose source never names bfloat16, as none of warpshade's
does, but builds its precompiled header with them: with the macro on the command line the
header is built without them too, in 2.3-2.6 s against 4.2-4.5 s on the 2-core machine (the
first compile on a machine, or of a process whose header is not kept); the kernels compile in
the same time, to the same images."""
from __future__ import annotations

import concurrent.futures
import hashlib
import os
import tempfile
import threading

DEVICE = "cpu"
# Each compile tier's CPU compiler flags; None: Warp's own (warp.config.cpu_compiler_flags).
TIERS = {"full": None, "quick": "-march=native"}
# Warp's headers without their bfloat16 overloads (defined empty, as Warp's module source does).
NO_BFLOAT16 = "-DWP_NO_BFLOAT16="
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


def tier_options(tier: str) -> dict:
    """The Warp module options of compile tier `tier` (a key of TIERS): its flags, "full"'s
    those of Warp's config (None there is -march=native with LLVM's own thresholds), then
    NO_BFLOAT16."""
    import warp as wp

    flags = TIERS[tier]
    if flags is None:
        flags = wp.config.cpu_compiler_flags
    if flags is None:
        flags = "-march=native"
    return {"cpu_compiler_flags": f"{flags} {NO_BFLOAT16}".strip()}


def fixed_modules() -> list:
    """The Warp modules whose kernels every render launches, whatever its features: the
    triangles' set-up (read) and the wide BVH's collapse (build), in the quick tier."""
    import warp as wp

    from . import triangles, wide_bvh

    modules = [wp.get_module(triangles.__name__), wp.get_module(wide_bvh.__name__)]
    options = tier_options("quick")
    for module in modules:
        if any(module.options.get(key) != value for key, value in options.items()):
            wp.set_module_options(options, module=module)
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
    share_precompiled_header()


class _KeptFolder:
    """A folder Warp takes for a thread's temporary one (Warp reads only its `name`); unlike a
    temporary one, nothing removes it."""

    def __init__(self, name: str):
        self.name = name


def precompiled_header_folder() -> str:
    """The folder of the precompiled headers warpshade's compiling threads share: in Warp's
    kernel cache (one per Warp version), one per installed copy of Warp's headers (their folder
    and builtin.h's size and time), since Clang refuses a header precompiled from other files.
    Warp names each header in it by its compile options (block size, optimisation level,
    flags). Named like Warp's own entries (wp_…), so that `wp.clear_kernel_cache()` clears it
    too."""
    import warp as wp

    native = os.path.join(os.path.dirname(os.path.abspath(wp.__file__)), "native")
    header = os.stat(os.path.join(native, "builtin.h"))
    key = f"{native}\0{header.st_size}\0{header.st_mtime_ns}".encode()
    return os.path.join(wp.config.kernel_cache_dir,
                        f"wp_warpshade_pch_{hashlib.sha1(key).hexdigest()[:16]}")


def share_precompiled_header() -> bool:
    """Let this thread's compiles use (and, the first time, build) the precompiled header of
    `precompiled_header_folder` instead of one of their own. Warp must have started. Returns
    False, leaving Warp's own per-thread folder, where the folder cannot be made or written,
    or where this Warp keeps its folders otherwise than 1.19 does."""
    import warp as wp

    context = getattr(getattr(wp, "_src", None), "context", None)
    warp_runtime = getattr(context, "runtime", None)
    folders = getattr(warp_runtime, "_pch_dirs", None)
    lock = getattr(warp_runtime, "_pch_dirs_lock", None)
    if not isinstance(folders, dict) or lock is None:
        return False
    folder = precompiled_header_folder()
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return False
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    with lock:
        folders[threading.get_ident()] = _KeptFolder(folder)
    return True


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
