"""Campaign throughput: ``companion campaign`` on the default world with 1 and 2 workers.

Figures per worker count: flights per second over the whole run (box flights of every mode per
wall second; the no-box runs, perception, plan synthesis and worker start-up included, goal
>= 20 on this 2-core machine), with an empty plan cache (every plan synthesised) and, on 2
workers, with the previous run's plans in the cache (``lab.plan_cache``); the simulated runs
per second while flying (box and no-box flights per second of the task phase, which overlaps
perception and plans since the tasks are streamed); and the scaling figure proper: the same
prepared tasks (perception done beforehand) flown on warm workers, runs per second. Also the
single in-process flight's wall time (16 s of flight, conventional DOB, one process), with the
compiled loop (``lab.compiled_loop``) and every step in Python, alternating, and their ratio.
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
    from lab.campaign import CampaignSettings, run_campaign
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
        for workers, state in ((1, "cold"), (2, "cold"), (2, "warm")):
            if state == "cold":
                shutil.rmtree(Path(cache) / "plans", ignore_errors=True)
            with tempfile.TemporaryDirectory() as tmp:
                doc = run_campaign(CampaignSettings(out_dir=Path(tmp), n=n, seed=1, modes=("cdob", "idob"),
                                                    workers=workers, progress=False, figures=False,
                                                    plan_cache_dir=Path(cache) / "plans"))
            fps = doc["flights_per_s"]
            label = f"{workers} worker(s), {state} plan cache"
            rows.append(Row(BENCH, f"campaign n={n} cdob,idob, {label}: flights/s overall", fps, "1/s",
                            ">= 20", fps >= 20.0))
            rows.append(Row(BENCH, f"  {label}: simulated runs/s while flying",
                            doc["timing"]["simulated_runs_per_s_while_flying"], "1/s"))
            rows.append(Row(BENCH, f"  {label}: perception + plans ({doc['timing']['plans_synthesised']} synthesised)",
                            doc["timing"]["perception_and_plans_s"], "s"))
    rows += _scaling(n)
    return rows


def _scaling(n: int) -> list[Row]:
    """Runs per second flying the same prepared tasks on 1 and 2 warm workers (no perception)."""
    from lab.campaign import CampaignSettings, _Perception, _tasks, feedback_mode, fly_sample, warm_worker
    from lab.engines import make_engine
    from lab.world import load_world

    settings = CampaignSettings(out_dir=Path(tempfile.gettempdir()), n=n, seed=1, modes=("cdob", "idob"),
                                progress=False, figures=False)
    tasks = [args for _, _, args in _tasks(settings, load_world(None), _Perception(settings), None)]
    runs = n * (len(settings.modes) + len({feedback_mode(m) for m in settings.modes}))
    rows, rate1 = [], None
    for workers in (1, 2):
        engine = make_engine("local", workers)
        try:
            engine.warm(warm_worker)
            list(engine.run_tasks(warm_worker_task, [() for _ in range(2 * workers)]))
            t0 = time.perf_counter()
            list(engine.run_tasks(fly_sample, tasks))
            rate = runs / (time.perf_counter() - t0)
        finally:
            engine.shutdown()
        rate1 = rate1 or rate
        rows.append(Row(BENCH, f"prepared tasks, {workers} warm worker(s): runs/s", rate, "1/s"))
    rows.append(Row(BENCH, "scaling 1 -> 2 workers", rate / rate1, "x", "near 2"))
    return rows


def warm_worker_task() -> None:
    """A no-op task (waits until every worker is up)."""
    time.sleep(0.2)
