"""Prometheus metrics of the job service (``GET /metrics``, text exposition format 0.0.4),
computed from the job store at each scrape, so every API process of a farm serves the same
numbers and nothing is lost when one restarts:

- ``warpshade_queue_depth``: frames queued in jobs that are neither paused nor canceled.
- ``warpshade_frames{state=...}``: frames by state (queued, running, succeeded, failed,
  canceled).
- ``warpshade_render_seconds``: histogram of the claim-to-publish time of published frames.
- ``warpshade_rays_per_second``: rays traced per second of trace time over the frames
  published in the last `RATE_WINDOW` seconds; ``warpshade_rays_total``: all rays traced.
- ``warpshade_workers{state=...}`` and ``warpshade_workers_alive``: workers that heartbeat
  within a lease (idle or rendering).
"""
from __future__ import annotations

BUCKETS = (0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0)
RATE_WINDOW = 300.0


def _number(value: float) -> str:
    if value == float("inf"):
        return "+Inf"
    return repr(float(value)) if isinstance(value, float) else str(value)


def render(store, lease_ttl: float) -> str:
    from .store import FRAME_STATES

    lines: list[str] = []

    def metric(name: str, kind: str, help_text: str, samples) -> None:
        lines.append(f"# HELP {name} {help_text}")
        lines.append(f"# TYPE {name} {kind}")
        for labels, value in samples:
            label = ",".join(f'{k}="{v}"' for k, v in labels.items())
            lines.append(f"{name}{'{' + label + '}' if label else ''} {_number(value)}")

    stats = store.metrics(BUCKETS, RATE_WINDOW)
    metric("warpshade_queue_depth", "gauge",
           "Frames queued in jobs neither paused nor canceled.", [({}, stats["queue_depth"])])
    metric("warpshade_frames", "gauge", "Frames by state.",
           [({"state": s}, stats["frames"].get(s, 0)) for s in FRAME_STATES])
    hist = stats["render_seconds"]
    lines.append("# HELP warpshade_render_seconds Claim-to-publish seconds of published "
                 "frames.")
    lines.append("# TYPE warpshade_render_seconds histogram")
    for le, count in zip((*BUCKETS, float("inf")), hist["buckets"]):
        lines.append(f'warpshade_render_seconds_bucket{{le="{_number(float(le))}"}} {count}')
    lines.append(f"warpshade_render_seconds_sum {_number(float(hist['sum']))}")
    lines.append(f"warpshade_render_seconds_count {hist['count']}")
    metric("warpshade_rays_per_second", "gauge",
           f"Rays traced per second of trace time, frames published in the last "
           f"{RATE_WINDOW:g} s.", [({}, float(stats["rays_per_second"]))])
    metric("warpshade_rays_total", "counter", "Rays traced by published frames.",
           [({}, stats["rays_total"])])
    workers = store.list_workers(lease_ttl)
    by_state = {s: 0 for s in ("idle", "rendering", "lost")}
    for w in workers:
        by_state[w["state"]] = by_state.get(w["state"], 0) + 1
    metric("warpshade_workers", "gauge", "Workers by state (lost: silent for over a lease).",
           [({"state": s}, n) for s, n in by_state.items()])
    metric("warpshade_workers_alive", "gauge", "Workers heartbeating within a lease.",
           [({}, by_state["idle"] + by_state["rendering"])])
    return "\n".join(lines) + "\n"
