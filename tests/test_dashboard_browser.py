"""The dashboard in a real browser (Debian's chromium, driven by Playwright) over a real stack:
router, API, learner, evaluator and two actors as processes over zenoh, as ``zenrl up`` starts
them. What the page shows is read from the page itself (the live uPlot instance, the tables, the
downloads) and compared with what the API answers.

The tests share one stack and run in file order. The first watches a job train (one with no
end in sight, whatever the machine's speed, stopped once it has been watched); the next ones
look at the two seeds of a short sweep once they are done. Every wait has a deadline.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from services.api.routes.dashboard import STATIC_DIR
from services.api.routes.jobs import CSV_HEADER
from services.common.api_client import ApiClient
from services.launcher import Stack
from shared.policies.loading import decode_policy_file
from tests.fakes import tiny_cartpole_experiment, wait_for

sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright for Python is missing")
CHROMIUM = Path("/usr/bin/chromium")
if not os.access(CHROMIUM, os.X_OK):
    pytest.skip(f"no browser: {CHROMIUM} (Debian's chromium) is missing", allow_module_level=True)

pytestmark = pytest.mark.e2e
ROOT = Path(__file__).resolve().parents[1]
# Every run saves its picture under build/ (ignored); `make screenshot` (ZENRL_SCREENSHOT=docs)
# saves it where the README shows it, so a plain test run leaves the tree clean.
SCREENSHOT = ROOT / (
    "docs/images/dashboard.png"
    if os.environ.get("ZENRL_SCREENSHOT") == "docs"
    else "build/screenshots/dashboard.png"
)
VIEWPORT = {"width": 1280, "height": 900}
WAIT_MS = 15_000  # Playwright's default for every action and expectation here


def experiment(name: str, env_steps: int) -> dict[str, Any]:
    experiment = tiny_cartpole_experiment(name=name)
    experiment["budget"] = {"env_steps": env_steps}
    return experiment


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with Stack(var_dir=tmp_path_factory.mktemp("var"), actors=2, log_level="WARNING") as running:
        yield running


@pytest.fixture(scope="module")
def api(stack: Stack) -> Iterator[ApiClient]:
    client = ApiClient(stack.api_url, stack.token)
    yield client
    client.close()


@pytest.fixture
def live_job(api: ApiClient) -> Iterator[str]:
    """A job training, with episodes on its curve, for as long as the test needs: its budget
    would take minutes. Stopped after the test, so that the learner moves on to the sweep."""
    job_id = str(api.submit(experiment("browser_live", 2_000_000), seed=1)["id"])
    try:
        wait_for(
            lambda: (job := api.job(job_id))["phase"] == "training" and job["episodes"] > 0,
            60,
            "the live job to train",
        )
        yield job_id
    finally:
        api.stop(job_id)
        wait_for(lambda: api.job(job_id)["state"] == "stopped", 30, "the live job to stop")


@pytest.fixture(scope="module")
def sweep(api: ApiClient, stack: Stack) -> list[str]:
    """Two seeds of one experiment, each done (a few seconds each) with its curve settled."""
    job_ids = [str(api.submit(experiment("browser_sweep", 6000), seed=s)["id"]) for s in (1, 2)]
    for job_id in job_ids:
        settled(api, stack, job_id)
    return job_ids


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    assert (STATIC_DIR / "vendor" / "uPlot.iife.min.js").exists(), "run `make vendor` (uPlot)"
    with sync_api.sync_playwright() as playwright:
        # --no-sandbox: chromium's sandbox refuses to run as root, which the test machines are.
        launched = playwright.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=["--no-sandbox"]
        )
        yield launched
        launched.close()


@dataclass
class Dashboard:
    """One page on the dashboard, with every console error and uncaught exception it had."""

    page: Any
    errors: list[str] = field(default_factory=list)

    def chart_data(self, name: str = "zenrlChart") -> list[list[float | None]]:
        return list(self.page.evaluate(f"() => window.{name}.data"))

    def episode_points(self) -> list[tuple[float, float]]:
        """The chart's episode returns as (x, return) pairs (series 1)."""
        xs, returns = self.chart_data()[:2]
        return [(x, y) for x, y in zip(xs, returns, strict=True) if y is not None]


