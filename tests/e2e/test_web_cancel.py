"""The Cancel button of a session's jobs, in real headless Chromium: a running job is
cancelled from the page and the page shows it ended (a synth.job_gates job, held until
then)."""

from __future__ import annotations

import pytest

from device.uploader import upload_pending
from server.catalog import Catalog
from server.config import ServerSettings
from server.jobs import enqueue
from synth.live import live_server, make_session

TIMEOUT_MS = 120_000

pytestmark = pytest.mark.browser


def test_cancel_button_stops_a_running_job(browser, tmp_path):
    env = {"VITAMIN_JOB_WORKERS": "1"}
    srv = live_server(tmp_path, env=env, module="synth.job_gates")
    try:
        pi = tmp_path / "pi"
        sid = make_session(pi, segments=1, frames=10, seed=52).name
        assert upload_pending(pi, srv.url, srv.device_token).errors == []
        catalog = Catalog(ServerSettings(data=srv.data_root).resolved_database_url())
        with catalog.session() as s:
            job_id = enqueue(s, "hold", sid).id
        catalog.dispose()
        srv.wait_for((srv.data_root / "gates" / f"{job_id}.started").exists, what="the job")

        context = browser.new_context()
        context.add_cookies([{"name": "vitamin_token", "value": srv.user_token, "url": srv.url}])
        page = context.new_page()
        page.set_default_timeout(TIMEOUT_MS)
        page.goto(f"{srv.url}/sessions/{sid}")
        row = page.locator(f'#jobs tr[data-job="{job_id}"]')
        assert row.locator("td.state").inner_text() == "running"
        row.locator("form.cancel-job button").click()
        page.wait_for_url(f"{srv.url}/sessions/{sid}")
        page.wait_for_function(  # the page refreshes its jobs every 2 s
            f"document.querySelector('#jobs tr[data-job=\"{job_id}\"] td.state')"
            ".textContent === 'cancelled'",
            timeout=TIMEOUT_MS,
        )
        assert row.locator("form.cancel-job").count() == 0  # no button for an ended job
        context.close()
    finally:
        srv.proc.stop()
