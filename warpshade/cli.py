"""The `warpshade` command line: thin over the library; errors are one line and a non-zero exit."""
from __future__ import annotations

import argparse
import contextlib
import gc
import logging
import os
import signal
import sys
import threading
import time
import traceback

from . import __version__
from .errors import SettingsError, WarpshadeError
from .frames import FRAMESPEC_FORMS
from .settings import SETTINGS, RenderSettings, Setting, parse_resolution

EXIT_USER_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERNAL = 70
EXIT_BROKEN_PIPE = 141    # 128 + SIGPIPE: what a shell tool killed by a closed pipe returns
# Other packages add commands (the job service: serve, worker, submit, jobs, ...) through this
# entry point group: each entry is a function that takes the `add_subparsers()` object.
COMMANDS_GROUP = "warpshade.commands"
RENDERER_COMMANDS = ("render", "warmup")
# The flag of each field a flag sets: the settings table's, and the frame list's.
FLAGS = {**{row.name: row.flag for row in SETTINGS.values() if row.flag},
         "half_aovs": SETTINGS["aovs"].flag, "frames": "--frames"}


def _process_stat() -> tuple[float, int] | None:
    """This process's start (seconds since boot) and the clock ticks its waited-for children
    ran, from /proc/self/stat; None where /proc does not say."""
    try:
        with open("/proc/self/stat", "rb") as stat:
            fields = stat.read().rsplit(b")", 1)[1].split()  # fields from 3 (state) on
        return (int(fields[19]) / os.sysconf("SC_CLK_TCK"),  # field 22, starttime
                int(fields[13]) + int(fields[14]))           # fields 16, 17: cutime, cstime
    except (OSError, ValueError, IndexError):
        return None


# When this module was imported (the boot clock), and what /proc said then.
_IMPORTED = (time.clock_gettime(time.CLOCK_BOOTTIME), _process_stat())


class UsageError(WarpshadeError):
    """A flag's value cannot be honoured; the message starts with the flag."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like usdrecord
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _parser(plugins: bool = True) -> argparse.ArgumentParser:
    """The command line; with `plugins`, the commands other packages register too."""
    parser = _Parser(prog="warpshade", description="Render USD stages to OpenEXR with Warp.")
    parser.add_argument("--version", action="version", version=f"warpshade {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    render = commands.add_parser("render", help="render one frame of a stage to EXR")
    render.add_argument("stage", help="USD file (.usd, .usda, .usdc, .usdz)")
    render.add_argument("-o", "--output", help="output .exr path (required unless "
                                                "--list-cameras)")
    render.add_argument("--list-cameras", action="store_true",
                        help="print the stage's cameras, one path a line, and exit")
    render.add_argument("--variant", action="append", default=[], metavar="PRIM:SET=VALUE",
                        help="select a variant before rendering (repeatable)")
    render.add_argument("--session-layer", metavar="FILE",
                        help="a layer composed over the stage (strongest), e.g. overrides")
    render.add_argument("--frames", metavar="FRAMESPEC",
                        help="frames to render into an output path with a frame token "
                             f"(out.####.exr or out.$F4.exr): {FRAMESPEC_FORMS} (default "
                             "with a token: the stage's start:end time codes)")
    add_setting_flags(render)
    render.add_argument("--preview", metavar="OUT.png", help="also write a tone-mapped PNG")
    render.add_argument("--header-times", action="store_true",
                        help="write the frame's render seconds (read, BVH, trace, total) in "
                             "the EXR header; without it the same command writes the same bytes")
    render.add_argument("-q", "--quiet", action="store_true",
                        help="no progress bar and no summary")
    warm = commands.add_parser("warmup", help="compile every render kernel into Warp's cache")
    warm.add_argument("-q", "--quiet", action="store_true")
    warm.add_argument("--tier", choices=("quick", "full"),
                      help="compile one compile tier only (default: both; frames of little "
                           "work use quick, docs/performance.md \"Compile tiers\")")
    warm.set_defaults(run=_warmup)
    render.set_defaults(run=_render)
    if plugins:
        _add_registered_commands(commands)
    return parser


def _plugins_needed(argv: list[str]) -> bool:
    """Whether `argv` may name a command another package registers: not for `render` and
    `warmup`, whose start-up then skips reading every installed package's entry points."""
    command = next((arg for arg in argv if not arg.startswith("-")), None)
    return command not in RENDERER_COMMANDS