@pytest.fixture
def dashboard(browser: Any, stack: Stack) -> Iterator[Dashboard]:
    context = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
    page = context.new_page()
    page.set_default_timeout(WAIT_MS)
    board = Dashboard(page)
    page.on("console", lambda m: m.type == "error" and board.errors.append(m.text))
    page.on("pageerror", lambda exc: board.errors.append(f"uncaught: {exc}"))
    yield board
    context.close()


def open_job(board: Dashboard, stack: Stack, job_id: str) -> None:
    board.page.goto(f"{stack.api_url}/#job={job_id}")
    board.page.wait_for_function(
        "() => window.zenrlChart && window.zenrlChart.data[1].some((y) => y !== null)",
        timeout=WAIT_MS,
    )


def curve(stack: Stack, job_id: str) -> dict[str, Any]:
    response = httpx.get(f"{stack.api_url}/jobs/{job_id}/curve", timeout=10)
    assert response.status_code == 200, response.text
    return dict(response.json())


def api_episode_points(curve: dict[str, Any]) -> list[tuple[float, float]]:
    return [(e["env_steps"], e["episode_return"]) for e in curve["episodes"]]


def settled(api: ApiClient, stack: Stack, job_id: str) -> dict[str, Any]:
    """The job once done, and its curve once two reads a second apart agree (an actor's last
    episodes may land just after the final evaluation)."""
    job = api.wait(job_id, timeout=120)
    assert job["state"] == "done", job
    previous: list[dict[str, Any]] = []

    def unchanged() -> bool:
        now = curve(stack, job_id)
        same = now == (previous[-1] if previous else None)
        previous.append(now)
        return same

    wait_for(unchanged, 20, "the curve to settle", period=1.0)
    return previous[-1]


# -- while the job trains -------------------------------------------------------------------------
def test_the_page_lists_the_jobs_and_plots_the_live_job_as_it_trains(
    dashboard: Dashboard, stack: Stack, api: ApiClient, live_job: str
) -> None:
    open_job(dashboard, stack, live_job)
    page = dashboard.page
    jobs = api.jobs()
    listed = page.locator("#jobs li")
    sync_api.expect(listed).to_have_count(len(jobs))
    for job in jobs:
        sync_api.expect(listed.filter(has_text=job["id"])).to_have_count(1)
    sync_api.expect(page.locator("#job-name")).to_contain_text(live_job)

    first = dashboard.episode_points()
    assert api.job(live_job)["phase"] == "training", "the job stopped training before the read"
    # What the chart holds is the API's curve as of its last poll: a prefix of the curve now.
    assert first == api_episode_points(curve(stack, live_job))[: len(first)]

    page.evaluate("() => { window.notReloaded = true; }")
    page.wait_for_function(
        "n => window.zenrlChart.data[1].filter((y) => y !== null).length > n",
        arg=len(first),
        timeout=WAIT_MS,
    )
    assert page.evaluate("() => window.notReloaded") is True, "the page reloaded"
    second = dashboard.episode_points()
    assert len(second) > len(first) and second[: len(first)] == first
    assert dashboard.errors == []


# -- once it is done ------------------------------------------------------------------------------
def test_the_chart_holds_the_jobs_curve_and_the_final_table_appears(
    dashboard: Dashboard, stack: Stack, api: ApiClient, sweep: list[str]
) -> None:
    done_job = sweep[0]
    done_curve = curve(stack, done_job)
    job = api.job(done_job)
    open_job(dashboard, stack, done_job)
    page = dashboard.page

    final_rows = page.locator("#final tr").filter(has=page.locator("td"))
    sync_api.expect(final_rows).to_have_count(len(job["final_evaluation"]["rows"]))
    for row, expected in zip(final_rows.all(), job["final_evaluation"]["rows"], strict=True):
        cells = row.locator("td").all_inner_texts()
        assert (cells[0], int(cells[1])) == (expected["policy"], expected["episodes"])
    assert [r["policy"] for r in job["final_evaluation"]["rows"]] == [
        "learned",
        "pole_angle",
        "random",
    ]

    page.wait_for_function(
        "n => window.zenrlChart.data[1].filter((y) => y !== null).length === n",
        arg=len(done_curve["episodes"]),
        timeout=WAIT_MS,
    )
    assert dashboard.episode_points() == api_episode_points(done_curve)
    # Series 3 is the evaluation mean of the learned policy (a later one at the same env steps
    # replaces an earlier one, as the chart merges x values).
    xs, evaluation_means = dashboard.chart_data()[0], dashboard.chart_data()[3]
    plotted = {x: y for x, y in zip(xs, evaluation_means, strict=True) if y is not None}
    expected_means = {
        e["env_steps"]: e["mean_return"]
        for e in done_curve["evaluations"]
        if e["policy"] == "learned"
    }
    assert plotted == expected_means and len(plotted) >= 2
    assert dashboard.errors == []


