"""The web dashboard at /: its files served without the token (they hold no data), and the page
driven in a real headless browser (Debian's chromium, through Playwright) against a real
`warpshade serve` that requires a token: enter the token, submit a job with the form, watch it
succeed, see its preview (the same pixels as the API's PNG) and a frame's log, see a failed
job's error and retry it, pause and cancel a long job with its buttons. The browser only ever
talks to the public API, as any client does.

Where chromium or playwright is missing the browser test is skipped, except in CI
(``CI=true``), where it fails (scripts/chromium.sh installs chromium). It runs on SQLite: the
dashboard sees only the API, which every other service test runs on PostgreSQL too.
"""
from __future__ import annotations

import io

import httpx
import numpy as np
import pytest
from PIL import Image

from service import testing
from service.settings import ServiceSettings
from test_service_api import SCENES, LiveServer
from test_service_process import Serve, wait_until

TOKEN = "dashboard-s3cret"
BROKEN = b'#usda 1.0\ndef Mesh "M" {\n  point3f[] points = [(0, 0\n'
# Page expectations wait this long (ms): the page polls every second, frames take < 1 s.
EXPECT_MS = 60_000
VIEWPORT = {"width": 1400, "height": 900}


# -- the files ------------------------------------------------------------------------------

def test_the_dashboard_is_served_at_the_root_without_the_token(tmp_path):
    server = LiveServer(ServiceSettings(data_dir=tmp_path / "d", scene_root=SCENES, token=TOKEN))
    try:
        page = httpx.get(f"{server.url}/")
        assert page.status_code == 200
        assert page.headers["content-type"].startswith("text/html")
        assert page.headers["content-security-policy"].startswith("default-src 'self';")
        assert '<script src="dashboard/dashboard.js" defer></script>' in page.text
        assert '<link rel="stylesheet" href="dashboard/dashboard.css">' in page.text
        script = httpx.get(f"{server.url}/dashboard/dashboard.js")
        assert script.status_code == 200
        assert "javascript" in script.headers["content-type"]
        assert 'fetch(path, { method, headers, body, cache: "no-store" })' in script.text
        style = httpx.get(f"{server.url}/dashboard/dashboard.css")
        assert (style.status_code, style.headers["content-type"].split(";")[0]) == (200, "text/css")
        assert httpx.get(f"{server.url}/dashboard/missing.js").status_code == 404
        assert httpx.get(f"{server.url}/dashboard/../api.py").status_code == 404
        # The data behind it still needs the token.
        assert httpx.get(f"{server.url}/v1/jobs").status_code == 401
        assert "/" not in server.http.get("/openapi.json").json()["paths"]
    finally:
        server.close()


# -- the page in a browser ------------------------------------------------------------------

