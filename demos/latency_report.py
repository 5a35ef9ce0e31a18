#!/usr/bin/env python3
"""The latency benchmark, headless, as CI would run it: a small report with a plot.

Measures and writes, into --out (default out/latency-report/):

  report.json   every figure
  report.md     the figures as tables, linking the plot
  latency.png   latency percentiles (matplotlib, Agg: no display needed)

What is measured:

  per-frame latency   the time StreamingEvaluator.frame takes for each 60 fps
                      frame of live-like speech (phonemes pushed lookahead
                      early), for a 52-channel ARKit model and the embedded
                      default model: the full percentile curve.
  core benchmarks     dam_live.bench.core.run_core_benchmarks (offline synthesis,
                      streaming p50/p99, many streams, first frame), unless
                      --smoke.
  live benchmarks     dam_live.bench.live.run_live_benchmarks over loopback
                      (phoneme-to-frame latency through a real WebSocket
                      server, tick lateness, frame-interval jitter, streams
                      sustained), when that module is present and not --no-live.

Figures depend on the machine and its load; nothing is asserted. --quick
is the CI setting; --smoke is shorter still (seconds; for the test suite).

examples:
  python demos/latency_report.py --quick
  python demos/latency_report.py --out /tmp/latency
  python demos/latency_report.py --smoke --no-live
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))
# dam_live (numba) and matplotlib are imported in the functions that use
# them, so that --help answers at once.

#: Percentiles of the per-frame latency curve (100 = the maximum).
PERCENTILES = (50.0, 75.0, 90.0, 95.0, 99.0, 99.9, 100.0)


def frame_latency_distribution(model, *, seconds: float, fps: float = 60.0, lookahead: float = 0.1) -> dict:
    """Per-frame latency of the streaming API, as percentiles in microseconds
    (the frames of :func:`dam_live.bench.core.frame_latencies`)."""
    import numpy as np

    from dam_live.bench.core import frame_latencies

    us = frame_latencies(model, seconds=seconds, fps=fps, lookahead=lookahead)
    return {
        "frames": int(us.size),
        "channels": int(model.n_channels),
        "percentiles_us": {f"p{p:g}": float(np.percentile(us, p)) for p in PERCENTILES},
        "mean_us": float(us.mean()),
    }


def run(args: argparse.Namespace) -> dict:
    from dam_live.bench.core import run_core_benchmarks, synthetic_model
    from dam_live.model import load_default_model

    say = (lambda message: print(f"latency_report: {message} ...", file=sys.stderr, flush=True))
    seconds = 5.0 if args.smoke else (20.0 if args.quick else 60.0)
    report: dict = {
        "mode": "smoke" if args.smoke else ("quick" if args.quick else "full"),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "processor": platform.machine(),
        },
        "generated": time.strftime("%Y-%m-%d %H:%M:%S %z"),
    }
    say(f"per-frame latency ({seconds:g} s of frames per model)")
    report["frame_latency"] = {
        "52-channel ARKit model": frame_latency_distribution(synthetic_model(n_channels=52), seconds=seconds),
        "default model": frame_latency_distribution(load_default_model(), seconds=seconds),
    }
    if not args.smoke:
        report["core"] = run_core_benchmarks(quick=args.quick, progress=say)
    if not args.no_live:
        try:
            from dam_live.bench.live import run_live_benchmarks
        except ImportError as error:
            report["live"] = {"skipped": f"dam_live.bench.live is not available ({error})"}
        else:
            say("live transports over loopback")
            if args.smoke:
                report["live"] = run_live_benchmarks(
                    quick=True, duration_s=1.0, latency_samples=5, stream_trial_s=0.5, max_streams=8, progress=say
                )
            else:
                report["live"] = run_live_benchmarks(quick=args.quick, progress=say)
    return report


_BAR_KEYS = ("p1", "p50", "p99", "max", "max_abs")


def _live_bars(live: dict, path: str = "") -> list[tuple[str, dict[str, float]]]:
    """(label, {percentile: ms}) for every group of live figures that has percentiles.

    The live benchmark reports milliseconds in nested groups such as
    ``latency_ms.added_beyond_lookahead`` ({n, p50, p99, max, mean}) and
    ``jitter.ws_interval_error_ms`` ({..., p1, p99, max_abs}).
    """
    groups = []
    values = {k: float(v) for k, v in live.items() if k in _BAR_KEYS and isinstance(v, (int, float))}
    if values and path:
        groups.append((path.replace("_ms", "").replace("_", " ").replace(".", ": "), values))
    for key, item in live.items():
        if isinstance(item, dict) and key != "machine":
            groups.extend(_live_bars(item, f"{path}.{key}" if path else key))
    return groups


def plot(report: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    live_groups = _live_bars(report.get("live") or {})
    columns = 2 if live_groups else 1
    figure, axes = plt.subplots(1, columns, figsize=(6.5 * columns, 4.8), squeeze=False)
    ax = axes[0][0]
    for label, figures in report["frame_latency"].items():
        values = figures["percentiles_us"]
        ax.plot(range(len(values)), list(values.values()), marker="o", label=f"{label} ({figures['channels']} ch)")
    ax.set_xticks(range(len(PERCENTILES)), [("max" if p == 100 else f"p{p:g}") for p in PERCENTILES])
    ax.set_yscale("log")
    ax.set_ylabel("microseconds per frame")
    ax.set_title("Streaming evaluation, per 60 fps frame")
    ax.grid(True, which="both", alpha=0.3)
    ax.axhline(1e6 / 60, color="tab:red", linestyle="--", linewidth=1)
    ax.text(0, 1e6 / 60 * 0.8, "one 60 fps frame period", color="tab:red", fontsize=8, va="top")
    ax.legend(fontsize=8)
    if live_groups:
        ax = axes[0][1]
        width = 0.8 / len({k for _, g in live_groups for k in g})
        keys = sorted({k for _, g in live_groups for k in g}, key=_BAR_KEYS.index)
        for j, key in enumerate(keys):
            xs = [i + (j - (len(keys) - 1) / 2) * width for i in range(len(live_groups))]
            ys = [g.get(key, 0.0) for _, g in live_groups]
            ax.bar(xs, ys, width, label=key)
        ax.set_xticks(range(len(live_groups)), [label for label, _ in live_groups], rotation=25, ha="right",
                      fontsize=7)
        ax.set_ylabel("milliseconds")
        lookahead = (report.get("live") or {}).get("lookahead_s")
        ax.set_title("Live server over loopback" + (f" (lookahead {lookahead * 1e3:g} ms)" if lookahead else ""))
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=8)
    figure.suptitle(f"dam_live latency ({report['mode']} run, {report['machine']['cpus']} CPUs)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def _flatten(value, prefix: str = "") -> list[tuple[str, object]]:
    if isinstance(value, dict):
        rows = []
        for key, item in value.items():
            rows.extend(_flatten(item, f"{prefix}{key}." if not isinstance(item, dict) else f"{prefix}{key}."))
        return rows
    if isinstance(value, list):
        return [(prefix.rstrip("."), f"{len(value)} entries")]
    return [(prefix.rstrip("."), value)]


def _cell(value: object) -> str:
    if isinstance(value, float):
        return f"{value:,.4g}"
    return str(value)


def markdown(report: dict, png_name: str) -> str:
    lines = [
        "# dam_live latency report",
        "",
        f"{report['mode']} run, {report['generated']}; {report['machine']['cpus']} CPUs, "
        f"{report['machine']['platform']}, Python {report['machine']['python']}. "
        "Figures depend on the machine and its load.",
        "",
        f"![latency percentiles]({png_name})",
        "",
        "## Per-frame streaming latency (microseconds)",
        "",
        "| model | channels | frames | " + " | ".join("max" if p == 100 else f"p{p:g}" for p in PERCENTILES) + " | mean |",
        "|---|---|---|" + "---|" * (len(PERCENTILES) + 1),
    ]
    for label, figures in report["frame_latency"].items():
        cells = [_cell(v) for v in figures["percentiles_us"].values()]
        lines.append(f"| {label} | {figures['channels']} | {figures['frames']} | " + " | ".join(cells)
                     + f" | {_cell(figures['mean_us'])} |")  # fmt: skip
    for title, key in (("Core benchmarks", "core"), ("Live server over loopback", "live")):
        if key in report:
            lines += ["", f"## {title}", "", "| figure | value |", "|---|---|"]
            lines += [f"| {name} | {_cell(value)} |" for name, value in _flatten(report[key])]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="latency_report.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="out/latency-report", metavar="DIR",
                        help="output folder (default out/latency-report, which git ignores)")
    parser.add_argument("--quick", action="store_true", help="shorter runs, as CI runs it (a few minutes)")
    parser.add_argument("--smoke", action="store_true",
                        help="seconds only: per-frame latency and a tiny live run, no core benchmarks")
    parser.add_argument("--no-live", action="store_true", help="skip the loopback transport benchmarks")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = run(args)
    png = plot(report, out / "latency.png")
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "report.md").write_text(markdown(report, png.name))
    print(f"latency_report: wrote {out / 'report.md'}, {out / 'report.json'} and {png}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