def test_the_csv_link_downloads_the_curve(
    dashboard: Dashboard, stack: Stack, sweep: list[str]
) -> None:
    done_job = sweep[0]
    done_curve = curve(stack, done_job)
    open_job(dashboard, stack, done_job)
    with dashboard.page.expect_download(timeout=WAIT_MS) as download_info:
        dashboard.page.click("#job-csv")
    download = download_info.value
    assert download.suggested_filename == f"{done_job}-curve.csv"
    rows = list(csv.reader(io.StringIO(Path(download.path()).read_text())))
    assert tuple(rows[0]) == CSV_HEADER
    series = [row[0] for row in rows[1:]]
    assert series.count("episode") == len(done_curve["episodes"])
    assert series.count("evaluation") == len(done_curve["evaluations"])
    assert len(rows) == 1 + len(done_curve["episodes"]) + len(done_curve["evaluations"])
    assert dashboard.errors == []


def test_the_x_axis_toggles_between_env_steps_and_wall_time(
    dashboard: Dashboard, stack: Stack, sweep: list[str]
) -> None:
    done_job = sweep[0]
    done_curve = curve(stack, done_job)
    open_job(dashboard, stack, done_job)
    page = dashboard.page
    learned = [e for e in done_curve["evaluations"] if e["policy"] == "learned"]

    def plotted_x(axis: str) -> list[float]:
        """The chart's x as the dashboard merges them: every episode's and evaluation's."""
        return sorted({p[axis] for p in done_curve["episodes"] + learned})

    assert dashboard.chart_data()[0] == plotted_x("env_steps")
    page.check("input[name=x-axis][value=wall_time_s]")
    page.wait_for_function(
        "() => window.zenrlChart.series[0].label.startsWith('wall time')", timeout=WAIT_MS
    )
    assert dashboard.chart_data()[0] == plotted_x("wall_time_s")
    # Each episode at its wall time (two received in the same instant: the later one shows).
    by_time = {e["wall_time_s"]: e["episode_return"] for e in done_curve["episodes"]}
    assert dashboard.episode_points() == sorted(by_time.items())
    assert "x=wall_time_s" in page.url  # kept in the hash: a reload shows the same axis
    page.check("input[name=x-axis][value=env_steps]")
    page.wait_for_function(
        "() => window.zenrlChart.series[0].label === 'env steps'", timeout=WAIT_MS
    )
    assert dashboard.chart_data()[0] == plotted_x("env_steps")
    assert dashboard.errors == []


def test_the_actors_table_and_the_policy_link(
    dashboard: Dashboard, stack: Stack, sweep: list[str]
) -> None:
    done_job = sweep[0]
    done_curve = curve(stack, done_job)
    actors = httpx.get(f"{stack.api_url}/jobs/{done_job}/actors", timeout=10).json()
    # Together the actors sent every episode on its curve; each with two or more has a rate.
    assert actors and sum(a["episodes"] for a in actors) == len(done_curve["episodes"]), actors
    assert all(a["steps_per_s"] for a in actors if a["episodes"] >= 2), actors
    open_job(dashboard, stack, done_job)
    page = dashboard.page
    rows = page.locator("#actors tr").filter(has=page.locator("td"))
    sync_api.expect(rows).to_have_count(len(actors))
    for row, actor in zip(rows.all(), actors, strict=True):
        cells = row.locator("td").all_inner_texts()
        assert cells[:3] == [actor["actor_id"], actor["node"] or "–", "gone"], cells
        assert int(cells[3].replace(",", "")) == actor["episodes"]
        assert (cells[5] != "–") == (actor["steps_per_s"] is not None), cells
        assert cells[6] != "–"  # when it was last heard from

    link = page.locator("#job-policy")
    sync_api.expect(link).to_be_visible()
    sync_api.expect(link).to_contain_text("final")
    with page.expect_download(timeout=WAIT_MS) as download_info:
        link.click()
    download = download_info.value
    assert download.suggested_filename == f"{done_job}-policy-final.msgpack"
    on_disk = stack.var_dir / "checkpoints" / done_job / "policy-final.msgpack"
    got = Path(download.path()).read_bytes()
    assert len(got) > 0 and got == on_disk.read_bytes()
    assert decode_policy_file(got).version > 0
    assert dashboard.errors == []