def unavailable(reason: str):
    if testing.in_ci():
        pytest.fail(f"{reason} (CI=true: the dashboard's browser test must run; "
                    "bash scripts/chromium.sh installs chromium)", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import Error, sync_playwright
    except ImportError as error:
        unavailable(f"playwright is not installed ({error}): pip install -e '.[test]'")
    with sync_playwright() as playwright:
        try:
            chromium = testing.launch_chromium(playwright)
        except Error as error:
            chromium, reason = None, str(error).strip().splitlines()[0]
        if chromium is None:
            unavailable(f"{testing.CHROMIUM} does not start: {reason}")
        yield chromium
        chromium.close()


def test_submit_watch_preview_and_cancel_in_a_browser(tmp_path, browser):
    from playwright.sync_api import expect

    expect.set_options(timeout=EXPECT_MS)
    server = Serve(tmp_path / "data", workers=2, env={"WARPSHADE_TOKEN": TOKEN})
    page = browser.new_page(viewport=VIEWPORT)
    page_errors = []
    page.on("pageerror", lambda error: page_errors.append(str(error)))
    try:
        # Without the token the page says so and asks for it; with it, the page goes live.
        page.goto(f"{server.url}/")
        expect(page.locator("#status")).to_have_text(
            "Authorization: a bearer token is required (Authorization: Bearer "
            "$WARPSHADE_TOKEN): enter the server's token")
        expect(page.locator("#token-form")).to_have_class("needed")
        page.fill("#token", TOKEN)
        page.click("#token-form button")
        expect(page.locator("#status")).to_contain_text("live · updated")
        assert page.evaluate("localStorage.getItem('warpshade.token')") == TOKEN
        expect(page.locator("#workers")).to_have_text("2 workers: 2 idle")

        # Submit with the form, watch the job succeed.
        form = page.locator("#submit-form")
        form.locator("[name=scene]").fill("cornell_box.usda")
        form.locator("[name=frames]").fill("1-3")
        form.locator("[name=width]").fill("32")
        form.locator("[name=height]").fill("24")
        form.locator("button[type=submit]").click()
        expect(page.locator("#submit-message")).to_have_text("job 1 submitted: 3 frames")
        row = page.locator('#jobs tr[data-job="1"]')
        expect(row.locator(".badge")).to_have_text("succeeded")
        expect(row.locator(".bar-text")).to_have_text("3/3 frames")
        job = server.client.job(1)
        assert job["state"] == "succeeded" and job["render"]["resolution"] == [32, 24]
        expect(page.locator("#detail-title")).to_have_text("Job 1 · cornell_box")
        expect(page.locator("#frame-grid .cell.succeeded")).to_have_count(3)

        # The preview is the last published frame, pixel for pixel the API's PNG.
        last = max(server.client.frames(1), key=lambda f: f["finished_at"])["frame"]
        expect(page.locator("#preview")).to_have_attribute("data-frame", str(last))
        page.wait_for_function("document.getElementById('preview').naturalWidth > 0")
        shown = page.evaluate("""() => {
            const image = document.getElementById('preview');
            const canvas = document.createElement('canvas');
            canvas.width = image.naturalWidth;
            canvas.height = image.naturalHeight;
            const context = canvas.getContext('2d');
            context.drawImage(image, 0, 0);
            return {width: canvas.width, height: canvas.height,
                    rgba: Array.from(context.getImageData(0, 0, canvas.width, canvas.height).data)};
        }""")
        assert (shown["width"], shown["height"]) == (32, 24)
        png = server.client.request("GET", f"/v1/jobs/1/frames/{last}/preview.png").content
        expected = np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))
        np.testing.assert_array_equal(
            np.array(shown["rgba"], dtype=np.uint8).reshape(24, 32, 4), expected)
        expect(page.locator("#preview-caption")).to_contain_text(f"frame {last} · 32×24")

        # A frame's log, by clicking its cell.
        page.click('#frame-grid .cell[data-frame="2"]')
        expect(page.locator("#log-title")).to_have_text("Log · frame 2")
        expect(page.locator("#log")).to_contain_text(
            "== job 1 frame 2 attempt 1: succeeded (worker ")
        expect(page.locator("#log")).to_contain_text("rendered 32x24 at 1 spp")

        # A job submitted on hold waits for its resume button.
        form.locator("[name=frames]").fill("4")
        form.locator("[name=paused]").check()
        form.locator("button[type=submit]").click()
        expect(page.locator("#submit-message")).to_have_text("job 2 submitted on hold: 1 frames")
        form.locator("[name=paused]").uncheck()
        row = page.locator('#jobs tr[data-job="2"]')
        expect(row.locator(".badge")).to_have_text("paused")
        assert server.client.job(2)["paused"] is True
        assert server.client.frames(2)[0]["attempt"] == 0
        row.locator('button[data-action="resume"]').click()
        expect(row.locator(".badge")).to_have_text("succeeded")

        # A failed job's error, and its retry button (the scene fails again, at once).
        broken = tmp_path / "broken.usda"
        broken.write_bytes(BROKEN)
        failed = server.client.submit(scene=server.client.upload(str(broken)), frames="1")["id"]
        row = page.locator(f'#jobs tr[data-job="{failed}"]')
        expect(row.locator(".badge")).to_have_text("failed")
        row.locator(".title").click()
        expect(page.locator("#errors li")).to_have_count(1)
        expect(page.locator("#errors li")).to_contain_text("frame 1: ")
        expect(page.locator("#errors li")).to_contain_text("cannot be opened as USD")
        expect(page.locator("#preview-caption")).to_have_text("No frame rendered yet.")
        assert row.locator('button[data-action="cancel"]').is_disabled()
        row.locator('button[data-action="retry"]').click()
        wait_until(lambda: len(server.frame(failed, 1)["attempts"]) == 2, 60, "the retry")
        expect(row.locator(".badge")).to_have_text("failed")
        expect(page.locator("#log")).to_contain_text(f"job {failed} frame 1 attempt 2: failed")

        # Pause, then cancel, a long job with its buttons.
        long = server.client.submit(scene="cornell_box.usda", frames="1-400",
                                    resolution=[8, 8])["id"]
        row = page.locator(f'#jobs tr[data-job="{long}"]')
        expect(row.locator(".badge")).to_have_text("running")
        row.locator('button[data-action="pause"]').click()
        expect(row.locator(".badge")).to_have_text("paused")
        assert server.client.job(long)["paused"] is True
        expect(row.locator('button[data-action="resume"]')).to_be_enabled()
        row.locator('button[data-action="cancel"]').click()
        expect(row.locator(".badge")).to_have_text("canceled")
        counts = wait_until(lambda: (c := server.client.job(long)["frames"])["running"] == 0
                            and c, 30, "the job's running frames to stop")
        print(f"\npaused and canceled at {counts['succeeded']} of 400 frames published")
        assert server.client.job(long)["state"] == "canceled"
        assert counts["canceled"] > 0 and counts["succeeded"] + counts["canceled"] == 400
        expect(row.locator(".bar-text")).to_have_text(
            f"{counts['succeeded']}/400 frames · {counts['canceled']} canceled")
        for action, enabled in (("cancel", False), ("pause", False), ("resume", False),
                                ("retry", True)):
            assert row.locator(f'button[data-action="{action}"]').is_enabled() == enabled
        row.locator(".title").click()
        expect(page.locator("#detail-title")).to_have_text(f"Job {long} · cornell_box")
        expect(page.locator("#frame-grid .cell")).to_have_count(400)
        expect(page.locator("#frame-grid .cell.canceled")).to_have_count(counts["canceled"])
        expect(page.locator("#frame-grid .cell.succeeded")).to_have_count(counts["succeeded"])
        assert page_errors == []
    finally:
        page.close()
        server.stop()


