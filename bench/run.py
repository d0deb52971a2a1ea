"""``python -m bench.run [--quick]``: run the benchmarks, write ``bench/results.json``, print.

Benchmarks: bus ingest (:mod:`bench.ingest`), weights broadcast (:mod:`bench.weights_broadcast`)
and PPO wall-clock against Stable-Baselines3 (:mod:`bench.ppo_wallclock`). ``--quick`` shortens
every one (PPO to 30k steps); ``--only`` picks some.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib.metadata
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

BENCHMARKS = (
    "ingest",
    "weights",
    "ppo",
    "product_path",
    "actor_speed",
    "learner_costs",
    "emitter_env",
    "sonar_env",
    "active_sensing_env",
    "khepera_env",
    "cartpole_env",
    "mountain_car_env",
    "tetherball_env",
    "q_table_deltas",
    "tetherball_sim",
    "netns_bus",
    "ray_stack",
)  # the *_env ones: ENV_BENCHMARKS
DEFAULT_OUT = Path(__file__).resolve().parent / "results.json"
INGEST_LAYOUTS = {  # bench.ingest.LAYOUTS, as the table names them
    "shared": "all cores shared, shm",
    "own_core": "receiver on its own core, shm",
    "own_core_tcp": "receiver on its own core, tcp",
    "shared_tcp": "all cores shared, tcp",
}


@dataclasses.dataclass(frozen=True)
class EnvBenchmark:
    """One env's speed on one core (:func:`env_one_core`) and its row in the printed table."""

    env_id: str
    measure: str  # what the printed row says it measures
    unit: str
    seconds: float  # the full run's length
    quick_seconds: float = 3.0  # the run's length with --quick
    target: int | None = None
    profile: bool = False  # also where the core's time goes (a second, profiled run)


ENV_BENCHMARKS = {
    "emitter_env": EnvBenchmark("zenrl/Emitter-v0", "steps/s, random actions (target >= 3000)",
                                "steps/s", 10.0, target=3000),
    "sonar_env": EnvBenchmark("zenrl/SonarNav-v0", "steps/s, random actions (pybullet rays)",
                              "steps/s", 10.0),
    # 100 particles, 4 camera frames per decision.
    "active_sensing_env": EnvBenchmark("zenrl/ActiveSensing-v0",
                                       "decisions/s, random (target >= 500)", "decisions/s",
                                       10.0, target=500, profile=True),
    # A decision runs a module until a feature changes.
    "khepera_env": EnvBenchmark("zenrl/KheperaForaging-v0",
                                "decisions/s, random modules (pybullet)", "decisions/s",
                                15.0, quick_seconds=5.0),
    "cartpole_env": EnvBenchmark("CartPole-v1", "steps/s, random actions (gymnasium)",
                                 "steps/s", 5.0, quick_seconds=1.0),
    "mountain_car_env": EnvBenchmark("zenrl/MountainCar-v0", "steps/s, random actions",
                                     "steps/s", 5.0, quick_seconds=1.0),
    # One step is one whole turn: the swing, the flight of the ball, the UKF (pybullet).
    "tetherball_env": EnvBenchmark("zenrl/Tetherball-v0", "turns/s, random strokes",
                                   "turns/s", 15.0, quick_seconds=5.0),
}  # fmt: skip


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info(shm: bool) -> dict[str, Any]:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 0
    return {
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "load_average_at_start": list(os.getloadavg()),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": _version("torch"),
        "zenoh": _version("eclipse-zenoh"),
        "numpy": _version("numpy"),
        "gymnasium": _version("gymnasium"),
        "stable_baselines3": _version("stable-baselines3"),
        "shm": shm,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _fmt(value: Any, unit: str = "") -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if abs(value) >= 1e6:
            text = f"{value / 1e6:.2f}M"
        elif abs(value) >= 1e4:
            text = f"{value / 1e3:.1f}k"
        elif abs(value) >= 100:
            text = f"{value:.0f}"
        else:
            text = f"{value:.3g}"
    else:
        text = str(value)
    return f"{text} {unit}".rstrip()


def _one_core(command: list[str]) -> dict[str, Any]:
    """Run ``command`` in a fresh process with BLAS threads 1 (it pins itself to one core) and
    read the JSON object on its last line of output."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=True).stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def env_one_core(
    seconds: float, env_id: str, target: int | None, profile: bool = False
) -> dict[str, Any]:
    """An env's steps/s with random actions in a fresh process pinned to one core (BLAS
    threads 1), so that the figure is per core whatever else this process holds; with
    ``profile``, also where that core's time goes (a second, profiled run)."""
    command = [
        sys.executable,
        "-m",
        "bench.env_speed",
        "--env",
        env_id,
        "--seconds",
        str(seconds),
        "--cpu",
        "0",
    ]
    result = _one_core(command)
    result["target_steps_per_s"] = target
    if profile:
        result["time_shares"] = _one_core([*command, "--profile"])["shares"]
    return result