def _add_registered_commands(commands) -> None:
    """The commands other installed packages register (COMMANDS_GROUP). The renderer knows
    none of them: without the job service, `warpshade` is the renderer's commands alone."""
    from importlib.metadata import entry_points

    for entry in entry_points(group=COMMANDS_GROUP):
        try:
            add_commands = entry.load()
        except ImportError as error:  # a broken plugin costs its commands, not the renderer's
            print(f"warpshade: warning: the commands of {entry.value} are unavailable: {error}",
                  file=sys.stderr)
            continue
        add_commands(commands)


# -- the settings table on the command line ------------------------------------------------

def add_setting_flags(parser, *, job: bool = False) -> None:
    """Add a flag for each row of the settings table that has one (with `job`, only the
    settings a render job carries). `settings_from_flags` reads them back."""
    rows = [row for row in SETTINGS.values() if row.flag is not None and (row.job or not job)]
    for row in rows:
        parser.add_argument(row.flag, dest=row.name, **_argument(row))
    parser.set_defaults(setting_flags=tuple(row.name for row in rows))


def _argument(row: Setting) -> dict:
    """argparse's spelling of one setting: how its text is read, its default and its help."""
    if row.kind == "bool":  # a flag turns on what is off by default, or off what is on
        on = bool(row.default)
        return {"action": "store_false" if on else "store_true",
                "help": f"do not {row.help}" if on else row.help}
    if row.kind == "names":  # comma lists, repeatable; --aov NAME:half also sets half_aovs
        half = "; NAME:half writes it as half floats" if row.name == "aovs" else ""
        return {"action": "append", "metavar": row.metavar,
                "help": f"{row.help}{half}; comma-separated, repeatable"}
    shown = "" if row.default is None else (
        f" (default {row.default:g})" if row.kind == "int" else f" (default {row.default})")
    if row.kind == "choice":
        return {"choices": row.choices, "default": row.default, "help": row.help + shown}
    read = {"int": int, "float": float, "text": str, "resolution": _resolution}[row.kind]
    return {"type": read, "default": row.default, "metavar": row.metavar,
            "help": row.help + shown}


def settings_from_flags(args, **others) -> RenderSettings:
    """The RenderSettings of the flags `add_setting_flags` added, with `others` on top.
    Raises UsageError naming the flag of a value the settings refuse."""
    values = {name: getattr(args, name) for name in args.setting_flags}
    for name in [n for n in values if SETTINGS[n].kind == "names"]:
        items = [v.strip() for text in values.pop(name) or () for v in text.split(",")]
        if name == "aovs":
            values.update(_aovs([v for v in items if v]))
        elif items:
            values[name] = tuple(items)
    with flag_names():
        return RenderSettings(**values, **others)


@contextlib.contextmanager
def flag_names():
    """A SettingsError naming a field a flag sets, raised again as a UsageError naming the
    flag: the library names fields, the command line its flags."""
    try:
        yield
    except SettingsError as error:
        if error.field not in FLAGS:
            raise
        raise UsageError(f"{FLAGS[error.field]}: {error.reason}") from None


def _aovs(items: list[str]) -> dict:
    names, half = [], []
    for item in items:
        name, _, kind = item.partition(":")
        if kind not in ("", "half", "float"):
            raise UsageError(f"--aov: {item!r}: the type after ':' is half or float")
        names.append(name)
        if kind == "half":
            half.append(name)
    return {"aovs": tuple(dict.fromkeys(names)), "half_aovs": tuple(half)}


def _variant(text: str) -> tuple[str, str, str]:
    prim, sep, rest = text.partition(":")
    set_name, eq, value = rest.partition("=")
    if not (sep and eq and prim.startswith("/") and set_name and value):
        raise UsageError(f"--variant: {text!r} is not PRIM:SET=VALUE, e.g. "
                         "/Asset:modelingVariant=Tall")
    return prim, set_name, value


def _resolution(text: str):
    try:
        return parse_resolution(text)
    except SettingsError as error:
        raise argparse.ArgumentTypeError(error.reason) from None


def _warmup(args) -> int:
    from .progress import ProgressBar
    from .render import warmup

    bar = ProgressBar("compiling") if (sys.stderr.isatty() and not args.quiet) else None
    start = time.perf_counter()
    _compile_bytecode()
    count = warmup(progress=bar, **({"tiers": (args.tier,)} if args.tier else {}))
    if bar is not None:
        bar.close()
    if not args.quiet:
        print(f"warpshade: {count} kernels ready in {time.perf_counter() - start:.1f}s",
              file=sys.stderr)
    return 0