def test_without_a_token_the_dashboard_acts_and_other_pages_cannot(tmp_path, browser):
    """The same-origin rules of a serve without a token (service/same_origin.py): the
    dashboard's requests (JSON, its own Origin) are answered; a page of another origin that
    posts a form or a text/plain upload to the API changes nothing."""
    import http.server
    import threading

    from playwright.sync_api import expect

    expect.set_options(timeout=EXPECT_MS)
    server = Serve(tmp_path / "data", workers=0)
    job = server.client.submit(scene="cornell_box.usda", frames="1-2", resolution=[8, 8],
                               paused=True)["id"]
    attack = (f'<form method="POST" action="{server.url}/v1/jobs/{job}/cancel" '
              'enctype="text/plain"><input name="x" value="1"></form><script>'
              f'fetch("{server.url}/v1/scenes?filename=a.usda", {{method: "POST", '
              'mode: "no-cors", headers: {"Content-Type": "text/plain"}, '
              'body: "#usda 1.0\\n"}).finally(() => document.forms[0].submit());</script>')

    class Page(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(attack.encode())

        def log_message(self, *args):
            pass

    other = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Page)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    page = browser.new_page(viewport=VIEWPORT)
    try:
        page.goto(f"http://127.0.0.1:{other.server_address[1]}/")
        page.wait_for_url(f"{server.url}/v1/jobs/{job}/cancel")  # the form went, refused
        assert "is not this service" in page.content()
        assert server.client.job(job)["state"] == "paused"
        assert list((server.data / "scenes").iterdir()) == []

        page.goto(f"{server.url}/")
        expect(page.locator("#status")).to_contain_text("live · updated")
        row = page.locator(f'#jobs tr[data-job="{job}"]')
        row.locator('button[data-action="resume"]').click()
        expect(row.locator(".badge")).to_have_text("queued")
        row.locator('button[data-action="cancel"]').click()
        expect(row.locator(".badge")).to_have_text("canceled")
        form = page.locator("#submit-form")
        form.locator("[name=scene]").fill("cornell_box.usda")
        form.locator("[name=frames]").fill("1")
        form.locator("[name=paused]").check()
        form.locator("button[type=submit]").click()
        expect(page.locator("#submit-message")).to_have_text(
            f"job {job + 1} submitted on hold: 1 frames")
        assert server.client.job(job)["state"] == "canceled"
    finally:
        page.close()
        other.shutdown()
        server.stop()
