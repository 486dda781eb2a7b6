"""The `warpshade` command line: thin over the library; errors are one line and a non-zero exit."""
from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
import traceback

from . import __version__
from .errors import SettingsError, WarpshadeError
from .settings import DEFAULT_LIGHT_SAMPLES, LIGHT_UNITS, RenderSettings, parse_resolution

EXIT_USER_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERNAL = 70
EXIT_BROKEN_PIPE = 141    # 128 + SIGPIPE: what a shell tool killed by a closed pipe returns


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like usdrecord
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="warpshade", description="Render USD stages to OpenEXR with Warp.")
    parser.add_argument("--version", action="version", version=f"warpshade {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    render = commands.add_parser("render", help="render one frame of a stage to EXR")
    render.add_argument("stage", help="USD file (.usd, .usda, .usdc, .usdz)")
    render.add_argument("-o", "--output", help="output .exr path (required unless "
                                                "--list-cameras)")
    render.add_argument("--camera", help="camera prim path or name (default: the render "
                                         "settings' camera, else the stage's camera, else "
                                         "framing)")
    render.add_argument("--list-cameras", action="store_true",
                        help="print the stage's cameras, one path a line, and exit")
    render.add_argument("--purposes",
                        help="UsdGeom purposes to render, comma-separated: default, render, "
                             "proxy, guide (default: the render settings' includedPurposes, "
                             "else default,render)")
    render.add_argument("--variant", action="append", default=[], metavar="PRIM:SET=VALUE",
                        help="select a variant before rendering (repeatable)")
    render.add_argument("--session-layer", metavar="FILE",
                        help="a layer composed over the stage (strongest), e.g. overrides")
    render.add_argument("--res", type=_resolution, metavar="WxH",
                        help="resolution (default: the stage's render settings, else 640x480)")
    render.add_argument("--spp", type=int, default=1, help="samples per pixel (default 1)")
    render.add_argument("--frame", type=float, metavar="TIME", help="USD time code to render")
    render.add_argument("--frames", metavar="FRAMESPEC",
                        help="frames to render into an output path with a frame token "
                             "(out.####.exr or out.$F4.exr): 101:105, 101:109x2, 1,5,10 "
                             "(default with a token: the stage's start:end time codes)")
    render.add_argument("--shadows", action="store_true", help="every light casts shadows")
    render.add_argument("--no-default-light", action="store_true",
                        help="leave a stage without lights unlit (default: a headlight)")
    render.add_argument("--threads", type=int, help="worker threads (default: all cores)")
    render.add_argument("--seed", type=int, default=0, help="sampling seed for --spp > 1")
    render.add_argument("--sampler", choices=("stratified", "random"), default="stratified",
                        help="sample placement for --spp > 1 (default stratified)")
    render.add_argument("--light-units", choices=LIGHT_UNITS,
                        help="classic: the contract's Is, no falloff; physical: the irradiance "
                             "UsdLux lights deliver, with soft shadows (default: the render "
                             "settings' warpshade:lightUnits, else classic)")
    render.add_argument("--light-samples", type=int, metavar="N",
                        help="physical units: stratified samples (and shadow rays) per area "
                             "light and shaded point (default: the render settings' "
                             f"warpshade:lightSamples, else {DEFAULT_LIGHT_SAMPLES})")
    render.add_argument("--preview", metavar="OUT.png", help="also write a tone-mapped PNG")
    render.add_argument("--header-times", action="store_true",
                        help="write the frame's render seconds (read, BVH, trace, total) in "
                             "the EXR header; without it the same command writes the same bytes")
    render.add_argument("--aov", action="append", default=[], metavar="NAME[:half]",
                        help="add an AOV to the EXR: depth, normal, albedo, position, primId, "
                             "instanceId; ':half' writes it as half floats; comma lists work")
    render.add_argument("--max-rays", type=int, default=RenderSettings.max_rays,
                        help="refuse frames tracing more rays, W*H*spp*(1+shadow rays), "
                             "one shadow ray per shadowed light (per light sample in physical "
                             "units) (default %(default).3g)")
    render.add_argument("-q", "--quiet", action="store_true",
                        help="no progress bar and no summary")
    warm = commands.add_parser("warmup", help="compile every render kernel into Warp's cache")
    warm.add_argument("-q", "--quiet", action="store_true")
    warm.set_defaults(run=_warmup)
    render.set_defaults(run=_render)
    _add_service_commands(commands)
    return parser


def _add_service_commands(commands) -> None:
    """The render-job service's commands (serve, worker, submit, jobs, ...) live in the
    `service` package; each registers its parser and sets `run`."""
    try:
        from service.cli import add_commands
    except ImportError:  # the service package is not installed
        return
    add_commands(commands)


def _warmup(args) -> int:
    import time

    from .progress import ProgressBar
    from .render import warmup

    bar = ProgressBar("compiling") if (sys.stderr.isatty() and not args.quiet) else None
    start = time.perf_counter()
    count = warmup(progress=bar)
    if bar is not None:
        bar.close()
    if not args.quiet:
        print(f"warpshade: {count} kernels ready in {time.perf_counter() - start:.1f}s",
              file=sys.stderr)
    return 0


def _aovs(values: list[str]) -> dict:
    names, half = [], []
    for item in (v.strip() for text in values for v in text.split(",") if v.strip()):
        name, _, kind = item.partition(":")
        if kind not in ("", "half", "float"):
            raise SettingsError(f"--aov: {item!r}: the type after ':' is half or float")
        names.append(name)
        if kind == "half":
            half.append(name)
    return {"aovs": tuple(dict.fromkeys(names)), "half_aovs": tuple(half)}


def _variant(text: str) -> tuple[str, str, str]:
    prim, sep, rest = text.partition(":")
    set_name, eq, value = rest.partition("=")
    if not (sep and eq and prim.startswith("/") and set_name and value):
        raise SettingsError(f"--variant: {text!r} is not PRIM:SET=VALUE, e.g. "
                            "/Asset:modelingVariant=Tall")
    return prim, set_name, value


def _resolution(text: str):
    try:
        return parse_resolution(text)
    except WarpshadeError as error:
        raise argparse.ArgumentTypeError(str(error).removeprefix("--res: ")) from None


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


def _render(args) -> int:
    with _interrupts_held():  # USD's modules (and Warp) load here
        from . import usd
        from .api import StageRenderer
    from .frames import frame_path, has_frame_token, parse_framespec
    from .progress import ProgressBar
    from .usd.diagnostics import Diagnostics, log

    settings = RenderSettings(resolution=args.res, camera=args.camera, time=args.frame,
                              spp=args.spp, shadows=args.shadows, threads=args.threads,
                              seed=args.seed, sampler=args.sampler, max_rays=args.max_rays,
                              purposes=(tuple(p.strip() for p in args.purposes.split(","))
                                        if args.purposes else None),
                              default_light=not args.no_default_light,
                              light_units=args.light_units, light_samples=args.light_samples,
                              **_aovs(args.aov))
    variants = [_variant(text) for text in args.variant]
    if args.frames is not None and args.frame is not None:
        raise SettingsError("--frame and --frames: give one or the other")
    stage = usd.open_stage(args.stage, args.session_layer, variants)
    if args.list_cameras:
        print("\n".join(usd.list_cameras(stage)))
        return 0

    # What to write: -o with the flags' AOVs, else the stage's RenderProducts.
    if args.output:
        jobs = [(args.output, settings)]
    else:
        diag = Diagnostics()
        products = usd.read_products(usd.find_render_settings(stage), settings.time or 0, diag)
        for line in diag.lines():
            log.warning(line)
        if not products:
            raise SettingsError("-o/--output: an output .exr path is required (the stage's "
                                "render settings name no RenderProduct)")
        jobs = [(p.path, settings.replace(camera=args.camera or p.camera,
                                          resolution=args.res or p.resolution,
                                          pixel_aspect=p.pixel_aspect,
                                          conform_policy=p.conform_policy,
                                          aovs=tuple(dict.fromkeys(settings.aovs + p.aovs)),
                                          half_aovs=settings.half_aovs + p.half_aovs))
                for p in products]
    tokens = any(has_frame_token(output) for output, _ in jobs)
    if args.frames is not None and not tokens:
        raise SettingsError(f"--frames: the output {jobs[0][0]!r} needs a frame token "
                            "(#### or $F4) to write several frames")
    if args.preview and tokens and not has_frame_token(args.preview):
        raise SettingsError(f"--preview: {args.preview!r} needs a frame token like the output")
    if args.frames is not None:
        times = parse_framespec(args.frames)
    elif tokens and args.frame is None:
        start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
        times = parse_framespec(f"{start:g}:{max(start, end):g}")
    else:
        times = [args.frame]

    renderers = [StageRenderer(stage, job_settings) for _, job_settings in jobs]
    for k, t in enumerate(times):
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
                print(f"warpshade: wrote {output} ({width}x{height}, {args.spp} spp, camera "
                      f"{result.scene.camera.path}; read {sec['read']:.2f}s, "
                      f"{renderer.last_update} BVH {sec['build']:.2f}s, trace "
                      f"{sec['trace']:.2f}s, write {sec['write']:.2f}s)", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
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