def _compile_bytecode() -> None:
    """Write warpshade's own modules' bytecode where it is missing or stale, so that no render
    compiles them from source: Python writes it on import, but not where it was told not to
    ($PYTHONDONTWRITEBYTECODE, set on some build machines: about 0.05 s a process). A package
    folder that cannot be written is left as it is."""
    import compileall

    compileall.compile_dir(os.path.dirname(os.path.abspath(__file__)), quiet=2)


@contextlib.contextmanager
def _interrupts_held():
    """Hold Ctrl-C while USD's Python modules load, and deliver it after. Tf's script module
    loader reports an exception raised while it loads a library's wrappers (a
    KeyboardInterrupt too) as a warning and carries on, half loaded: the interrupt would be
    lost and the render would run to the end."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if held:
        raise KeyboardInterrupt


class _Collector:
    """Python's cyclic garbage collector while a render command runs: off, and what the imports
    made (pxr's, NumPy's and Warp's modules, some 130 k objects, none of them garbage) frozen out
    of its view. Left on, it scanned those objects again and again in the start-up, the read
    and the kernel's code generation (257 passes in a render of bench/'s stage, 0.16 s of the
    main thread, collecting nothing). Reference counting frees a frame's memory as before;
    cycles are collected between frames (`between_frames`: milliseconds, the imports being
    frozen). On leaving, the collector is as the caller had it (an in-process caller of
    `main`)."""

    def __enter__(self) -> _Collector:
        self._enabled = gc.isenabled()
        self._frozen = gc.get_freeze_count() > 0  # the caller's own: left as they are
        gc.disable()
        return self

    def imported(self) -> None:
        """The render's modules are imported: freeze what the imports made."""
        if not self._frozen:
            gc.freeze()

    def between_frames(self) -> None:
        gc.collect()

    def __exit__(self, *exc) -> None:
        if not self._frozen:
            gc.unfreeze()
        if self._enabled:
            gc.enable()


def _render(args) -> int:
    with _Collector() as collector:
        return _render_frames(args, collector)