def tetherball_one_core(seconds: float) -> dict[str, Any]:
    """:mod:`bench.tetherball_sim` in a fresh process pinned to one core (BLAS threads 1)."""
    code = (
        "import json, os; os.sched_setaffinity(0, {0}); "
        "from bench import tetherball_sim; "
        f"print(json.dumps(tetherball_sim.run(seconds={seconds!r})))"
    )
    return _one_core([sys.executable, "-c", code])


def ray_rows(ray: dict[str, Any] | None, where: str = "one node") -> list[tuple[str, str, str]]:
    if not ray:
        return []
    name = f"emitter PPO job, {ray.get('actors', 2)} actors, {where}"
    if "skipped" in ray:
        return [(name, "plain / Ray", f"skipped: {ray['skipped']}")]
    plain, on_ray = ray["plain"], ray["ray"]
    more = ray_rows(ray["two_nodes"], "two namespace nodes") if "two_nodes" in ray else []
    return more + [
        (
            name,
            "start-up to first env steps, plain / Ray",
            f"{plain['startup_s']:.1f} / {on_ray['startup_s']:.1f} s (x{ray['startup_ratio']:.2f})",
        ),
        (
            name,
            f"env steps/s over {ray['window_s']:.0f} s, plain / Ray",
            f"{plain['env_steps_per_s']:,.0f} / {on_ray['env_steps_per_s']:,.0f} "
            f"(x{ray['steps_ratio']:.2f})",
        ),
    ]


