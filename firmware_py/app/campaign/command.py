"""`tt1d campaign`: many seeded homing runs on Dask, resumable, with catchment maps.

    tt1d campaign config/campaigns/ci-room.yaml --out runs/ci-room
    tt1d campaign paper-catchment --out runs/catchment --workers 2     # a bundled campaign
    tt1d campaign my.yaml --out DIR --scheduler tcp://10.0.0.5:8786 --json

SPEC (docs/campaigns.md) is the product poses x noise x wrong matches x landmarks x
dropout x seeds; each run is the closed loop of `tt1d simulate` (same arguments and seed,
same result bit for bit; ``transport: hil``: one `tt1d hil` run each). Without
--scheduler the runs go to a local Dask cluster of worker processes (--workers, default
one per core), with it to that cluster.

DIR receives campaign.json and spec.yaml (the resolved spec), runs/<key>.json (each run
as soon as it finishes), results.parquet (one row per run), summary.json,
catchment.png, errors.png, for a pose grid success_phi_<deg>.png, and simulate.yaml (the
`tt1d simulate --config` that repeats any run; the failed runs are listed with their
command). The same command again executes only the missing runs; another spec for the
same DIR is refused unless --force (runs whose settings did not change are kept).

Progress on stderr (a bar on a terminal), then one summary line per group on stdout
(--json: the summary as one JSON object). Exit code 0: every run succeeded; 1: a run
failed or produced no result (listed); 2: bad spec or usage; 130 / 143: interrupted by
SIGINT / SIGTERM (finished runs are kept).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager

import yaml

from firmware_py.app.campaign.engine import Job, dask_client, run_jobs, worker_count
from firmware_py.app.campaign.execute import run_task
from firmware_py.app.campaign.progress import Progress
from firmware_py.app.campaign.reproduce import simulate_command, simulate_config
from firmware_py.app.campaign.spec import SpecError, bundled_campaigns, expand, load_spec
from firmware_py.app.campaign.store import CampaignDir, write_atomic
from firmware_py.app.campaign.summary import summarise, text_lines
from firmware_py.app.output_paths import check_output_dir
from firmware_py.app.usage import UsageError
from hil_sim.cli_args import count

#: The `tt1d simulate` configuration in DIR (offline transport).
SIMULATE_CONFIG = "simulate.yaml"


class Interrupted(KeyboardInterrupt):
    """SIGTERM (or SIGINT) asked the campaign to stop; ``signum``: which."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


@contextmanager
def stop_on_sigterm():
    """SIGTERM raises `Interrupted` in the main thread while inside."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, _frame):
        raise Interrupted(signum)

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def register(subparsers) -> None:
    p = subparsers.add_parser("campaign", help="many seeded homing runs on Dask (resumable)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", metavar="SPEC", help="campaign YAML file, or the name of a "
                   f"bundled campaign ({', '.join(bundled_campaigns())})")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing Dask scheduler, tcp://HOST:PORT (default: a local cluster)")
    p.add_argument("--workers", type=count, metavar="N",
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--force", action="store_true",
                   help="replace the spec of an existing DIR (unchanged runs are kept)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=campaign_main)


def _fail(message: str) -> int:
    print(f"tt1d campaign: {message}", file=sys.stderr)
    return 2


def campaign_main(args, clock: Callable[[], float] = time.monotonic) -> int:
    """The command; returns the exit code."""
    try:
        spec = load_spec(args.spec)
    except SpecError as exc:
        print(str(exc), file=sys.stderr)
        n = len(exc.problems)
        return _fail(f"{exc.source}: {n} problem{'s' if n != 1 else ''}")
    if args.scheduler and args.workers:
        return _fail("--workers sizes the local cluster; with --scheduler the cluster has "
                     "its own workers")
    runs = expand(spec)
    settings = spec.settings()
    keys = [r.key(settings) for r in runs]
    store = CampaignDir(args.out)
    try:
        check_output_dir(args.out, "--out")
        store.prepare(spec, args.force)
    except UsageError as exc:
        return _fail(str(exc))
    config_path = store.root / SIMULATE_CONFIG
    if spec.transport == "offline":
        write_atomic(config_path, yaml.safe_dump(simulate_config(settings),
                                                 sort_keys=False).encode("utf-8"))
    rows, unreadable = store.load(keys)
    for path in unreadable:
        print(f"tt1d campaign: {path}: unreadable, the run executes again", file=sys.stderr)
    first: dict[str, int] = {}
    for i, key in enumerate(keys):
        first.setdefault(key, i)
    jobs = [Job(key, i, runs[i].as_dict()) for key, i in first.items() if key not in rows]
    lost: list[dict] = []
    interrupted = None
    workers = None
    t0 = clock()
    if jobs:
        progress = Progress(len(jobs), spec.name, clock)

        def on_row(job: Job, row: dict) -> None:
            store.save(row)
            rows[job.key] = row
            progress.update(bool(row["success"]))

        def on_lost(job: Job, reason: str) -> None:
            lost.append({"run": job.run, "key": job.key, "reason": reason})

        try:
            with stop_on_sigterm(), dask_client(args.scheduler, args.workers) as client:
                try:
                    run_jobs(client, run_task, settings, jobs, on_row, on_lost)
                finally:
                    workers = worker_count(client)
        except KeyboardInterrupt as exc:
            interrupted = getattr(exc, "signum", signal.SIGINT)
        except UsageError as exc:
            return _fail(str(exc))
        finally:
            progress.close()
    wall_s = clock() - t0
    executed = sum(1 for j in jobs if j.key in rows)
    ordered = [{**rows[key], "run": i} for i, key in enumerate(keys) if key in rows]
    store.write_results(ordered)
    summary = summarise(spec, len(keys), ordered, executed=executed, lost=lost, wall_s=wall_s,
                        workers=workers,
                        interrupted=signal.Signals(interrupted).name if interrupted else None)
    store.write_summary(summary)
    if ordered and interrupted is None:
        from firmware_py.app.campaign.figures import write_figures
        write_figures(store.root, spec, ordered)
    if args.json:
        print(json.dumps(summary), flush=True)
    else:
        reproduce = ((lambda f: simulate_command(f, str(config_path)))
                     if spec.transport == "offline" else None)
        print("\n".join(text_lines(summary, reproduce)), flush=True)
    if interrupted is not None:
        return 128 + int(interrupted)
    return 0 if summary["runs_succeeded"] == len(keys) else 1