def test_an_asynchronous_job_shows_its_policy_lag_histogram(
    dashboard: Dashboard, stack: Stack, api: ApiClient, sweep: list[str]
) -> None:
    spec = experiment("browser_appo", 4000)
    spec["algorithm"] = {
        "name": "appo",
        "config": {"n_steps": 256, "batch_size": 64, "n_epochs": 2, "max_policy_lag": 4},
    }
    job_id = str(api.submit(spec, seed=3)["id"])
    settled(api, stack, job_id)
    job = api.job(job_id)
    shares = {k: v for k, v in job["metrics"].items() if k.startswith("lag/share/")}
    assert shares and abs(sum(shares.values()) - 1.0) < 1e-6, job["metrics"]
    open_job(dashboard, stack, job_id)
    page = dashboard.page
    sync_api.expect(page.locator("#lag")).to_be_visible()
    bars = page.locator("#lag-bars .lag-row")
    sync_api.expect(bars).to_have_count(len(shares))
    shown = {
        row.locator(".lag-bucket").inner_text(): row.locator(".lag-share").inner_text()
        for row in bars.all()
    }
    assert shown == {k.removeprefix("lag/share/"): f"{100 * v:.1f}%" for k, v in shares.items()}
    # a synchronous job has no lag: no histogram
    page.goto("about:blank")  # the page reads the job from its address when it loads
    open_job(dashboard, stack, sweep[0])
    sync_api.expect(page.locator("#job-name")).to_contain_text(sweep[0])
    sync_api.expect(page.locator("#lag")).to_be_hidden()
    assert dashboard.errors == []


# -- several jobs ---------------------------------------------------------------------------------
def test_ticked_jobs_are_overlaid_with_their_mean_and_its_band(
    dashboard: Dashboard, stack: Stack, api: ApiClient, sweep: list[str]
) -> None:
    page = dashboard.page
    page.goto(stack.api_url)
    for job_id in sweep:
        page.check(f"#jobs input[data-job='{job_id}']")
    ids = [job["id"] for job in api.jobs() if job["id"] in sweep]  # in the list's order

    def overlaid(axis: str) -> list[list[float]]:
        page.wait_for_function(
            "label => window.zenrlOverlay && window.zenrlOverlay.series[0].label === label",
            arg="env steps" if axis == "env_steps" else "wall time (s since the first result)",
            timeout=WAIT_MS,
        )
        params = {"job": ids, "x": axis, "window": 20}
        response = httpx.get(f"{stack.api_url}/curves/aggregate", params=params, timeout=10)
        assert response.status_code == 200, response.text
        expected = response.json()
        assert len(expected["x"]) > 1, expected
        series = [s["label"] for s in page.evaluate("() => window.zenrlOverlay.series")]
        assert series[1:4] == [*ids, "mean"]
        data = dashboard.chart_data("zenrlOverlay")
        runs = [run["values"] for run in expected["runs"]]
        assert data == [
            expected["x"],
            *runs,
            expected["mean"],
            expected["ci95_low"],
            expected["ci95_high"],
        ]
        assert data[3] == pytest.approx([(a + b) / 2 for a, b in zip(*runs, strict=True)])
        assert all(lo <= m <= hi for lo, m, hi in zip(data[4], data[3], data[5], strict=True))
        return data

    by_steps = overlaid("env_steps")
    page.check("input[name=x-axis][value=wall_time_s]")
    assert overlaid("wall_time_s")[0] != by_steps[0]
    page.check("input[name=x-axis][value=env_steps]")
    overlaid("env_steps")
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOT))
    assert SCREENSHOT.stat().st_size > 10_000
    assert dashboard.errors == []