def table_rows(results: dict[str, Any]) -> list[tuple[str, str, str]]:
    """``(benchmark, measure, value)`` rows for the printed table."""
    rows: list[tuple[str, str, str]] = []
    ingest = results["benchmarks"].get("ingest")
    if ingest:
        name = f"ingest ({ingest['publishers']} pubs, {ingest['rows_per_batch']} rows/batch)"
        # An older results file has one layout, at the top level.
        for layout, measured in ingest.get("layouts", {"shared": ingest}).items():
            where = INGEST_LAYOUTS.get(layout, layout)
            rows += [
                (name, f"{where}: learner / raw zenoh (median of {ingest['repeats']})",
                 f"{_fmt(measured['learner_rows_per_s'], 'rows/s')} / "
                 f"{_fmt(measured['raw_rows_per_s'], 'rows/s')}"),
                (name, f"{where}: ratio (target >= 0.8)", _fmt(measured["ratio"])),
                (name, f"{where}: learner inbox overflow, garbage (per run)",
                 f"{measured['learner_inbox_overflow']}, {measured.get('learner_garbage', 0)}"),
            ]  # fmt: skip
        rows.append(
            (
                name,
                "JobLearner.ingest alone, one thread",
                _fmt(ingest["single_thread_cost"]["ingest_rows_per_s_ceiling"], "rows/s"),
            )
        )
    for key, bench in ENV_BENCHMARKS.items():
        measured = results["benchmarks"].get(key)
        if not measured:
            continue
        rows.append(
            (f"{bench.env_id}, one core", bench.measure, _fmt(measured["steps_per_s"], bench.unit))
        )
        for where, share in measured.get("time_shares", [])[:5]:
            rows.append((f"{bench.env_id}, profiled", where, f"{100 * share:.0f}%"))
    deltas = results["benchmarks"].get("q_table_deltas")
    if deltas:
        name = f"replay-Q table over {deltas['episodes']} episodes"
        rows += [
            (
                name,
                "delta per update, mean / p95",
                f"{_fmt(deltas['delta_bytes']['mean'])} / "
                f"{_fmt(deltas['delta_bytes']['p95'], 'B')}",
            ),
            (name, "full snapshot at the end", _fmt(float(deltas["final_snapshot_bytes"]), "B")),
            (name, "dense float32 table", _fmt(float(deltas["dense_table_bytes"]), "B")),
            (name, "mean delta / dense", _fmt(deltas["delta_over_dense"])),
        ]
    tether = results["benchmarks"].get("tetherball_sim")
    if tether:
        name = "tetherball court, one core"
        rows += [
            (name, "real-time factor, physics (target >= 20)", _fmt(tether["physics_rtf"], "x")),
            (name, "real-time factor, with camera + UKF", _fmt(tether["court_rtf"], "x")),
            (name, "real-time factor, analytical turns", _fmt(tether["analytical_turns_rtf"], "x")),
            (
                name,
                f"analytical hit rate over {tether['turns']} turns",
                _fmt(tether["analytical_hit_rate"]),
            ),
        ]
    for key in sorted(k for k in results["benchmarks"] if k.startswith("weights_raw")):
        raw = results["benchmarks"][key]
        name = f"raw zenoh 1 MiB -> {raw['actors']} actors (reference)"
        rows += [
            (name, "all actors received p50 / p99", f"{_fmt(raw['all_actors_ms']['p50'])} / "
             f"{_fmt(raw['all_actors_ms']['p99'], 'ms')}"),
        ]  # fmt: skip
    for key in sorted(k for k in results["benchmarks"] if k.startswith("weights_")):
        if key.startswith("weights_raw"):
            continue
        weights = results["benchmarks"][key]
        target = {2: 5, 4: 10}.get(weights["actors"])
        name = f"weights 1 MiB -> {weights['actors']} actors"
        rows += [
            (name, "all actors verified p50", _fmt(weights["all_actors_ms"]["p50"], "ms")),
            (name, "all actors verified p95", _fmt(weights["all_actors_ms"]["p95"], "ms")),
            (
                name,
                "all actors verified p99" + (f" (target < {target} ms)" if target else ""),
                _fmt(weights["all_actors_ms"]["p99"], "ms"),
            ),
            (
                name,
                "ack round trip p50 / p95",
                f"{_fmt(weights['round_trip_ms']['p50'])} / "
                f"{_fmt(weights['round_trip_ms']['p95'], 'ms')}",
            ),
            (name, "complete publishes", f"{weights['complete_publishes']}/{weights['publishes']}"),
        ]
    rows += netns_rows(results["benchmarks"].get("netns_bus"))
    rows += ray_rows(results["benchmarks"].get("ray_stack"))
    rows += product_path_rows(results["benchmarks"].get("product_path"))
    speed = results["benchmarks"].get("actor_speed")
    for task, measured in (speed or {}).get("tasks", {}).items():
        name = f"one {task} actor process, K envs, one core"
        for k, row in measured["by_k"].items():
            ratio = measured["ratio_to_k1"].get(k)
            rows.append(
                (
                    name,
                    f"K = {k}: env steps/s" + (f" (x{ratio:.2f} of K = 1)" if ratio else ""),
                    f"{_fmt(row['steps_per_s'])}; policy {100 * row['shares']['policy']:.0f}%",
                )
            )
    costs = results["benchmarks"].get("learner_costs") or {}
    uncapped = {f"{name}, BLAS uncapped": c for name, c in costs.get("blas_uncapped", {}).items()}
    for name, c in {**costs.get("experiments", {}), **uncapped}.items():
        rows.append(
            (
                f"per-row costs: {name}",
                "a actor us/step, b learner us/row, a/b (updates)",
                f"{1e6 * c['actor_s_per_step']:.1f}, {1e6 * c['learner_s_per_row']:.1f}, "
                f"{c['actors_one_learner_feeds']:.2f} ({c['updates']})",
            )
        )
    ppo = results["benchmarks"].get("ppo")
    if ppo:
        name = f"PPO in process (no bus), cartpole {ppo['budget_env_steps'] // 1000}k steps"
        for side in ("zenrl", "sb3"):
            r = ppo[side]
            rows += [
                (name, f"{side} train seconds", _fmt(r["seconds"], "s")),
                (name, f"{side} final eval return", _fmt(r["final_eval"]["mean_return"])),
            ]
        rows.append((name, "ratio zenrl/sb3 seconds", _fmt(ppo["ratio_zenrl_over_sb3"])))
    rows.append(("run", "duration", _fmt(results["duration_s"], "s")))
    return rows


def _split(shares: dict[str, float]) -> str:
    return ", ".join(f"{name} {100 * share:.0f}%" for name, share in shares.items())


