"""The Dagster UI in headless Chromium: the asset graph, the sessions partition, a materialization
launched from the UI, and the session report (``-m browser`` selects it, ``-m 'not browser'`` skips it).

Needs Debian's chromium (``make test`` installs it when run as root) and the pinned playwright,
which drives that browser (it never downloads one). Screenshots go to ``test-artifacts/browser``.
"""

from __future__ import annotations

import shutil
import time

import pytest

from tests.conftest import copy_root
from tests.operating.conftest import kneenav_dagster, wait_for

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# Flags from ../shared/reference/environment.md: no sandbox as root, no GPU, no background traffic
# (this machine's network is closed; Chromium's background connections would be refused).
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", "--disable-quic"]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (make test installs Debian's chromium as root)"),
]

SESSION = "s03"


def _dismiss_welcome(page):
    # The first visit may open a "Join the Dagster community" dialog over the page.
    skip = page.get_by_role("button", name="Skip")
    try:
        skip.wait_for(state="visible", timeout=4000)
        skip.click()
    except Exception:       # playwright's TimeoutError: no dialog this time
        pass


def test_ui_shows_assets_and_sessions_and_runs_ingest_from_the_browser(ci_cohort_materialized, tmp_path,
                                                                       artifacts_dir):
    playwright = pytest.importorskip("playwright.sync_api")
    from dagster import DagsterEventType, DagsterRunStatus, RunsFilter

    from kneenav_pipeline.definitions import ALL_ASSETS

    root = copy_root(ci_cohort_materialized, tmp_path / "data")
    shots = artifacts_dir / "browser"
    shots.mkdir(parents=True, exist_ok=True)
    asset_names = [k.to_user_string() for a in ALL_ASSETS for k in a.keys]
    with kneenav_dagster(root, "ui", shots / "kneenav_ui.log") as (base, instance), \
            playwright.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        page.set_default_timeout(60_000)

        # 1. the asset catalog and the asset graph of the ingest group
        page.goto(base + "/assets")
        _dismiss_welcome(page)
        page.get_by_text("session_report").first.wait_for()
        text = page.inner_text("body")
        assert [a for a in asset_names if a not in text] == []
        page.screenshot(path=str(shots / "1_catalog.png"))
        page.goto(base + "/asset-groups")
        for group in ("ingest", "segmentation", "registration", "landmarks", "report"):
            page.get_by_text(group).first.wait_for()
        page.screenshot(path=str(shots / "2_lineage.png"))
        page.goto(base + "/locations/kneenav_pipeline/jobs/ingest_job")
        for name in ("recording", "frames"):
            page.get_by_text(name, exact=True).first.wait_for()
        page.screenshot(path=str(shots / "3_ingest_graph.png"))

        # 2. the sessions partition of a per-session asset
        page.goto(base + "/assets/recording?view=partitions")
        for key in ("s01", "s02", "s03"):
            page.locator("span", has_text=key).first.wait_for()
        page.screenshot(path=str(shots / "4_partitions.png"))

        # 3. launch the ingest assets for one session from the UI and wait for the run to succeed
        page.goto(base + "/locations/kneenav_pipeline/jobs/ingest_job")
        _dismiss_welcome(page)
        launched_after = time.time()
        page.get_by_role("button", name="Materialize all").click()
        page.get_by_text("Select a partition or create one").click()
        page.locator("span", has_text=SESSION).first.click()
        page.keyboard.press("Escape")
        page.get_by_role("button", name="Launch 1 run").click()

        def launched():
            runs = instance.get_runs(RunsFilter(job_name="ingest_job", tags={"dagster/partition": SESSION}))
            return [r for r in runs if (instance.get_run_record_by_id(r.run_id).create_timestamp.timestamp()
                                        >= launched_after - 1)]

        run = wait_for(launched, 60, "the run launched from the UI")[0]
        page.goto(f"{base}/runs/{run.run_id}")
        page.get_by_text("Success", exact=True).first.wait_for(timeout=240_000)
        page.screenshot(path=str(shots / "5_run_success.png"))
        assert instance.get_run_by_id(run.run_id).status == DagsterRunStatus.SUCCESS
        records = instance.get_records_for_run(run.run_id, of_type=DagsterEventType.ASSET_MATERIALIZATION).records
        materialized = {r.event_log_entry.dagster_event.asset_key.to_user_string() for r in records}
        assert materialized == {"recording", "frames", "marker_poses", "inpainted_frames"}

        # 4. the session report: its figures in the asset metadata, then the report page itself
        page.goto(f"{base}/assets/session_report?partition={SESSION}")
        page.get_by_text("[Show Markdown]").first.click()
        page.locator("img[src^='data:image']").first.wait_for()
        page.screenshot(path=str(shots / "6_report_metadata.png"))
        page.keyboard.press("Escape")
        report = root / "out" / "session_report" / SESSION / "report.html"
        page.goto(report.as_uri())
        page.get_by_role("heading", name="Registration").wait_for()
        widths = page.locator("img").evaluate_all("imgs => imgs.map(i => i.naturalWidth)")
        assert len(widths) >= 4 and min(widths) > 0          # every embedded figure decodes
        page.screenshot(path=str(shots / "7_session_report.png"), full_page=True)
        page.goto((root / "out" / "session_report" / "index.html").as_uri())
        page.get_by_role("link", name=SESSION).first.click()
        page.get_by_role("heading", name="Landmarks").wait_for()
        browser.close()


def test_the_reports_3d_view_renders_offline_without_console_errors(ci_cohort_materialized, artifacts_dir):
    """The session report's plotly views in headless Chromium from file://: a WebGL canvas that drew
    something, nothing fetched but the page's own files, no console error, and no table wider than
    a 1280 px window."""
    playwright = pytest.importorskip("playwright.sync_api")
    import numpy as np
    from PIL import Image

    report = ci_cohort_materialized / "out" / "session_report" / SESSION / "report.html"
    assert (report.parent.parent / "plotly.min.js").is_file()          # shipped once, beside the reports
    import re

    assert not re.search(r"<script[^>]*src=['\"]?(https?:)?//", report.read_text())     # no script from the web
    shots = artifacts_dir / "browser"
    shots.mkdir(parents=True, exist_ok=True)
    with playwright.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        errors, fetched = [], []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("request", lambda r: fetched.append(r.url))
        page.goto(report.as_uri())
        page.locator(".js-plotly-plot canvas").first.wait_for(timeout=60_000)
        page.wait_for_timeout(1500)                                     # let WebGL draw
        views = page.locator(".js-plotly-plot")
        assert views.count() >= 1
        sizes = page.locator(".js-plotly-plot canvas").evaluate_all("cs => cs.map(c => c.width * c.height)")
        assert max(sizes) > 0
        first = views.first
        first.scroll_into_view_if_needed()
        first.screenshot(path=str(shots / "8_report_3d_view.png"))
        pixels = np.asarray(Image.open(shots / "8_report_3d_view.png").convert("L"), float)
        assert pixels.std() > 10                                        # a drawn scene, not a blank box
        width = page.evaluate("() => document.documentElement.scrollWidth")
        tables = page.evaluate("() => [...document.querySelectorAll('table')].map(t => t.scrollWidth - t.clientWidth)")
        browser.close()
    assert not errors, errors
    assert all(u.startswith(("file://", "data:")) for u in fetched), [u for u in fetched if not u.startswith("file")]
    assert width <= 1280, f"the report is {width} px wide in a 1280 px window"
    assert tables and max(tables) <= 0, f"tables wider than the page by {tables} px"      # none even scrolls
