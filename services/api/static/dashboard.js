// zenrl dashboard: the job list, and for the picked job (default: the newest) its state, actors,
// policy file and learning curve — episode returns and evaluation mean ± 95% CI (uPlot). Jobs
// ticked in the list are overlaid in a chart of their own, with their mean and its bootstrap
// 95% band (computed by the API: GET /curves/aggregate). Either chart's x axis is env steps or
// wall time. Polls every 2 s while a job on screen is queued or running, every 10 s otherwise.
// The uPlot instances are window.zenrlChart and window.zenrlOverlay, for tests and the console.
(function () {
  "use strict";

  const FAST_MS = 2000;
  const SLOW_MS = 10000;
  const WINDOW = 20; // episodes in the running mean (the API's default for the overlay too)
  const ACTIVE = new Set(["queued", "running"]);
  const AXES = { env_steps: "env steps", wall_time_s: "wall time (s since the first result)" };
  const RUN_COLORS = ["#2f6fdf", "#d0641a", "#2e9e5b", "#9b4dca", "#c23b5a", "#1a9aa0",
    "#8a6d1f", "#5d6b7a"];

  // What the page shows lives in its hash, so that a reload or a shared link shows it again.
  const state = new URLSearchParams(location.hash.slice(1));
  let picked = state.get("job"); // null: follow the newest
  const compared = new Set((state.get("compare") || "").split(",").filter(Boolean));
  let xAxis = Object.hasOwn(AXES, state.get("x") ?? "") ? state.get("x") : "env_steps";

  let chart = null;
  let chartKey = null; // job id + x axis of the chart on screen
  let drawnVersion = null; // chart key + updated_at of the curve on screen
  let overlay = null;
  let overlayKey = null; // job ids + x axis of the overlay on screen

  const $ = (id) => document.getElementById(id);

  async function getJSON(url) {
    const response = await fetch(url, { cache: "no-store" });
    if (!response.ok) throw new Error(`${url}: HTTP ${response.status}`);
    return response.json();
  }

  function node(tag, text, className) {
    const element = document.createElement(tag);
    if (text !== undefined) element.textContent = text;
    if (className) element.className = className;
    return element;
  }

  const fmt = (x, digits = 1) =>
    x === null || x === undefined ? "–" : Number(x).toLocaleString(undefined, {
      maximumFractionDigits: digits,
    });

  function saveState() {
    const hash = new URLSearchParams();
    if (picked) hash.set("job", picked);
    if (compared.size) hash.set("compare", [...compared].join(","));
    if (xAxis !== "env_steps") hash.set("x", xAxis);
    history.replaceState(null, "", `#${hash}`); // no reload, no history entry per click
  }

  function renderList(jobs, shownId) {
    const list = $("jobs");
    list.replaceChildren();
    if (!jobs.length) list.append(node("li", "no jobs yet", "muted"));
    for (const job of jobs) {
      const item = node("li");
      const tick = node("input");
      tick.type = "checkbox";
      tick.dataset.job = job.id;
      tick.checked = compared.has(job.id);
      tick.title = "overlay this job's curve with the other ticked ones";
      tick.addEventListener("click", (event) => {
        event.stopPropagation(); // ticking compares; it does not pick the job
        if (tick.checked) compared.add(job.id); else compared.delete(job.id);
        saveState();
        refresh();
      });
      const label = node("span", job.name);
      label.append(node("small", `${job.state} · ${Math.round(job.progress * 100)}% · ${job.id}`));
      item.append(tick, label);
      if (job.id === shownId) item.classList.add("selected");
      item.addEventListener("click", () => {
        picked = job.id;
        saveState();
        refresh();
      });
      list.append(item);
    }
  }

  function facts(target, pairs) {
    target.replaceChildren();
    for (const [name, value] of pairs) target.append(node("dt", name), node("dd", value));
  }

  function renderJob(job) {
    $("job").hidden = false;
    $("job-name").textContent = `${job.name} (${job.id})`;
    const state = $("job-state");
    state.textContent = job.phase ? `${job.state} · ${job.phase}` : job.state;
    state.className = `pill ${job.state}`;
    $("job-progress").value = job.progress;
    $("job-progress-text").textContent =
      `${fmt(job.env_steps, 0)} / ${fmt(job.experiment.budget.env_steps, 0)} env steps`;
    const id = encodeURIComponent(job.id);
    $("job-csv").href = `/jobs/${id}/curve?format=csv`;
    const policy = $("job-policy");
    policy.hidden = !job.policy_file;
    if (job.policy_file) {
      policy.href = `/jobs/${id}/policy`;
      policy.textContent = `policy file (${job.policy_file.final ? "final" :
        "latest checkpoint"}, ${fmt(job.policy_file.size_bytes / 1024)} KiB)`;
    }
    $("job-no-policy").hidden = Boolean(job.policy_file);
    const dropped = Object.entries(job.dropped).map(([reason, n]) => `${reason}: ${n}`);
    const last = job.last_evaluation && job.last_evaluation.rows[0];
    facts($("job-facts"), [
      ["task / algorithm", `${job.task} / ${job.algorithm}`],
      ["episodes · updates", `${fmt(job.episodes, 0)} · ${fmt(job.updates, 0)}`],
      ["weights version", String(job.weights_version)],
      ["learners · evaluators", `${job.learners_alive.join(", ") || "none"} · ` +
        `${job.evaluators_alive.join(", ") || "none"}`],
      ["last evaluation", last ? `${fmt(last.mean_return)} ± ${fmt(last.ci95_return)}` +
        ` (${last.policy}, v${job.last_evaluation.weights_version})` : "none yet"],
      ["dropped", dropped.join(", ") || "none"],
      ["message", job.message || "–"],
      ["created", new Date(job.created_at).toLocaleString()],
    ]);
    facts($("metrics"), Object.entries(job.metrics).map(([k, v]) => [k, fmt(v, 4)]));
    renderLag(job.metrics);
    renderFinal(job.final_evaluation && job.final_evaluation.rows,
      job.final_evaluation && job.final_evaluation.matches);
  }

  // An asynchronous learner's lag histogram (its lag/share/<bucket> metrics) as bars.
  function renderLag(metrics) {
    const prefix = "lag/share/";
    const shares = Object.entries(metrics)
      .filter(([key]) => key.startsWith(prefix))
      .map(([key, share]) => [key.slice(prefix.length), share])
      .sort((x, y) => parseInt(x[0], 10) - parseInt(y[0], 10));
    $("lag").hidden = shares.length === 0;
    const bars = $("lag-bars");
    bars.replaceChildren();
    for (const [bucket, share] of shares) {
      const row = node("div", undefined, "lag-row");
      const bar = node("span", undefined, "lag-bar");
      bar.style.width = `${(100 * share).toFixed(1)}%`;
      const track = node("span", undefined, "lag-track");
      track.append(bar);
      row.append(node("span", bucket, "lag-bucket"), track,
        node("span", `${(100 * share).toFixed(1)}%`, "lag-share"));
      bars.append(row);
    }
  }

  function tableLine(table, cells, tag) {
    const tr = node("tr");
    for (const cell of cells) {
      const td = node(tag);
      if (cell instanceof Node) td.append(cell); else td.textContent = String(cell);
      tr.append(td);
    }
    table.append(tr);
  }

  function renderFinal(rows, matches) {
    const table = $("final");
    table.replaceChildren();
    if (!rows) {
      tableLine(table, ["not yet"], "td");
      return;
    }
    tableLine(table, ["policy", "episodes", "mean return", "± 95% CI", "success", "mean length"],
      "th");
    for (const row of rows) {
      tableLine(table, [row.policy, row.episodes, fmt(row.mean_return), fmt(row.ci95_return),
        `${fmt(row.success_rate * 100, 0)}%`, fmt(row.mean_length)], "td");
    }
    if (matches && matches.length) {  // a two-player task's full matches against each baseline
      tableLine(table, ["policy", "against", "matches", "won", "score", "hit rate"], "th");
      for (const m of matches) {
        tableLine(table, [m.policy, m.opponent, m.matches, m.matches_won, m.score,
          `${fmt(m.hit_rate * 100, 0)}%`], "td");
      }
    }
  }

  function renderActors(actors) {
    const table = $("actors");
    table.replaceChildren();
    if (!actors.length) {
      tableLine(table, ["none yet"], "td");
      return;
    }
    tableLine(table, ["actor", "host", "state", "episodes", "env steps", "steps/s", "last seen"],
      "th");
    const now = Date.now();
    for (const a of actors) {
      const seen = a.last_seen ? new Date(a.last_seen) : null;
      const ago = seen ? ` (${fmt(Math.max(0, (now - seen) / 1000), 0)} s ago)` : "";
      tableLine(table, [a.actor_id, a.node || "–",
        node("span", a.alive ? "alive" : "gone", `pill ${a.alive ? "ok" : "stopped"}`),
        fmt(a.episodes, 0), fmt(a.env_steps, 0), fmt(a.steps_per_s, 0),
        seen ? seen.toLocaleTimeString() + ago : "–"], "td");
    }
  }

  // uPlot wants one x array for all series: merge episode and evaluation x, nulls elsewhere.
  function chartData(curve) {
    const policy = (curve.evaluations.find((e) => e.phase === "periodic") ||
      curve.evaluations[0] || {}).policy;
    const evals = curve.evaluations.filter((e) => e.policy === policy);
    const xs = [...new Set([...curve.episodes.map((e) => e[xAxis]),
      ...evals.map((e) => e[xAxis])])].sort((a, b) => a - b);
    const index = new Map(xs.map((x, i) => [x, i]));
    const column = () => new Array(xs.length).fill(null);
    const [ret, mean, evalMean, evalHi, evalLo] = [column(), column(), column(), column(), column()];
    let sum = 0;
    curve.episodes.forEach((e, i) => {
      sum += e.episode_return - (i >= WINDOW ? curve.episodes[i - WINDOW].episode_return : 0);
      const at = index.get(e[xAxis]);
      ret[at] = e.episode_return;
      mean[at] = sum / Math.min(i + 1, WINDOW);
    });
    for (const e of evals) {
      const at = index.get(e[xAxis]);
      evalMean[at] = e.mean_return;
      evalHi[at] = e.mean_return + e.ci95_return;
      evalLo[at] = e.mean_return - e.ci95_return;
    }
    return { policy, data: [xs, ret, mean, evalMean, evalHi, evalLo] };
  }

  function chartLibraryMissing(target) {
    if (typeof uPlot !== "undefined") return false;
    target.textContent = "Chart library missing: run `make vendor` and reload.";
    return true;
  }

  const width = (target) => Math.max(target.clientWidth, 320);
  // The CI bounds must be shown series for uPlot to fill the band between them.
  const bound = (color) => ({ stroke: color, width: 1, spanGaps: true, points: { show: false } });

  function drawChart(job, curve) {
    const target = $("chart");
    if (chartLibraryMissing(target)) return;
    const { policy, data } = chartData(curve);
    const key = `${job.id}|${xAxis}`;
    if (chart && chartKey === key) {
      chart.setData(data);
      return;
    }
    if (chart) chart.destroy();
    target.replaceChildren();
    chart = new uPlot({
      width: width(target),
      height: 360,
      scales: { x: { time: false } },
      axes: [{ label: AXES[xAxis] }, { label: "return" }],
      series: [
        { label: AXES[xAxis] },
        { label: "episode return", stroke: "#9bb4d6", paths: () => null,
          points: { show: true, size: 3, stroke: "#9bb4d6", fill: "#9bb4d6" } },
        { label: `mean of last ${WINDOW}`, stroke: "#2f6fdf", width: 1.5, spanGaps: true,
          points: { show: false } },
        { label: `evaluation (${policy || "none yet"})`, stroke: "#d0641a", width: 2,
          spanGaps: true, points: { show: true, size: 6 } },
        { ...bound("rgba(208, 100, 26, 0.35)"), label: "+ 95% CI" },
        { ...bound("rgba(208, 100, 26, 0.35)"), label: "− 95% CI" },
      ],
      bands: [{ series: [4, 5], fill: "rgba(208, 100, 26, 0.15)" }],
    }, data, target);
    chartKey = key;
    window.zenrlChart = chart;
  }

  function drawOverlay(aggregate) {
    const target = $("overlay-chart");
    if (chartLibraryMissing(target)) return;
    const runs = aggregate.runs;
    const data = [aggregate.x, ...runs.map((r) => r.values), aggregate.mean, aggregate.ci95_low,
      aggregate.ci95_high];
    const key = `${runs.map((r) => r.job_id).join(",")}|${aggregate.x_axis}`;
    $("overlay-title").textContent = `${runs.length} jobs overlaid`;
    $("overlay-empty").hidden = aggregate.x.length > 0;
    if (overlay && overlayKey === key) {
      overlay.setData(data);
      return;
    }
    if (overlay) overlay.destroy();
    target.replaceChildren();
    const meanAt = runs.length + 1;
    overlay = new uPlot({
      width: width(target),
      height: 320,
      scales: { x: { time: false } },
      axes: [{ label: AXES[aggregate.x_axis] }, { label: `return (mean of last ${WINDOW})` }],
      series: [
        { label: AXES[aggregate.x_axis] },
        ...runs.map((r, i) => ({ label: r.job_id, stroke: RUN_COLORS[i % RUN_COLORS.length],
          width: 1, points: { show: false } })),
        { label: "mean", stroke: "#1d232a", width: 2.5, points: { show: false } },
        { ...bound("rgba(29, 35, 42, 0.25)"), label: "bootstrap 95% low" },
        { ...bound("rgba(29, 35, 42, 0.25)"), label: "bootstrap 95% high" },
      ],
      bands: [{ series: [meanAt + 2, meanAt + 1], fill: "rgba(29, 35, 42, 0.12)" }],
    }, data, target);
    overlayKey = key;
    window.zenrlOverlay = overlay;
  }

  async function refreshOverlay(jobs) {
    const ids = jobs.filter((j) => compared.has(j.id)).map((j) => j.id);
    $("overlay").hidden = ids.length < 2;
    if (ids.length < 2) return false;
    const active = jobs.some((j) => compared.has(j.id) && ACTIVE.has(j.state));
    if (active || overlayKey !== `${ids.join(",")}|${xAxis}`) {
      const query = new URLSearchParams(ids.map((id) => ["job", id]));
      query.set("x", xAxis);
      query.set("window", String(WINDOW));
      drawOverlay(await getJSON(`/curves/aggregate?${query}`));
    }
    return active;
  }

  let timer = null;
  let inFlight = false; // one refresh at a time: a click during one asks for another after it
  let again = false;

  async function refresh() {
    if (inFlight) {
      again = true;
      return;
    }
    inFlight = true;
    clearTimeout(timer);
    let delay = SLOW_MS;
    try {
      const health = await fetch("/healthz", { cache: "no-store" }).then((r) => r.json());
      $("health").textContent = `bus ${health.bridge_running ? "connected" : "down"}`;
      $("health").className = `pill ${health.status}`;
      const jobs = await getJSON("/jobs");
      const job = jobs.find((j) => j.id === picked) || jobs[0];
      renderList(jobs, job && job.id);
      if (await refreshOverlay(jobs)) delay = FAST_MS;
      if (job) {
        const id = encodeURIComponent(job.id);
        renderJob(job);
        renderActors(await getJSON(`/jobs/${id}/actors`));
        if (ACTIVE.has(job.state)) delay = FAST_MS;
        // Episodes do not touch updated_at: a live job's curve is fetched on every poll.
        const version = `${job.id}|${xAxis}@${job.updated_at}`;
        if (ACTIVE.has(job.state) || version !== drawnVersion) {
          drawChart(job, await getJSON(`/jobs/${id}/curve`));
          drawnVersion = version;
        }
      }
      $("error").textContent = "";
    } catch (err) {
      $("error").textContent = String(err.message || err);
      delay = FAST_MS;
    }
    inFlight = false;
    if (again) {
      again = false;
      refresh();
    } else {
      timer = setTimeout(refresh, delay);
    }
  }

  for (const radio of document.querySelectorAll("input[name=x-axis]")) {
    radio.checked = radio.value === xAxis;
    radio.addEventListener("change", () => {
      xAxis = radio.value;
      saveState();
      refresh();
    });
  }
  window.addEventListener("resize", () => {
    if (chart) chart.setSize({ width: width($("chart")), height: 360 });
    if (overlay) overlay.setSize({ width: width($("overlay-chart")), height: 320 });
  });
  refresh();
})();