def _render_frames(args, collector: _Collector) -> int:
    from . import runtime

    with _interrupts_held():  # the USD modules that open a stage load here
        from .api import StageRenderer
        from .usd import open_stage
    from .frames import frame_path, has_frame_token, parse_framespec
    from .progress import ProgressBar

    settings = settings_from_flags(args)
    variants = [_variant(text) for text in args.variant]
    if args.frames is not None and args.time is not None:
        raise UsageError("--frame and --frames: give one or the other")
    opened = time.perf_counter()
    stage = open_stage(args.stage, args.session_layer, variants)
    opened = time.perf_counter() - opened
    with _interrupts_held():  # the rest of USD's modules, warpshade's reader and Warp
        from .usd import find_render_settings, list_cameras, load_scene, read_products  # noqa: F401
        from .usd.diagnostics import Diagnostics, log
    collector.imported()
    if args.list_cameras:
        print("\n".join(list_cameras(stage)))
        return 0
    runtime.start()  # the first kernels load on the Warp thread while this one reads the stage
    # Start-up: from process start to the frame's first phase (its read), less the stage's
    # open (a phase of its own): Python, every import (pxr, NumPy, Warp, warpshade's modules)
    # and Warp's start.
    startup = _since_process_start()
    if startup is not None:
        startup = max(0.0, startup - opened)

    # What to write: -o with the flags' AOVs, else the stage's RenderProducts.
    if args.output:
        jobs = [(args.output, settings)]
    else:
        diag = Diagnostics()
        products = read_products(find_render_settings(stage), settings.time or 0, diag)
        for line in diag.lines():
            log.warning(line)
        if not products:
            raise UsageError("-o/--output: an output .exr path is required (the stage's "
                                "render settings name no RenderProduct)")
        jobs = [(p.path, settings.replace(camera=args.camera or p.camera,
                                          resolution=args.resolution or p.resolution,
                                          pixel_aspect=p.pixel_aspect,
                                          conform_policy=p.conform_policy,
                                          aovs=tuple(dict.fromkeys(settings.aovs + p.aovs)),
                                          half_aovs=settings.half_aovs + p.half_aovs))
                for p in products]
    tokens = any(has_frame_token(output) for output, _ in jobs)
    if args.frames is not None and not tokens:
        raise UsageError(f"--frames: the output {jobs[0][0]!r} needs a frame token "
                            "(#### or $F4) to write several frames")
    if args.preview and tokens and not has_frame_token(args.preview):
        raise UsageError(f"--preview: {args.preview!r} needs a frame token like the output")
    if args.frames is not None:
        with flag_names():
            times = parse_framespec(args.frames)
    elif tokens and args.time is None:
        start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
        times = parse_framespec(f"{start:g}:{max(start, end):g}")
    else:
        times = [args.time]

    renderers = [StageRenderer(stage, job_settings) for _, job_settings in jobs]
    for k, t in enumerate(times):
        if k:
            collector.between_frames()
        for j, ((template, _), renderer) in enumerate(zip(jobs, renderers)):
            output = frame_path(template, t) if tokens and t is not None else template
            preview = None  # the preview shows the first product
            if args.preview and j == 0:
                preview = (frame_path(args.preview, t) if tokens and t is not None
                           else args.preview)
            label = f"frame {t:g} ({k + 1}/{len(times)})" if len(times) > 1 else "rendering"
            bar = ProgressBar(label) if (sys.stderr.isatty() and not args.quiet) else None
            try:
                result = renderer.render(t, exr_path=output, preview_path=preview, progress=bar,
                                         header_times=args.header_times)
            finally:
                if bar is not None:
                    bar.close()
            if not args.quiet:
                width, height = result.scene.resolution
                sec = result.seconds
                begun = "" if k or j else (
                    f"start-up {startup:.2f}s, open {opened:.2f}s, " if startup is not None
                    else f"open {opened:.2f}s, ")
                print(f"warpshade: wrote {output} ({width}x{height}, {args.spp} spp, camera "
                      f"{result.scene.camera.path}; {begun}read {sec['read']:.2f}s, "
                      f"{renderer.last_update} BVH {sec['build']:.2f}s, trace "
                      f"{sec['trace']:.2f}s, write {sec['write']:.2f}s)", file=sys.stderr)
    return 0


def _since_process_start() -> float | None:
    """Seconds since this process started (the kernel's start time against the boot clock),
    or None where /proc does not say. A process that had run other programs before this one
    (a shell's `bash -c 'pip install … && warpshade render …'` ends by exec'ing its last
    command, which keeps the shell's start time) counts from this module's import instead:
    Python's own start before it (about 0.1 s) is then left out."""
    imported_at, stat = _IMPORTED
    if stat is None:
        return None
    started, children_ticks = stat
    if children_ticks:
        started = imported_at
    return max(0.0, time.clock_gettime(time.CLOCK_BOOTTIME) - started)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = _parser(plugins=_plugins_needed(argv)).parse_args(argv)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("warpshade: warning: %(message)s"))
    log = logging.getLogger("warpshade")
    log.addHandler(handler)
    log.setLevel(logging.WARNING)
    log.propagate = False
    try:
        return args.run(args)
    except WarpshadeError as error:
        print(f"warpshade: error: {error}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("warpshade: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout's reader went away (`| head`): stop quietly, as cat does
        _detach_stdout()
        return EXIT_BROKEN_PIPE
    except Exception as error:  # a bug: one line, the traceback only on request
        if os.environ.get("WARPSHADE_DEBUG"):
            traceback.print_exc()
        print(f"warpshade: internal error: {type(error).__name__}: {error} "
              "(set WARPSHADE_DEBUG=1 for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL
    finally:
        log.removeHandler(handler)


def _detach_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's final flush of what is still
    buffered for a reader that went away does not fail again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


def run() -> None:
    """The `warpshade` command: `main()`, then exit at once. By then every file a command
    wrote is closed and in place (EXRs are written to a temporary name, fsynced, renamed);
    what is left is freeing the scene, its BVHs and Warp's runtime, about 0.2 s for a
    1.3 M-triangle stage, which the operating system does at once when the process ends."""
    try:
        code = main()
    except KeyboardInterrupt:  # before main()'s own handler is in place (argument parsing)
        print("warpshade: interrupted", file=sys.stderr)
        code = 130
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a reader that went away (`| head`), or a closed stream
            pass
    os._exit(code)


if __name__ == "__main__":
    run()
