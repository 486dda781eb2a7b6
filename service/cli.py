"""The service's commands on the `warpshade` command line (added through the
`warpshade.commands` entry point, pyproject.toml; the renderer does not know them):

    warpshade serve --data DIR [--db postgresql://...] [--queue poll|procrastinate]
                    [--host 127.0.0.1] [--port 8470] [--workers N] [--lease-ttl S]
    warpshade worker --data DIR [--db postgresql://...] [--queue poll|procrastinate]
                     [--scene-root DIR ...]
    warpshade submit STAGE [--frames 1:48] [--res WxH] [--spp N] [--camera PATH] ...
                     [--priority P] [--paused] [--server URL] [--wait]
    warpshade jobs | status ID | cancel ID | pause ID | resume ID | retry ID | logs ID [FRAME]
    warpshade workers

Client commands talk to `--server` (default $WARPSHADE_SERVER, else http://127.0.0.1:8470)
with the bearer token in $WARPSHADE_TOKEN. Each prints one line and exits 1 on error.
`submit`'s render flags are the settings table's (warpshade/settings.py, the rows a job
carries), read and checked as `warpshade render` reads them.

This module imports none of the service's dependencies (the `service` extra): a command that
needs them says in one line what to install when they are missing.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import threading
import time
from pathlib import Path

from warpshade.cli import add_setting_flags, flag_names, settings_from_flags
from warpshade.errors import WarpshadeError
from warpshade.frames import FRAMESPEC_FORMS, parse_framespec

from .settings import DEFAULT_PORT, ServiceSettings, database_from_env, token_from_env

# How often `submit --wait` asks for the job's state.
WAIT_POLL = 0.5
FINISHED = ("succeeded", "failed", "canceled")
# What `pip install 'warpshade[service]'` brings (pyproject.toml), by import name.
SERVICE_MODULES = ("fastapi", "starlette", "pydantic", "uvicorn", "sqlalchemy", "psycopg",
                   "procrastinate", "httpx")


# `serve`'s limits on what one request may ask for (ServiceSettings fields), as flags.
LIMIT_FLAGS = (("--max-pixels", "max_pixels_per_frame"),
               ("--max-rays-per-frame", "max_rays_per_frame"),
               ("--max-rays-per-job", "max_rays_per_job"),
               ("--max-scene-prims", "max_scene_prims"),
               ("--max-scene-dependencies", "max_scene_dependencies"),
               ("--max-json-bytes", "max_json_bytes"),
               ("--body-timeout", "body_timeout"),
               ("--preview-max-side", "preview_max_side"))


def add_commands(commands) -> None:
    """Register serve, worker, submit, jobs, status, cancel, pause, resume, retry, logs,
    workers."""
    defaults = ServiceSettings.__dataclass_fields__

    def help_of(name):
        return defaults[name].metadata["description"]

    serve = commands.add_parser("serve", help="run the job service: HTTP API and local workers")
    serve.add_argument("--data", required=True, metavar="DIR", help=help_of("data_dir"))
    serve.add_argument("--host", default="127.0.0.1", help=help_of("host") + " (default "
                       "127.0.0.1; others need WARPSHADE_TOKEN)")
    serve.add_argument("--port", type=int, default=DEFAULT_PORT,
                       help=f"{help_of('port')} (default {DEFAULT_PORT})")
    serve.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                       help="local worker processes (default: one per core)")
    serve.add_argument("--scene-root", metavar="DIR", help=help_of("scene_root"))
    serve.add_argument("--max-upload-mb", type=float, default=256.0,
                       help="largest scene upload in MiB (default 256)")
    serve.add_argument("--max-frames", type=int, default=defaults["max_frames"].default,
                       help=help_of("max_frames"))
    serve.add_argument("--max-samples", type=int,
                       default=defaults["max_samples_per_frame"].default,
                       help=help_of("max_samples_per_frame"))
    for flag, name in LIMIT_FLAGS:
        serve.add_argument(flag, type=int, dest=name, metavar="N",
                           default=defaults[name].default,
                           help=f"{help_of(name)} (default {defaults[name].default})")
    serve.add_argument("--idempotency-ttl", type=float, metavar="S",
                       default=defaults["idempotency_ttl"].default,
                       help=f"{help_of('idempotency_ttl')} (default "
                            f"{defaults['idempotency_ttl'].default:g})")
    _worker_options(serve)
    serve.set_defaults(run=_serve)

    worker = commands.add_parser("worker", help="run one worker alone against --data")
    worker.add_argument("--data", required=True, metavar="DIR", help=help_of("data_dir"))
    worker.add_argument("--scene-root", metavar="DIR", action="append", default=[],
                        help="a folder this worker's stages may read from, besides DIR/scenes, "
                             "for jobs that carry no roots of their own (submitted before "
                             "roots were recorded with jobs); jobs that carry them use "
                             "theirs; may be given more than once")
    _worker_options(worker)
    worker.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)
    worker.set_defaults(run=_worker)

    submit = commands.add_parser("submit", help="submit a render job")
    submit.add_argument("stage", help="a local USD file (uploaded), an uploaded scene id, or "
                                      "a path under the server's --scene-root")
    submit.add_argument("--frames", default="1", metavar="FRAMESPEC",
                        help="whole frames (USD time codes) from 0, as `warpshade render "
                             f"--frames` reads them: {FRAMESPEC_FORMS} (default 1)")
    add_setting_flags(submit, job=True)
    submit.add_argument("--priority", type=int, default=0, help="higher runs first (default 0)")
    submit.add_argument("--paused", action="store_true",
                        help="submit on hold: nothing renders until `warpshade resume ID`")
    submit.add_argument("--name", help="output file name (default: the stage's stem)")
    submit.add_argument("--output", help="frame path template under DIR/outputs, with the "
                                         "frame as #### or $F4 (as for `warpshade render`) "
                                         "or {frame}, and {job}, {name} (default "
                                         "{job}/{name}.{frame:04d}.exr)")
    submit.add_argument("--wait", action="store_true",
                        help="wait for the job to finish (progress bar on a terminal)")
    submit.add_argument("-q", "--quiet", action="store_true", help="print only the job id")
    _server_option(submit)
    submit.set_defaults(run=_submit)

    jobs = commands.add_parser("jobs", help="list jobs, newest first")
    jobs.add_argument("--state", choices=["queued", "running", "paused", "succeeded", "failed",
                                          "canceled"])
    jobs.add_argument("--json", action="store_true", help="print the server's JSON")
    _server_option(jobs)
    jobs.set_defaults(run=_jobs)

    status = commands.add_parser("status", help="a job's state, frames and outputs")
    status.add_argument("id", type=int)
    status.add_argument("--json", action="store_true", help="print the server's JSON")
    _server_option(status)
    status.set_defaults(run=_status)

    for verb, text in (("cancel", "cancel a job (running frames stop within a heartbeat)"),
                       ("pause", "claim no more frames of a job"),
                       ("resume", "resume a paused job"),
                       ("retry", "queue a job's failed and canceled frames again")):
        action = commands.add_parser(verb, help=text)
        action.add_argument("id", type=int)
        _server_option(action)
        action.set_defaults(run=_action, verb=verb)

    logs = commands.add_parser("logs", help="the attempt logs of a job's frames")
    logs.add_argument("id", type=int)
    logs.add_argument("frame", type=int, nargs="?", help="one frame (default: every frame)")
    _server_option(logs)
    logs.set_defaults(run=_logs)

    workers = commands.add_parser("workers", help="live workers: state, host, pid, "
                                                  "capabilities, current frame, blocked jobs")
    workers.add_argument("--json", action="store_true", help="print the server's JSON")
    _server_option(workers)
    workers.set_defaults(run=_workers)


def _worker_options(parser) -> None:
    defaults = ServiceSettings.__dataclass_fields__
    parser.add_argument("--lease-ttl", type=float, default=defaults["lease_ttl"].default,
                        metavar="S", help=defaults["lease_ttl"].metadata["description"] +
                        f" (default {defaults['lease_ttl'].default:g})")
    parser.add_argument("--threads", type=int, default=1,
                        help=defaults["render_threads"].metadata["description"] + " (default 1)")
    parser.add_argument("--max-lost", type=int, default=defaults["max_lost"].default,
                        help=defaults["max_lost"].metadata["description"])
    parser.add_argument("--max-retries", type=int, default=defaults["max_retries"].default,
                        help=defaults["max_retries"].metadata["description"])
    parser.add_argument("--block-after", type=int, default=defaults["block_after"].default,
                        metavar="N", help=defaults["block_after"].metadata["description"] +
                        f" (default {defaults['block_after'].default})")
    parser.add_argument("--poll", type=float, default=defaults["poll_interval"].default,
                        metavar="S", help=defaults["poll_interval"].metadata["description"])
    parser.add_argument("--queue", choices=["poll", "procrastinate"],
                        default=defaults["queue"].default,
                        help=defaults["queue"].metadata["description"] + " (default poll)")
    parser.add_argument("--db", "--database-url", dest="database_url", metavar="URL",
                        default=database_from_env(),
                        help=defaults["database_url"].metadata["description"])


def _server_option(parser) -> None:
    parser.add_argument("--server", metavar="URL", help="service URL (default "
                        "$WARPSHADE_SERVER, else http://127.0.0.1:8470)")


def _service(module: str):
    """`service.<module>`, or a one-line error saying what to install when the service's
    dependencies are missing."""
    try:
        return importlib.import_module(f"{__package__}.{module}")
    except ModuleNotFoundError as error:
        if (error.name or "").partition(".")[0] not in SERVICE_MODULES:
            raise
        raise WarpshadeError(f"this command needs the job service's dependencies ({error.name} "
                             "is not installed): pip install 'warpshade[service]'") from None


def _settings(args, **extra) -> ServiceSettings:
    return ServiceSettings(data_dir=Path(args.data), lease_ttl=args.lease_ttl,
                           render_threads=args.threads, max_lost=args.max_lost,
                           max_retries=args.max_retries, block_after=args.block_after,
                           poll_interval=args.poll,
                           database_url=args.database_url, queue=args.queue,
                           token=token_from_env(), **extra)


# -- serve and worker -----------------------------------------------------------------------

def _serve(args) -> int:
    Service = _service("server").Service
    settings = _settings(args, host=args.host, port=args.port, workers=args.workers,
                         scene_root=Path(args.scene_root) if args.scene_root else None,
                         max_upload_bytes=int(args.max_upload_mb * (1 << 20)),
                         max_frames=args.max_frames, max_samples_per_frame=args.max_samples,
                         idempotency_ttl=args.idempotency_ttl,
                         **{name: getattr(args, name) for _, name in LIMIT_FLAGS})
    return Service(settings).run()


def _worker(args) -> int:
    server = _service("server")
    # A signal (or the parent's end) stops the worker whenever it comes: while it waits for
    # its database too.
    stopping = threading.Event()
    server.stop_on_signals(stopping.set)
    if args.parent_pid:
        server.exit_with_parent(args.parent_pid, stopping.set)
    roots = [Path(root) for root in args.scene_root]
    settings = _settings(args, scene_root=roots[0] if roots else None,
                         more_scene_roots=tuple(roots[1:]))
    worker = _service("worker").connect(settings, stopping, isolated=True)
    if worker is None:
        return 0  # stopped before the database could be reached
    if worker.settings.queue == "procrastinate":
        _service("queue").run_worker(worker)
    else:
        worker.run()
    return 0


# -- clients --------------------------------------------------------------------------------

def _client(args):
    return _service("client").Client(args.server, token_from_env())


def _submit(args) -> int:
    from warpshade.progress import ProgressBar

    # The job's settings and frames, checked here as `warpshade render` checks them; the
    # server checks them again, with its own limits.
    settings = settings_from_flags(args)
    with flag_names():
        parse_framespec(args.frames, whole=True)
    with _client(args) as client:
        scene = args.stage
        if os.path.isfile(args.stage):
            scene = client.upload(args.stage)
        job = client.submit(scene=scene, frames=args.frames, priority=args.priority,
                            name=args.name, output=args.output, paused=args.paused,
                            **settings.job_values())
        print(job["id"], flush=True)
        if not args.quiet:
            print(f"warpshade: job {job['id']} {job['state']}: {job['frames']['total']} frames "
                  f"of {job['name']}", file=sys.stderr)
        if not args.wait:
            return 0
        bar = ProgressBar(f"job {job['id']}") if sys.stderr.isatty() and not args.quiet else None
        try:
            while job["state"] not in FINISHED:
                if bar is not None:  # finished frames, plus the traced part of running ones
                    counts = job["frames"]
                    done = counts["succeeded"] + counts["failed"] + counts["canceled"]
                    if counts["running"]:
                        done += sum(f["progress"] or 0.0 for f in client.frames(job["id"])
                                    if f["state"] == "running")
                    bar(done, counts["total"])
                time.sleep(WAIT_POLL)
                job = client.job(job["id"])
        finally:
            if bar is not None:
                bar(1, 1)
                bar.close()
        return _report(job, args.quiet)


def _report(job: dict, quiet: bool) -> int:
    counts = job["frames"]
    if job["state"] == "succeeded":
        if not quiet:
            folder = os.path.dirname(job["outputs"][0]["path"]) if job["outputs"] else "-"
            print(f"warpshade: job {job['id']} succeeded: {counts['total']} frames in {folder}",
                  file=sys.stderr)
        return 0
    print(f"warpshade: error: job {job['id']} {job['state']}: {counts['succeeded']} of "
          f"{counts['total']} frames succeeded", file=sys.stderr)
    for error in job.get("errors") or []:
        print(f"warpshade: error: frame {error['frame']}: {error['error']}", file=sys.stderr)
    return 1


def _jobs(args) -> int:
    with _client(args) as client:
        jobs = client.jobs(args.state)
    if args.json:
        print(json.dumps(jobs, indent=2))
        return 0
    print(f"{'ID':>6}  {'STATE':<10} {'DONE':>11}  {'PRI':>4}  {'CREATED':<19}  NAME")
    for job in jobs:
        counts = job["frames"]
        created = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(job["created_at"]))
        print(f"{job['id']:>6}  {job['state']:<10} {counts['succeeded']:>5}/{counts['total']:<5}"
              f"  {job['priority']:>4}  {created}  {job['name']}")
    return 0


def _status(args) -> int:
    with _client(args) as client:
        job = client.job(args.id)
        frames = client.frames(args.id)
    if args.json:
        print(json.dumps({**job, "frame_list": frames}, indent=2))
        return 0
    counts = job["frames"]
    by_state = ", ".join(f"{counts[s]} {s}" for s in ("succeeded", "running", "queued",
                                                      "failed", "canceled") if counts[s])
    print(f"job {job['id']} {job['name']}: {job['state']} ({by_state}); scene {job['scene']}; "
          f"priority {job['priority']}")
    outputs = {o["frame"]: o["path"] for o in job["outputs"] or []}
    print(f"{'FRAME':>6}  {'STATE':<10} {'ATTEMPT':>7}  OUTPUT / ERROR")
    for f in frames:
        detail = outputs.get(f["frame"]) or f["error"] or (f["worker"] or "")
        print(f"{f['frame']:>6}  {f['state']:<10} {f['attempt']:>7}  {detail}")
    return 0


def _action(args) -> int:
    with _client(args) as client:
        job = client.action(args.id, args.verb)
    print(f"job {job['id']}: {job['state']}")
    return 0


def _workers(args) -> int:
    with _client(args) as client:
        workers = client.workers()
    if args.json:
        print(json.dumps(workers, indent=2))
        return 0
    print(f"{'ID':<32} {'STATE':<9} {'HOST':<20} {'PID':>7}  {'DEVICE':<6} "
          f"{'THREADS':>7} {'CORES':>5}  {'WARP':<8} {'FRAME':<12} BLOCKED")
    for w in workers:
        caps = w["capabilities"]
        frame = f"{w['job']}/{w['frame']}" if w["job"] is not None else "-"
        blocked = ",".join(str(j) for j in w["blocked_jobs"]) or "-"
        print(f"{w['id']:<32} {w['state']:<9} {w['host']:<20} {w['pid']:>7}  "
              f"{caps.get('device', '?'):<6} {caps.get('threads', '?'):>7} "
              f"{caps.get('cores', '?'):>5}  {caps.get('warp', '?'):<8} {frame:<12} {blocked}")
    return 0


def _logs(args) -> int:
    with _client(args) as client:
        frames = ([args.frame] if args.frame is not None
                  else [f["frame"] for f in client.frames(args.id)])
        for frame in frames:
            sys.stdout.write(client.log(args.id, frame))
    return 0
