"""``fjr sweep``: the command line of campaigns (docs/campaigns.md)."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

SWEEP_EPILOG = """exit codes: 0 every point passed; 9 a point failed its [expect] bounds or did not
complete (failed, timeout, crashed, error: campaign.parquet says which, and why); 2 a bad campaign
(nothing started); 130 interrupted (SIGINT), 143 terminated (SIGTERM): the table holds every point
that finished, --resume runs the rest."""


def register(subparsers: argparse._SubParsersAction) -> None:
    sweep = subparsers.add_parser(
        "sweep",
        help="run a campaign: one scenario over axes of --set values, samples and seeds, on Dask",
        description="Run CAMPAIGN.toml's points (each a scenario with --set assignments, run as fjr run "
        "runs it, in its own process) on an embedded Dask cluster or the one at --scheduler, into "
        "DIR/campaign.parquet (one row per point), DIR/campaign.json and plots.",
        epilog=SWEEP_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sweep.add_argument(
        "campaign",
        nargs="?",
        help="campaign TOML file, or the name of a shipped one (loss-tolerance, plant-tolerance, "
        "ci-matrix; docs/campaigns.md)",
    )
    sweep.add_argument("--out", metavar="DIR", help="campaign folder (default: runs/campaigns/<file name>)")
    sweep.add_argument(
        "--workers", type=int, metavar="N", help="embedded cluster: worker processes (default: one per core)"
    )
    sweep.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on the Dask cluster at ADDRESS (tcp://HOST:8786) instead of an embedded one; "
        "DASK_SCHEDULER_ADDRESS does the same",
    )
    sweep.add_argument(
        "--resume", action="store_true", help="run only the points missing from DIR/campaign.parquet"
    )
    sweep.add_argument(
        "--keep",
        choices=("failures", "all", "none"),
        default="failures",
        help="which points' run folders to keep in DIR/runs/<point id> (default: failures)",
    )
    sweep.add_argument("--junit", metavar="FILE", help="write one JUnit test case per point")
    sweep.add_argument(
        "--figure",
        metavar="COLUMN",
        help="the column the plots show (default: the worst joint's tracking.rms_error_rad)",
    )
    sweep.add_argument(
        "--report",
        metavar="DIR",
        help="redraw DIR's plots (and --junit) from DIR/campaign.parquet alone; runs nothing",
    )
    sweep.add_argument("--no-progress", action="store_true", help="no progress bar")
    sweep.set_defaults(handler=_cmd_sweep)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from bridge.campaign.spec import CampaignError

    if args.report:
        from bridge.campaign.report import write_report

        folder = Path(args.report)
        written = write_report(folder, figure=args.figure, junit=Path(args.junit) if args.junit else None)
        for path in written:
            print(path)
        return 0
    if not args.campaign:
        raise CampaignError("fjr sweep: expected CAMPAIGN.toml (or --report DIR)")
    from bridge.run import StopRequests

    # A Ctrl-C or SIGTERM is a stop request: no new points, the running ones stopped, the table
    # flushed (bridge.campaign.engine), never a KeyboardInterrupt that leaves workers running.
    with StopRequests().installed(for_a_command=True) as stops:
        return _sweep(args, stops)


def _sweep(args: argparse.Namespace, stops: object) -> int:
    from bridge.campaign.engine import sweep
    from bridge.campaign.plan import plan_campaign
    from bridge.campaign.report import write_report
    from bridge.campaign.spec import load_campaign

    campaign = load_campaign(args.campaign)
    plan = plan_campaign(campaign)  # every point validated, every plant checked: nothing started yet
    out_dir = Path(args.out) if args.out else Path("runs") / "campaigns" / Path(args.campaign).stem
    outcome = sweep(
        plan,
        out_dir,
        workers=args.workers,
        scheduler=args.scheduler,
        resume=args.resume,
        keep=args.keep,
        show_progress=not args.no_progress,
        stops=stops,  # type: ignore[arg-type]
    )
    if outcome.by_verdict:
        junit = Path(args.junit) if args.junit else None
        stopped = outcome.exit_code >= 130  # the plots can wait for --report
        for path in write_report(out_dir, figure=args.figure, junit=junit, skip_plots=stopped):
            print(path)
    print(out_dir / "campaign.parquet")
    stream = sys.stdout if outcome.exit_code == 0 else sys.stderr
    code = f" (exit {outcome.exit_code})" if outcome.exit_code else ""
    print(f"fjr sweep: {outcome.message}{code}", file=stream)
    if outcome.exit_code >= 130:
        _exit_now(outcome.exit_code)
    return outcome.exit_code


def _exit_now(code: int) -> None:
    """After a stop, with the table and campaign.json written: end every process left below this
    one and exit at once. Python's own shutdown would close a half-stopped embedded cluster again
    (Dask's atexit hook, multiprocessing joining its workers) and could wait far longer than a
    user's Ctrl-C should (measured on fresh clones: over 60 s)."""
    import os

    import psutil

    sys.stdout.flush()
    sys.stderr.flush()
    children = psutil.Process().children(recursive=True)
    for child in children:
        with contextlib.suppress(psutil.Error):
            child.kill()
    psutil.wait_procs(children, timeout=5)
    os._exit(code)