def product_path_rows(product: dict[str, Any] | None) -> list[tuple[str, str, str]]:
    """``zenrl train`` on the embedded stack against SB3, and the emitter's actor scaling."""
    if not product:
        return []
    sb3 = product["sb3"]
    name = f"zenrl train cartpole {product['budget_env_steps'] // 1000}k steps, 2 actors"
    measure, figure = "SB3 PPO, same settings: train seconds", _fmt(sb3["seconds"], "s")
    if "seconds_before_after" in sb3:  # a run that timed SB3 before and after zenrl's jobs
        before, after = sb3["seconds_before_after"]
        measure += ", mean (before / after)"
        figure += f" ({_fmt(before)} / {_fmt(after)})"
    rows = [(name, measure, figure)]
    for mode, r in product["zenrl"].items():
        rows += [
            (
                name,
                f"{mode}: seconds, final mean return",
                f"{_fmt(r['seconds'], 's')}, {_fmt(r['final_mean_return'])}",
            ),
            (name, f"{mode}: ratio zenrl/SB3 seconds", _fmt(product["ratios_over_sb3"][mode])),
            (name, f"{mode}: learner time split", _split(r["learner_shares"])),
            (name, f"{mode}: actors' time split", _split(r["actor_mean_shares"])),
        ]
        if r["lag"]:
            rows.append((name, f"{mode}: mean policy lag", _fmt(r["lag"]["lag/mean"])))
    scaling = product.get("emitter_scaling")
    if scaling:
        name = f"emitter job, {scaling['budget_env_steps'] // 1000}k steps, no periodic eval"
        if scaling.get("repeats", 1) > 1:
            name += f", median of {scaling['repeats']}"
        for mode in (m for m in ("ppo", "ppo_numpy", "appo", "appo_numpy") if m in scaling):
            one, two = scaling[mode]["actors_1"], scaling[mode]["actors_2"]
            rows += [
                (
                    name,
                    f"{mode}: env steps/s, 1 / 2 actors",
                    f"{_fmt(one['env_steps_per_s'])} / {_fmt(two['env_steps_per_s'], 'steps/s')}"
                    f" (x{scaling[mode]['speedup_2_over_1']:.2f}; target >= 1.6)",
                ),
                (
                    name,
                    f"{mode}: actors waiting, 1 / 2 actors",
                    f"{100 * one['actor_mean_shares'].get('wait', 0):.0f}% / "
                    f"{100 * two['actor_mean_shares'].get('wait', 0):.0f}%",
                ),
            ]
    return rows


def netns_rows(netns: dict[str, Any] | None) -> list[tuple[str, str, str]]:
    """The bus across namespace hosts, each figure as loopback / namespaces (ratio)."""
    if not netns:
        return []
    if "skipped" in netns:
        return [("bus across namespaces", "skipped", netns["skipped"])]

    def pair(loop: float, net: float, unit: str = "") -> str:
        return f"{_fmt(loop)} / {_fmt(net, unit)} ({_fmt(net / loop)}x)"

    rows: list[tuple[str, str, str]] = []
    for layout in netns["layouts"].values():
        name = f"netns: {layout['hosts']} actor host(s), {layout['actors']} actors"
        loop, net = layout["loopback"], layout["netns"]
        rows += [
            (
                name,
                "ingest, loopback / netns",
                pair(loop["ingest_rows_per_s"], net["ingest_rows_per_s"], "rows/s"),
            ),
            (
                name,
                "weights 1 MiB all actors p50, loopback / netns",
                pair(
                    loop["weights_all_actors_ms"]["p50"], net["weights_all_actors_ms"]["p50"], "ms"
                ),
            ),
        ]
        for task, job in net["jobs"].items():
            there = loop["jobs"][task]
            rows += [
                (
                    name,
                    f"{task} PPO job, loopback / netns",
                    pair(there["steps_per_s"], job["steps_per_s"], "steps/s"),
                ),
                (
                    name,
                    f"{task} actor time in bus I/O (of working time)",
                    f"{100 * there['actor_bus_share_of_working_time']:.1f}% / "
                    f"{100 * job['actor_bus_share_of_working_time']:.1f}%",
                ),
                (
                    name,
                    f"{task} actor time waiting for weights",
                    f"{100 * there['actor_shares']['wait']:.0f}% / "
                    f"{100 * job['actor_shares']['wait']:.0f}%",
                ),
            ]
    for task, by_n in netns.get("appo_actor_counts", {}).items():
        for n, where in by_n.items():
            loop, net = where["loopback"], where["netns"]
            name = f"netns: {int(n) // 2} actor hosts, {n} actors"
            rows += [
                (name, f"{task} APPO job, steps/s of the actors' time, loopback / netns",
                 pair(loop["steps_per_s_in_job"], net["steps_per_s_in_job"], "steps/s")),
                (name, f"{task} APPO actor time waiting",
                 f"{100 * loop['actor_shares']['wait']:.0f}% / "
                 f"{100 * net['actor_shares']['wait']:.0f}%"),
            ]  # fmt: skip
    return rows


