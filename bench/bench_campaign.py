"""Campaign throughput: ``companion campaign`` on the default world with 1 and 2 workers.

Figures per worker count, each campaign the command as a user runs it, in its own process (a
fresh fork server, nothing warm but the numba cache on disk): flights per second over the
campaign (``flights_per_s`` of ``campaign.json``: box flights of every mode per second from the
campaign's start; the no-box runs, perception, plan synthesis and worker start-up included;
goals on this 2-core machine with the default two workers: >= 20 with the plans already cached,
>= 30 on a first campaign, every plan synthesised)
and the command's wall time (interpreter start, imports and the report included, figures off),
with an empty plan cache (every plan synthesised) and with
the previous run's plans in the cache (``lab.plan_cache``), alternating; the simulated runs per
second while flying; and the scaling figure proper: the same prepared tasks (perception done
beforehand) flown on warm workers, runs per second. Also the single in-process flight's wall
time (16 s of flight, conventional DOB, one process), with the compiled loop
(``lab.compiled_loop``) and every step in Python, alternating, and their ratio.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from pathlib import Path

from bench.common import Row

BENCH = "campaign"


def run(quick: bool) -> list[Row]:
    """Measure the figures listed in the module docstring."""
    from lab.inprocess import simulate_payload_hover

    rows: list[Row] = []
    simulate_payload_hover(duration_s=0.1)
    walls: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(3 if quick else 7):  # alternating, so both see the same machine
        for compiled in (True, False):
            t0 = time.perf_counter()
            simulate_payload_hover(duration_s=16.0, t_grasp_s=3.5, t_release_s=13.5, compiled=compiled)
            walls[compiled].append(time.perf_counter() - t0)
    fast, slow = statistics.median(walls[True]), statistics.median(walls[False])
    rows.append(Row(BENCH, "one in-process flight, 16 s, cdob (median)", 1000.0 * fast, "ms"))
    rows.append(Row(BENCH, "  the same flight, every step in Python (median)", 1000.0 * slow, "ms"))
    rows.append(Row(BENCH, "  compiled loop speed-up (ratio of medians)", slow / fast, "x"))
    n = 10 if quick else 40
    with tempfile.TemporaryDirectory() as cache:
        # cold: every plan synthesised (an empty plan cache); warm: the plans read from that cache
        runs: dict[tuple[int, str], list[tuple[dict, float]]] = {}
        for _ in range(1 if quick else 2):
            for workers, state in ((1, "cold"), (1, "warm"), (2, "cold"), (2, "warm")):
                if state == "cold":
                    shutil.rmtree(Path(cache) / "plans", ignore_errors=True)
                runs.setdefault((workers, state), []).append(_command(n, workers, Path(cache) / "plans"))
        for (workers, state), got in runs.items():
            fps = statistics.median(doc["flights_per_s"] for doc, _ in got)
            label = f"{workers} worker(s), {state} plan cache"
            # The goals are the command as a user runs it: one worker per core (2 here), with the
            # plans it cached before (>= 20) and on a first campaign, every plan synthesised (>= 30);
            # 1 worker is context.
            target = {"warm": 20.0, "cold": 30.0}[state] if workers == 2 else None
            rows.append(Row(BENCH, f"campaign n={n} cdob,idob, {label}: flights/s overall", fps, "1/s",
                            f">= {target:g}" if target else "", fps >= target if target else None))
            rows.append(Row(BENCH, f"  {label}: the command's wall time", statistics.median(w for _, w in got), "s"))
            rows.append(Row(BENCH, f"  {label}: simulated runs/s while flying", statistics.median(
                doc["timing"]["simulated_runs_per_s_while_flying"] for doc, _ in got), "1/s"))
            rows.append(Row(BENCH, f"  {label}: perception + plans ({got[0][0]['timing']['plans_synthesised']} "
                                   "synthesised)", statistics.median(
                                       doc["timing"]["perception_and_plans_s"] for doc, _ in got), "s"))
        for workers in (1, 2):
            pairs = [cold[0]["flights_per_s"] / warm[0]["flights_per_s"]
                     for cold, warm in zip(runs[(workers, "cold")], runs[(workers, "warm")])]
            rows.append(Row(BENCH, f"  {workers} worker(s): empty cache / cached, flights/s (median of adjacent pairs)",
                            statistics.median(pairs), "x"))
    rows += _scaling(n)
    return rows


def _command(n: int, workers: int, plan_cache: Path) -> tuple[dict, float]:
    """``companion campaign --n n --workers W`` in its own process: (campaign.json, wall time s)."""
    import json
    import subprocess
    import sys

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "companion.cli", "campaign", "--out", tmp, "--n", str(n), "--seed", "1",
                        "--modes", "cdob,idob", "--workers", str(workers), "--plan-cache", str(plan_cache),
                        "--no-progress", "--no-figures"], check=True, capture_output=True, timeout=1800)
        wall = time.perf_counter() - t0
        return json.loads((Path(tmp) / "campaign.json").read_text()), wall


def _scaling(n: int) -> list[Row]:
    """Runs per second flying the same prepared tasks on 1 and 2 warm workers (no perception)."""
    from lab.campaign import CampaignSettings, _Perception, _tasks, feedback_mode, fly_sample, warm_worker
    from lab.engines import make_engine
    from lab.world import load_world

    settings = CampaignSettings(out_dir=Path(tempfile.gettempdir()), n=n, seed=1, modes=("cdob", "idob"),
                                progress=False, figures=False)
    tasks = [args for _, _, args in _tasks(settings, load_world(None), _Perception(settings), None)]
    runs = n * (len(settings.modes) + len({feedback_mode(m) for m in settings.modes}))
    rates: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(3):  # alternating: the scaling is the median of adjacent pairs' ratios
        for workers in (1, 2):
            engine = make_engine("local", workers)
            try:
                engine.warm(warm_worker)
                list(engine.run_tasks(warm_worker_task, [() for _ in range(2 * workers)]))
                t0 = time.perf_counter()
                list(engine.run_tasks(fly_sample, tasks))
                rates[workers].append(runs / (time.perf_counter() - t0))
            finally:
                engine.shutdown()
    rows = [Row(BENCH, f"prepared tasks, {w} warm worker(s): runs/s (median)", statistics.median(r), "1/s")
            for w, r in rates.items()]
    rows.append(Row(BENCH, "scaling 1 -> 2 workers (median ratio of pairs)",
                    statistics.median(b / a for a, b in zip(rates[1], rates[2])), "x", "near 2"))
    rows.append(Row(BENCH, "  the machine's own: 2 independent processes against 1", _machine_scaling(), "x"))
    return rows


def _machine_scaling(flights: int = 20) -> float:
    """Throughput of two independent processes each flying ``flights`` 16 s cdob flights, over one
    process alone (alternating, median of 3): the ceiling the engine's scaling is measured against."""
    import subprocess
    import sys

    code = ("import time; from lab.inprocess import simulate_payload_hover as f; f(duration_s=0.1); "
            "import sys; sys.stdout.write('go\\n'); sys.stdout.flush(); sys.stdin.readline(); t = time.perf_counter(); "
            f"[f(duration_s=16.0, t_grasp_s=3.5, t_release_s=13.5) for _ in range({flights})]; "
            "print(time.perf_counter() - t)")

    def fly(k: int) -> float:
        procs = [subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                 for _ in range(k)]
        for proc in procs:  # every process loaded before any starts flying
            proc.stdout.readline()
        for proc in procs:
            proc.stdin.write("\n")
            proc.stdin.flush()
        return max(float(proc.communicate(timeout=600)[0]) for proc in procs)

    ratios = []
    for _ in range(3):
        one, two = fly(1), fly(2)
        ratios.append(2.0 * one / two)
    return statistics.median(ratios)


def warm_worker_task() -> None:
    """A no-op task (waits until every worker is up)."""
    time.sleep(0.2)
