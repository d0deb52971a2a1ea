// zenrl dashboard: the job list, and for the picked job (default: the newest) its state and its
// learning curve — episode returns and evaluation mean ± 95% CI against env steps (uPlot).
// Polls every 2 s while the shown job is queued or running, every 10 s otherwise.
(function () {
  "use strict";

  const FAST_MS = 2000;
  const SLOW_MS = 10000;
  const WINDOW = 20; // episodes in the running mean
  const ACTIVE = new Set(["queued", "running"]);

  let picked = new URLSearchParams(location.hash.slice(1)).get("job"); // null: follow the newest
  let chart = null;
  let chartJob = null;
  let drawnVersion = null; // job id + updated_at of the curve on screen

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

  function renderList(jobs, shownId) {
    const list = $("jobs");
    list.replaceChildren();
    if (!jobs.length) list.append(node("li", "no jobs yet", "muted"));
    for (const job of jobs) {
      const item = node("li", job.name);
      item.append(node("small", `${job.state} · ${Math.round(job.progress * 100)}% · ${job.id}`));
      if (job.id === shownId) item.classList.add("selected");
      item.addEventListener("click", () => {
        picked = job.id;
        location.hash = `job=${encodeURIComponent(job.id)}`;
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
    $("job-csv").href = `/jobs/${encodeURIComponent(job.id)}/curve?format=csv`;
    const dropped = Object.entries(job.dropped).map(([reason, n]) => `${reason}: ${n}`);
    const last = job.last_evaluation && job.last_evaluation.rows[0];
    facts($("job-facts"), [
      ["task / algorithm", `${job.task} / ${job.algorithm}`],
      ["episodes · updates", `${fmt(job.episodes, 0)} · ${fmt(job.updates, 0)}`],
      ["weights version", String(job.weights_version)],
      ["actors alive", job.actors_alive.join(", ") || "none"],
      ["learners · evaluators", `${job.learners_alive.join(", ") || "none"} · ` +
        `${job.evaluators_alive.join(", ") || "none"}`],
      ["last evaluation", last ? `${fmt(last.mean_return)} ± ${fmt(last.ci95_return)}` +
        ` (${last.policy}, v${job.last_evaluation.weights_version})` : "none yet"],
      ["dropped", dropped.join(", ") || "none"],
      ["message", job.message || "–"],
      ["created", new Date(job.created_at).toLocaleString()],
    ]);
    facts($("metrics"), Object.entries(job.metrics).map(([k, v]) => [k, fmt(v, 4)]));
    renderFinal(job.final_evaluation && job.final_evaluation.rows,
      job.final_evaluation && job.final_evaluation.matches);
  }

  function renderFinal(rows, matches) {
    const table = $("final");
    table.replaceChildren();
    const line = (cells, tag) => {
      const tr = node("tr");
      for (const cell of cells) tr.append(node(tag, String(cell)));
      table.append(tr);
    };
    if (!rows) {
      line(["not yet"], "td");
      return;
    }
    line(["policy", "episodes", "mean return", "± 95% CI", "success", "mean length"], "th");
    for (const row of rows) {
      line([row.policy, row.episodes, fmt(row.mean_return), fmt(row.ci95_return),
        `${fmt(row.success_rate * 100, 0)}%`, fmt(row.mean_length)], "td");
    }
    if (matches && matches.length) {  // a two-player task's full matches against each baseline
      line(["policy", "against", "matches", "won", "score", "hit rate"], "th");
      for (const m of matches) {
        line([m.policy, m.opponent, m.matches, m.matches_won, m.score,
          `${fmt(m.hit_rate * 100, 0)}%`], "td");
      }
    }
  }

  // uPlot wants one x array for all series: merge episode and evaluation steps, nulls elsewhere.
  function chartData(curve) {
    const policy = (curve.evaluations.find((e) => e.phase === "periodic") ||
      curve.evaluations[0] || {}).policy;
    const evals = curve.evaluations.filter((e) => e.policy === policy);
    const xs = [...new Set([...curve.episodes.map((e) => e.env_steps),
      ...evals.map((e) => e.env_steps)])].sort((a, b) => a - b);
    const index = new Map(xs.map((x, i) => [x, i]));
    const column = () => new Array(xs.length).fill(null);
    const [ret, mean, evalMean, evalHi, evalLo] = [column(), column(), column(), column(), column()];
    let sum = 0;
    curve.episodes.forEach((e, i) => {
      sum += e.episode_return - (i >= WINDOW ? curve.episodes[i - WINDOW].episode_return : 0);
      const at = index.get(e.env_steps);
      ret[at] = e.episode_return;
      mean[at] = sum / Math.min(i + 1, WINDOW);
    });
    for (const e of evals) {
      const at = index.get(e.env_steps);
      evalMean[at] = e.mean_return;
      evalHi[at] = e.mean_return + e.ci95_return;
      evalLo[at] = e.mean_return - e.ci95_return;
    }
    return { policy, data: [xs, ret, mean, evalMean, evalHi, evalLo] };
  }

  function drawChart(job, curve) {
    const target = $("chart");
    if (typeof uPlot === "undefined") {
      target.textContent = "Chart library missing: run `make vendor` and reload.";
      return;
    }
    const { policy, data } = chartData(curve);
    if (chart && chartJob === job.id) {
      chart.setData(data);
      return;
    }
    if (chart) chart.destroy();
    target.replaceChildren();
    // The CI bounds must be shown series for uPlot to fill the band between them.
    const bound = { stroke: "rgba(208, 100, 26, 0.35)", width: 1, spanGaps: true,
      points: { show: false } };
    chart = new uPlot({
      width: Math.max(target.clientWidth, 320),
      height: 360,
      scales: { x: { time: false } },
      axes: [{ label: "env steps" }, { label: "return" }],
      series: [
        { label: "env steps" },
        { label: "episode return", stroke: "#9bb4d6", paths: () => null,
          points: { show: true, size: 3, stroke: "#9bb4d6", fill: "#9bb4d6" } },
        { label: `mean of last ${WINDOW}`, stroke: "#2f6fdf", width: 1.5, spanGaps: true,
          points: { show: false } },
        { label: `evaluation (${policy || "none yet"})`, stroke: "#d0641a", width: 2,
          spanGaps: true, points: { show: true, size: 6 } },
        { ...bound, label: "+ 95% CI" },
        { ...bound, label: "− 95% CI" },
      ],
      bands: [{ series: [4, 5], fill: "rgba(208, 100, 26, 0.15)" }],
    }, data, target);
    chartJob = job.id;
  }

  let timer = null;

  async function refresh() {
    clearTimeout(timer);
    let delay = SLOW_MS;
    try {
      const health = await fetch("/healthz", { cache: "no-store" }).then((r) => r.json());
      $("health").textContent = `bus ${health.bridge_running ? "connected" : "down"}`;
      $("health").className = `pill ${health.status}`;
      const jobs = await getJSON("/jobs");
      const job = jobs.find((j) => j.id === picked) || jobs[0];
      renderList(jobs, job && job.id);
      if (job) {
        renderJob(job);
        if (ACTIVE.has(job.state)) delay = FAST_MS;
        // Episodes do not touch updated_at: a live job's curve is fetched on every poll.
        const version = `${job.id}@${job.updated_at}`;
        if (ACTIVE.has(job.state) || version !== drawnVersion) {
          drawChart(job, await getJSON(`/jobs/${encodeURIComponent(job.id)}/curve`));
          drawnVersion = version;
        }
      }
      $("error").textContent = "";
    } catch (err) {
      $("error").textContent = String(err.message || err);
      delay = FAST_MS;
    }
    timer = setTimeout(refresh, delay);
  }

  window.addEventListener("resize", () => {
    if (chart) chart.setSize({ width: Math.max($("chart").clientWidth, 320), height: 360 });
  });
  refresh();
})();