def format_table(rows: list[tuple[str, str, str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    header = ("benchmark", "measure", "value")
    widths = [max(w, len(h)) for w, h in zip(widths, header, strict=True)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    for row in rows:
        lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)))
    return "\n".join(lines)


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="short runs (PPO to 30k steps)")
    parser.add_argument("--only", nargs="+", choices=BENCHMARKS, default=list(BENCHMARKS))
    parser.add_argument(
        "--shm",
        choices=("on", "off"),
        default="on",
        help="zenoh shared memory for the bus benchmarks (default on)",
    )
    parser.add_argument(
        "--torch-threads", type=int, default=1, help="torch threads for both PPO implementations"
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    shm = args.shm == "on"

    from bench import (
        actor_speed,
        ingest,
        learner_costs,
        netns_bus,
        ppo_wallclock,
        product_path,
        q_table_deltas,
        ray_stack,
        weights_broadcast,
    )

    command = shlex.join(getattr(sys, "orig_argv", [sys.executable, *sys.argv]))
    started = time.monotonic()
    results: dict[str, Any] = {
        "command": command,
        "cwd": os.getcwd(),
        "quick": args.quick,
        "machine": machine_info(shm),
        "benchmarks": {},
        "durations_s": {},
    }

    def timed(name: str, fn: Any, **kwargs: Any) -> None:
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        results["benchmarks"][name] = fn(**kwargs)
        results["durations_s"][name] = time.monotonic() - t0
        print(
            f"[bench] {name} done in {results['durations_s'][name]:.1f} s",
            file=sys.stderr,
            flush=True,
        )

    if "ingest" in args.only:
        timed("ingest", ingest.run, quick=args.quick, shm=shm)
    if "weights" in args.only:
        publishes = 50 if args.quick else 200  # p99 of 200 is their second largest
        for actors in (2,) if args.quick else (2, 4):
            for raw in (False, True):  # raw zenoh's round trip of the same bytes, same run
                name = f"weights{'_raw' if raw else ''}_{actors}_actors"
                timed(name, weights_broadcast.run, actors=actors, shm=shm, raw=raw,
                      publishes=publishes)  # fmt: skip
    if "ppo" in args.only:
        timed("ppo", ppo_wallclock.run, quick=args.quick, torch_threads=args.torch_threads)
    if "product_path" in args.only:
        timed("product_path", product_path.run, quick=args.quick)
    if "actor_speed" in args.only:
        timed("actor_speed", actor_speed.run, quick=args.quick)
    if "learner_costs" in args.only:
        timed("learner_costs", learner_costs.run, quick=args.quick)
    for key, bench in ENV_BENCHMARKS.items():
        if key in args.only:
            timed(
                key,
                env_one_core,
                seconds=bench.quick_seconds if args.quick else bench.seconds,
                env_id=bench.env_id,
                target=bench.target,
                profile=bench.profile,
            )
    if "q_table_deltas" in args.only:
        timed("q_table_deltas", q_table_deltas.run, episodes=50 if args.quick else 300)
    if "tetherball_sim" in args.only:
        timed("tetherball_sim", tetherball_one_core, seconds=3.0 if args.quick else 30.0)
    if "netns_bus" in args.only:
        timed("netns_bus", netns_bus.run, quick=args.quick)
    if "ray_stack" in args.only:
        timed("ray_stack", ray_stack.run, quick=args.quick)
    results["duration_s"] = time.monotonic() - started
    results["machine"]["load_average_at_end"] = list(os.getloadavg())

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(_jsonable(results), indent=2, sort_keys=True) + "\n")
    print(format_table(table_rows(results)))
    print(
        f"\nwrote {args.out} ({command}; {results['duration_s']:.0f} s; "
        f"shm {'on' if shm else 'off'}; {results['machine']['cpu_model']}, "
        f"{results['machine']['cores']} cores)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
