"""``dam-live bench``: speed and latency figures, printed (never asserted)."""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["register"]

_DESCRIPTION = """\
Measure dam_live on this machine and print the figures.

Core figures (52-channel model at the top level, the embedded default
model under "default_model"): offline synthesis frames/s and the NumPy
reference's on the same clip; per-frame latency through the streaming API
(p50, p99, microseconds); stream-frames/s of the many-streams kernel and
how many 60 fps streams one core sustains; process start to first frame
with a cold and a warm numba cache. Optional groups: --train (training time
on the shared GRID data, skipped if absent: DAM with two recipes, and
Cohen-Massaro's fit beside the first, on the same utterances) and --live
(loopback latency, jitter and streams through real sockets) and --listen
(dam-live listen's sound-to-mouth latency on GRID audio played in real
time, beside the volume lip flap's) and --attack (a good client's largest
frame gap and lost words while other clients flood, nest and squat,
beside the same client with no attack) and --soak SECONDS (a long run at
--soak-streams speaking streams with VMC and WebSocket output: frames per
second per minute, lost utterances, memory growth) and --workers N (the
largest count of speaking streams that dam-live serve --workers N keeps up
with, VMC and WebSocket output, beside one process measured in the same
run, and their ratio).
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="measure speed and latency and print the figures",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true", help="shorter runs (a few seconds in all)")
    parser.add_argument("--train", action="store_true", help="also time training on ../shared/data/grid-s1")
    parser.add_argument("--live", action="store_true", help="also run the loopback transport benchmarks")
    parser.add_argument(
        "--attack", action="store_true",
        help="also measure a good client's frame gaps and lost words while others attack a dam-live serve",
    )
    parser.add_argument(
        "--listen", action="store_true",
        help="also measure dam-live listen's sound-to-mouth latency (GRID audio played in real time)",
    )
    parser.add_argument(
        "--soak", type=float, metavar="SECONDS",
        help="also run a soak of this many seconds (the issue's: 3600) and report fps per minute, lost "
        "utterances and RSS growth after the first minute",
    )
    parser.add_argument("--soak-streams", type=int, default=1000, metavar="N",
                        help="speaking streams of the soak (default: 1000)")
    parser.add_argument("--soak-interval", type=float, default=60.0, metavar="SECONDS",
                        help="seconds per reported interval of the soak (default: 60)")
    parser.add_argument(
        "--workers", type=int, metavar="N",
        help="also measure the streams dam-live serve --workers N sustains beside one process (N >= 2)",
    )
    parser.add_argument("--data", metavar="DIR", help="training data folder for --train")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from ..bench.core import run_core_benchmarks

    progress = (lambda message: print(f"bench: {message} ...", file=sys.stderr, flush=True))
    results = run_core_benchmarks(quick=args.quick, progress=progress)
    if args.train:
        progress("training speed (dam-live train defaults, then Cohen-Massaro)")
        results["training"] = _training(args, "cli")
        progress("training speed (the default model's recipe)")
        results["training_default_model"] = _training(args, "default_model")
        fast, shipped = results["training"], results["training_default_model"]
        if "fit_seconds" in fast and "fit_seconds" in shipped:
            results["training_default_model"]["fit_time_ratio_to_cli_defaults"] = round(
                shipped["fit_seconds"] / fast["fit_seconds"], 2
            )
    if args.live:
        progress("live transports over loopback")
        results["live"] = _live(args)
    if args.listen:
        progress("dam-live listen, sound to mouth")
        results["listen"] = _listen(args)
    if args.attack:
        progress("a good client under attack")
        from ..bench.attack import measure_attacks

        results["attack"] = measure_attacks(quick=args.quick, progress=progress)
    if args.soak is not None:
        progress(f"soak: {args.soak_streams} streams for {args.soak:g} s")
        from ..bench.soak import run_soak

        results["soak"] = run_soak(args.soak, streams=args.soak_streams, interval=args.soak_interval,
                                   progress=progress)
    if args.workers is not None:
        progress(f"serve --workers {args.workers} beside one process")
        from ..bench.workers import run_workers_benchmark

        results["workers"] = run_workers_benchmark(workers=args.workers, quick=args.quick, progress=progress)
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        _print_table(results)
    return 0


def _training(args: argparse.Namespace, recipe: str) -> dict:
    try:
        from ..bench.train import measure_training_speed
    except ImportError as error:
        return {"skipped": f"training benchmark not available ({error})"}
    # Cohen-Massaro once, beside the dam-live train defaults' fit (same run, same utterances).
    return measure_training_speed(data=args.data, quick=args.quick, recipe=recipe, cohen_massaro=recipe == "cli")


def _live(args: argparse.Namespace) -> dict:
    try:
        from ..bench.live import run_live_benchmarks
    except ImportError as error:
        return {"skipped": f"live benchmark not available ({error})"}
    return run_live_benchmarks(quick=args.quick)


def _listen(args: argparse.Namespace) -> dict:
    from ..errors import BenchmarkError

    try:
        from ..bench.listen import measure_listen_latency

        return measure_listen_latency(data=args.data, quick=args.quick)
    except (ImportError, BenchmarkError) as error:
        return {"skipped": f"listen benchmark not available ({error})"}


def _print_table(results: dict, indent: str = "") -> None:
    for key, value in results.items():
        if isinstance(value, dict):
            print(f"{indent}{key}:")
            _print_table(value, indent + "  ")
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for i, entry in enumerate(value, 1):  # e.g. the soak's intervals
                print(f"{indent}{key} {i}:")
                _print_table(entry, indent + "  ")
        elif isinstance(value, float):
            print(f"{indent}{key:48s} {value:,.6g}")
        else:
            print(f"{indent}{key:48s} {value}")
