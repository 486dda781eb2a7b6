"""Regenerate docs/images/dashboard.png: a real `warpshade serve` (2 workers, a temporary data
folder, the demo scenes as its scene root) with jobs in every state (succeeded, failed,
canceled, paused, running), its dashboard opened in headless chromium with the running job
selected, captured while some of that job's frames are done and some are rendering.

    .venv/bin/python scripts/dashboard_screenshot.py [-o docs/images/dashboard.png]

Needs /usr/bin/chromium (bash scripts/chromium.sh). Renders about 50 small frames (about 30 s on 2 cores).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from service import testing  # noqa: E402
from service.client import Client  # noqa: E402

SCENES = ROOT / "scenes" / "usd"
VIEWPORT = {"width": 1440, "height": 800}
TIMEOUT = 120.0
BROKEN = b'#usda 1.0\ndef Mesh "Broken" {\n  point3f[] points = [(0, 0\n'


def wait_until(predicate, what: str, timeout: float = TIMEOUT):
    deadline = time.monotonic() + timeout
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise SystemExit(f"dashboard_screenshot: timed out waiting for {what}")
        time.sleep(0.05)
    return value


def start_serve(data: Path) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "warpshade.cli", "serve", "--data", str(data), "--port", "0",
         "--workers", "2", "--lease-ttl", "2", "--scene-root", str(SCENES)],
        stdin=subprocess.DEVNULL, start_new_session=True,
        env={k: v for k, v in os.environ.items() if k not in ("WARPSHADE_DB", "WARPSHADE_TOKEN")})

    def started():
        if proc.poll() is not None:
            raise SystemExit(f"dashboard_screenshot: serve exited with {proc.returncode}")
        info = data / "serve.json"
        return info.exists() and info.read_text() and json.loads(info.read_text())["url"]
    return proc, wait_until(started, "warpshade serve")


def stage_jobs(client: Client, tmp: Path) -> int:
    """Jobs in every state; returns the id of the one left running."""
    wait_until(lambda: sum(w["state"] == "idle" for w in client.workers()) == 2, "2 workers")
    done = client.submit(scene="cornell_box.usda", frames="1-4", resolution=[160, 120], spp=2)
    broken = tmp / "broken_asset.usda"
    broken.write_bytes(BROKEN)
    failed = client.submit(scene=client.upload(str(broken)), frames="1-3")
    canceled = client.submit(scene="showcase.usda", frames="1-24", resolution=[160, 90])
    wait_until(lambda: client.job(canceled["id"])["frames"]["succeeded"] >= 7,
               "some frames of the job to cancel")
    client.action(canceled["id"], "cancel")
    for job in (done, failed):
        wait_until(lambda: client.job(job["id"])["state"] in ("succeeded", "failed"),
                   f"job {job['id']}")
    # The running job goes first (priority 5), the paused one waits behind it.
    running = client.submit(scene="shadows.usda", frames="1-24", resolution=[480, 270],
                            spp=32, shadows=True, priority=5, name="shadows_turntable")
    waiting = client.submit(scene="cornell_box.usda", frames="1-12", resolution=[320, 240])
    client.action(waiting["id"], "pause")
    return running["id"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", default=str(ROOT / "docs" / "images" / "dashboard.png"))
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="warpshade-dashboard-") as tmp:
        proc, url = start_serve(Path(tmp) / "data")
        try:
            with Client(url) as client, sync_playwright() as playwright:
                running = stage_jobs(client, Path(tmp))
                browser = testing.launch_chromium(playwright)
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(f"{url}/#job={running}")
                # Captured once the page shows a third of the frames done and two rendering
                # part way (about 1 s a frame; progress comes with each 0.67 s heartbeat),
                # with the preview of a finished one.
                page.wait_for_function(
                    """() => document.querySelectorAll('.cell.succeeded').length >= 8
                          && document.querySelectorAll('.cell.running').length == 2
                          && [...document.querySelectorAll('.cell.running')].every(
                               c => parseFloat(c.style.getPropertyValue('--progress')) > 0)
                          && document.getElementById('preview').naturalWidth > 0
                          && document.getElementById('preview').dataset.frame
                             === document.getElementById('log').dataset.frame""",
                    timeout=TIMEOUT * 1000, polling=50)
                page.screenshot(path=args.output, full_page=True)
                browser.close()
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=60)
    print(f"dashboard_screenshot: wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
