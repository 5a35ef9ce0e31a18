"""``dam-live train``: fit a DAM model to captures with phone alignments."""

from __future__ import annotations

import argparse
import math
import sys

__all__ = ["register"]

_DESCRIPTION = """\
Fit a Dominated Animeme Model to recorded blend-shape curves with phone
alignments (the paper's EM-style fit: ridge least squares for the animeme
polynomials, a bounded L-BFGS search for the spans).

DATA: folders of <id>.csv (Live Link Face or time CSV) + <id>.TextGrid
(phones tier) pairs, or single files.

Every phoneme with at least --min-frames frames gets a class; the others
(unseen in the data) fall back to a similar class, listed in the output and
in the model's metadata. --holdout F leaves out the utterances of the hash
test split that 'dam-live eval' uses (a fraction F of the ids), so the model
can be scored honestly on them afterwards.

examples:
  dam-live train ../shared/data/grid-s1 --channels mouth --out model.json
  dam-live train caps/ --channels JawOpen,MouthClose,MouthPucker --form normalised --out m.json
  # the embedded default model (dam_live/models/MODEL_CARD.md has the full recipe):
  dam-live train ../shared/data/grid-s1 --channels mouth --weights channel \
      --dominance exponential --truncation 8 --holdout 0.2 --out default.json
"""


# The defaults of dam_live.train.fit.FIT_DEFAULTS, repeated here so that
# registering the command does not import numpy (tests/test_cli_train.py
# checks they agree).
DEFAULTS = {
    "order": 3, "output_form": "normalised", "ridge": 1.0, "truncation": 3.0, "duration_cap": 0.3,
    "lead": 0.0, "min_frames": 25, "max_rounds": 30, "tolerance": 1e-5, "significant_digits": 7,
    "separate_spans": True, "per_channel_spans": False, "learn_lead": False,
    "learn_weights": False, "per_channel_weights": False, "hold_ends": False, "dominance": "gaussian",
    "fix_rest": False, "power": None, "learn_power": False, "offsets": None, "taper": False,
    "duration_exponent": 1.0, "anticipation_limit": None, "carryover_limit": None, "min_duration": 0.0, "plateau": 0.0, "silence_hold": 0.0, "lead_silence": False, "pose_prior": 0.0,
    "silence_at_rest": False,
}


def register(subparsers: argparse._SubParsersAction) -> None:
    D = DEFAULTS
    parser = subparsers.add_parser(
        "train",
        help="fit a DAM model to captures with phone alignments",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("data", nargs="+", metavar="DATA", help="data folders or files")
    parser.add_argument(
        "--phones", choices=("aligned", "recognized"), default="aligned",
        help="the phones to learn from: the captures' own aligned TextGrids (default), or those pocketsphinx "
        "recognises in each <id>.wav, as dam-live listen does live (a model for audio input: it learns the "
        "mouth the recogniser's phones, mistakes included, stand for)",
    )
    parser.add_argument("--out", required=True, metavar="FILE", help="model JSON file to write")
    parser.add_argument(
        "--channels", default="mouth", metavar="SPEC",
        help="channel groups (mouth, jaw, lips, eyes, brows, all) and/or names, comma-separated "
        "(default: mouth = the jaw, mouth, cheek and tongue shapes in the data)",
    )
    parser.add_argument("--order", type=int, default=D["order"], help=f"polynomial order M (default: {D['order']})")
    parser.add_argument(
        "--form", choices=("sum", "normalised"), default=D["output_form"],
        help=f"output form (default: {D['output_form']}; the paper's words describe 'sum')",
    )
    parser.add_argument("--ridge", type=float, default=D["ridge"], help=f"ridge strength lambda (default: {D['ridge']:g})")
    parser.add_argument(
        "--pose-prior", type=float, default=D["pose_prior"], metavar="LAMBDA",
        help="hold each class's animeme (start, centre, end) near the mean recorded pose of its frames with this "
        "weight: a class that never dominates in the data stays plausible alone (default: 0)",
    )
    parser.add_argument(
        "--truncation", type=float, default=D["truncation"],
        help=f"spans beyond which an instance is ignored (default: {D['truncation']:g})",
    )
    parser.add_argument(
        "--duration-cap", type=float, default=D["duration_cap"], metavar="SECONDS",
        help=f"cap on the duration used for spans (default: {D['duration_cap']:g})",
    )
    parser.add_argument(
        "--per-channel-spans", action="store_true",
        help="fit one span per class and channel (sigma (K, C); about ten times the fit time)",
    )
    spans = parser.add_mutually_exclusive_group()
    spans.add_argument(
        "--separate-spans", dest="separate_spans", action="store_true", default=D["separate_spans"],
        help="fit carry-over spans apart from anticipation spans (sigma_after; the default)",
    )
    spans.add_argument(
        "--symmetric-spans", dest="separate_spans", action="store_false",
        help="one span for both sides, as in the paper",
    )
    parser.add_argument(
        "--weights", choices=("none", "class", "channel"), default="none",
        help="fit dominance weights (the seed's 'weighted Gaussian dominance'): one per class, or one "
        "per class and channel (about ten times the fit time); normalised form only (default: none)",
    )
    parser.add_argument(
        "--dominance", choices=("gaussian", "exponential"), default=D["dominance"],
        help="dominance shape: the paper's Gaussian, or exp(-|t - mu| / span) as Cohen-Massaro "
        "(give it --truncation 8) (default: gaussian)",
    )
    parser.add_argument(
        "--power", type=float, metavar="P",
        help="dominance shape exponent p of exp(-x**p / p): 2 is the Gaussian, 1 Cohen-Massaro's "
        "exponential (overrides --dominance)",
    )
    parser.add_argument("--learn-power", action="store_true", help="fit the shape exponent of each class")
    parser.add_argument(
        "--offsets", choices=("none", "class", "channel"), default="none",
        help="fit dominance centre offsets, per class or per class and channel (default: none)",
    )
    parser.add_argument(
        "--taper", action="store_true",
        help="every dominance reaches zero continuously at the truncation (no jumps in the output)",
    )
    parser.add_argument(
        "--duration-exponent", type=float, default=D["duration_exponent"], metavar="BETA",
        help="spans follow the capped duration to this power: 1 = DAM (default), 0 = fixed spans in "
        "seconds, as Cohen-Massaro's",
    )
    parser.add_argument(
        "--min-duration", type=float, default=D["min_duration"], metavar="SECONDS",
        help="floor of the duration in the animeme's time and the spans: shorter phonemes move the mouth no "
        "faster than this long ones (default: 0, none)",
    )
    parser.add_argument(
        "--plateau", type=float, default=D["plateau"], metavar="SECONDS",
        help="a phoneme longer than the duration cap holds its dominance's peak over up to this many "
        "seconds of its extra length (long vowels and silences; default: 0, none)",
    )
    parser.add_argument(
        "--silence-hold", type=float, default=D["silence_hold"], metavar="SECONDS",
        help="a silence plays its animeme's first half (the lips settling after speech) over this many seconds "
        "after its start and then holds its middle pose, so a long silence rests instead of stretching the "
        "data's silence gestures over its length (default: 0, normalised time over the whole silence)",
    )
    parser.add_argument(
        "--max-speed", type=float, metavar="UNITS_PER_S",
        help="limit the output's speed: no channel moves faster than this many units per second between "
        "frames (a real face cannot; the recorded GRID faces move at most about 5/s), so a fast hand-over "
        "between two phonemes does not show as a pop. Applied to the fitted model; with --validation the "
        "validation RMSE is reported with and without it (default: no limit)",
    )
    parser.add_argument(
        "--context", action="store_true",
        help="context-dependent animemes: after the fit, refit the animemes (the dominances held) once per "
        "class and group of the phoneme before it (20 groups: dam_live.train.context), each pulled toward the "
        "class's own animeme (pairs seen fewer than 20 times, and phonemes after a silence, keep the class's "
        "own); with --validation the pull is chosen on the validation utterances. A stream "
        "knows the phoneme before, so streaming still equals offline (default: one animeme per class)",
    )
    parser.add_argument(
        "--context-pulls", type=float, nargs="+", metavar="PULL",
        help="with --context, the strengths of the pull toward the class's own animeme to try (default: 0.3 1 "
        "3 10; the best on validation wins, without --validation the middle one)",
    )
    parser.add_argument(
        "--lead-silence", action="store_true",
        help="a silence before an utterance's first speech gets its own class (sil_lead): the breath before "
        "speech, not the lips settling after it (with --silence-hold it plays next to the speech that follows)",
    )
    parser.add_argument(
        "--sigma-bounds", type=float, nargs=2, metavar=("LOW", "HIGH"),
        help="bounds of the spans, in capped durations (default: 0.05 3)",
    )
    parser.add_argument(
        "--lookahead", type=float, metavar="SECONDS",
        help="fit for a live lookahead: no phoneme influences the face more than this before it starts, "
        "so streaming with this lookahead gives exactly the offline output (the fit sees what a "
        "live stream will see)",
    )
    parser.add_argument(
        "--carryover-limit", type=float, metavar="SECONDS",
        help="no phoneme influences the face more than this after it ends (faded out with a smoothstep), "
        "so a silence longer than this shows only the silence, whatever the tails of the phonemes "
        "before it (default: no limit)",
    )
    parser.add_argument(
        "--start", choices=("spans", "cohen-massaro"), default="spans",
        help="where the dominance search starts: every span at its start value (default), or a "
        "Cohen-Massaro model fitted on the same utterances first (use with --power 1 --duration-exponent 0 "
        "--per-channel-spans --weights channel --offsets channel: that DAM family contains Cohen-Massaro)",
    )
    parser.add_argument(
        "--start-iterations", type=int, metavar="N",
        help="with --start cohen-massaro: stop the Cohen-Massaro start's searches (the shared stage and each "
        "channel's) after N L-BFGS-B iterations instead of fitting it to convergence (up to 100 and 500, "
        "minutes): the joint search refines it anyway. The default model's start stops at 30 (with "
        "--start-tolerance 1e-4 and --carryover-limit 1.5, which keeps the face settling after speech; "
        "MODEL_CARD.md) (default: converge)",
    )
    parser.add_argument(
        "--start-tolerance", type=float, metavar="FRACTION",
        help="with --start cohen-massaro: stop the start's searches when an iteration lowers its error by "
        "less than this fraction (default: 1e-5, as the baseline)",
    )
    parser.add_argument(
        "--baselines", metavar="FILE",
        help="with --start cohen-massaro: reuse the Cohen-Massaro of this 'dam-live eval --baselines' file "
        "when it was fitted on the same utterances",
    )
    parser.add_argument(
        "--fix-rest", action="store_true",
        help="rest pose = the mean recorded pose of the silence frames (not fitted): the face an idle "
        "stream shows",
    )
    parser.add_argument(
        "--silence-at-rest", action="store_true",
        help="the silence class's animeme is the rest pose all along: a silence holds the face at rest however "
        "long it is (use with --fix-rest)",
    )
    parser.add_argument(
        "--hold-ends", nargs="?", const=True, default=False, type=float, metavar="H",
        help="animemes hold their end values outside their phoneme instead of extrapolating the "
        "polynomial; with H, the normalised time is clamped to [-H, H] (phoneme durations) instead of [-1/2, 1/2]",
    )
    parser.add_argument("--learn-lead", action="store_true", help="fit the lead time (seconds the mouth leads the audio)")
    parser.add_argument("--lead", type=float, default=D["lead"], metavar="SECONDS", help="lead time, or its start value")
    parser.add_argument(
        "--min-frames", type=int, default=D["min_frames"],
        help=f"frames a phoneme needs for its own class (default: {D['min_frames']})",
    )
    parser.add_argument("--max-rounds", type=int, default=D["max_rounds"], help=argparse.SUPPRESS)
    parser.add_argument(
        "--validation", type=float, metavar="FRACTION",
        help="early stopping: hold out this share of the training utterances (the hash validation split), "
        "keep the search's iterate that scores best on them, and report its iteration",
    )
    parser.add_argument(
        "--iterations", type=int, metavar="N",
        help="at most N iterations of the dominance search (e.g. the best iteration a --validation run reported)",
    )
    parser.add_argument(
        "--tolerance", type=float, default=D["tolerance"],
        help=f"stop when E falls by less than this fraction per round (default: {D['tolerance']:g})",
    )
    parser.add_argument(
        "--digits", type=int, default=D["significant_digits"],
        help=f"significant digits of the saved numbers (default: {D['significant_digits']})",
    )
    parser.add_argument(
        "--holdout", type=float, metavar="FRACTION",
        help="leave out the hash test split of this fraction (the one 'dam-live eval' uses)",
    )
    parser.add_argument("--limit", type=int, metavar="N", help="use only the first N utterances")
    parser.add_argument("--skip-bad", action="store_true", help="skip (and count) bad utterances instead of stopping")
    parser.add_argument("--name", metavar="TEXT", help="model name in the metadata")
    parser.add_argument("--credit", metavar="TEXT", help="data credit / licence note stored in the metadata")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import time

    from ..errors import ConfigError
    from ..io.dataset import load_dataset
    from ..train.split import SPLIT_SALT, split_utterances
    from ..train.fit import fit_dam
    from ._paths import check_output_path

    check_output_path(args.out, "--out")  # before the data loads and the fit runs (minutes)
    if args.context_pulls is not None:
        if not args.context:
            raise ConfigError("--context-pulls needs --context")
        if not all(math.isfinite(p) and p > 0 for p in args.context_pulls):
            raise ConfigError(f"--context-pulls must be positive numbers, got {args.context_pulls}")
    start_search_limits(iterations=args.start_iterations, tolerance=args.start_tolerance)  # checked before the fit
    if args.max_speed is not None and not (math.isfinite(args.max_speed) and args.max_speed > 0):
        raise ConfigError(f"--max-speed must be a positive number of units per second, got {args.max_speed!r}")
    started = time.perf_counter()
    progress = not args.no_progress and sys.stderr.isatty()
    utterances, report = load_dataset(args.data, skip_bad=args.skip_bad, limit=args.limit, progress=progress)
    if args.phones == "recognized":
        from ..train.inputs import audio_folders, recognized_utterances

        utterances = recognized_utterances(utterances, audio_folders(args.data), progress=progress)
    loaded = time.perf_counter() - started
    metadata: dict = {"training": {"data": [str(p) for p in args.data]}}
    if args.phones == "recognized":
        metadata["training"]["phones"] = "recognized from the audio (dam_live.sources.recognize, as listen does)"
    if report.skipped:
        metadata["training"]["skipped"] = report.summary()
    if args.holdout is not None:
        if not 0.0 < args.holdout < 1.0:
            raise ConfigError(f"--holdout must be between 0 and 1, got {args.holdout}")
        utterances, held_out = split_utterances(utterances, test_fraction=args.holdout)
        metadata["training"]["split"] = {
            "rule": f"test if sha256('{SPLIT_SALT}:' + uid) < {args.holdout:g}",
            "test_fraction": args.holdout,
            "held_out": len(held_out),
        }
    if args.name:
        metadata["name"] = args.name
    if args.credit:
        metadata["credit"] = args.credit
    validation = None
    if args.validation is not None:
        from ..train.split import validation_split

        if not 0.0 < args.validation < 1.0:
            raise ConfigError(f"--validation must be between 0 and 1, got {args.validation}")
        fit_ids, held_ids = validation_split([u.uid for u in utterances], fraction=args.validation)
        by_id = {u.uid: u for u in utterances}
        utterances, validation = [by_id[u] for u in fit_ids], [by_id[u] for u in held_ids]
        metadata["training"]["validation_utterances"] = sorted(held_ids)
    start = None
    if args.start == "cohen-massaro":
        start = _cohen_massaro_start(utterances, args, progress)
        if start.info.get("search_limits"):
            metadata["training"]["start_search"] = start.info["search_limits"]
    extra = {}
    if args.sigma_bounds:
        extra["sigma_bounds"] = tuple(args.sigma_bounds)
        extra["sigma_init"] = min(max(0.5, args.sigma_bounds[0]), args.sigma_bounds[1])
    result = fit_dam(
        utterances,
        channels=args.channels,
        progress=progress,
        metadata=metadata,
        start=start,
        validation=validation,
        max_iterations=args.iterations,
        order=args.order,
        output_form=args.form,
        ridge=args.ridge,
        pose_prior=args.pose_prior,
        truncation=args.truncation,
        duration_cap=args.duration_cap,
        per_channel_spans=args.per_channel_spans,
        separate_spans=args.separate_spans,
        learn_lead=args.learn_lead,
        learn_weights=args.weights == "class",
        per_channel_weights=args.weights == "channel",
        hold_ends=args.hold_ends,
        dominance=args.dominance,
        power=args.power,
        learn_power=args.learn_power,
        offsets=None if args.offsets == "none" else args.offsets,
        taper=args.taper,
        duration_exponent=args.duration_exponent,
        anticipation_limit=args.lookahead,
        carryover_limit=args.carryover_limit,
        min_duration=args.min_duration,
        plateau=args.plateau,
        silence_hold=args.silence_hold,
        lead_silence=args.lead_silence,
        fix_rest=args.fix_rest,
        silence_at_rest=args.silence_at_rest,
        lead=args.lead,
        min_frames=args.min_frames,
        max_rounds=args.max_rounds,
        tolerance=args.tolerance,
        significant_digits=args.digits,
        **extra,
    )
    model = result.model
    if args.context:
        from ..train.context import DEFAULT_PULLS, fit_context

        print("dam-live train: fitting the context animemes", file=sys.stderr)
        context = fit_context(model, utterances, pulls=args.context_pulls or DEFAULT_PULLS, validation=validation)
        model = context.model
    if args.max_speed is not None:
        model = _with_speed_limit(model, args.max_speed, validation)
    model.save(args.out)
    info = result.info
    err = sys.stderr
    print(
        f"dam-live train: {info['n_utterances']} utterances ({info['n_frames']} frames), "
        f"{model.n_channels} channels, {model.n_classes} classes, order {model.order}, {model.output_form} form",
        file=err,
    )
    if info["fallback_reasons"]:
        print("dam-live train: fallbacks: " + ", ".join(
            f"{p} -> {model.fallbacks[p]} ({why.split(':')[0]})" for p, why in info["fallback_reasons"].items()
        ), file=err)
    print(
        f"dam-live train: train RMSE {result.train_rmse:.5f} after {result.rounds} rounds"
        f"{'' if result.converged else ' (stopped: ' + info['stop_reason'] + ')'}; "
        f"load {loaded:.1f} s, fit {result.seconds:.1f} s",
        file=err,
    )
    if "validation" in info:
        record = info["validation"]
        print(f"dam-live train: validation RMSE {min(record['rmse']):.5f} on {record['n_utterances']} held-out "
              f"utterances, lowest at iteration {record['best_iteration']}", file=err)
    if args.context:
        scores = context.validation_rmse
        line = f"dam-live train: context animemes ({model.n_context_groups} groups), pull {context.pull:g}, "
        line += f"{context.seconds:.1f} s; train RMSE {context.train_rmse:.5f}"
        if scores:
            line += f"; validation RMSE {scores[str(context.pull)]:.5f} (without context: {scores['none']:.5f})"
        print(line, file=err)
    limit = model.metadata.get("training", {}).get("max_speed")
    if isinstance(limit, dict) and "validation_rmse" in limit:
        print(f"dam-live train: with the speed limit of {model.max_speed:g}/s, validation RMSE "
              f"{limit['validation_rmse']:.5f} (without: {limit['validation_rmse_without']:.5f})", file=err)
    print(f"dam-live train: wrote {args.out}", file=err)
    return 0


def _with_speed_limit(model, max_speed: float, validation):
    """*model* with its output speed limit, and (with validation utterances) both validation
    scores in its metadata: the fit never sees the limit, so it is scored as synthesis gives it."""
    from ..train.evaluate import offline_rmse

    limited = model.replace(max_speed=max_speed)
    record: dict = {"units_per_second": max_speed}
    if validation:
        for key, which in (("validation_rmse", limited), ("validation_rmse_without", model.replace(max_speed=None))):
            record[key] = offline_rmse(which, validation)
    metadata = dict(limited.metadata)
    metadata["training"] = {**metadata.get("training", {}), "max_speed": record}
    return limited.replace(metadata=metadata)


def _cohen_massaro_start(utterances, args: argparse.Namespace, progress: bool):
    """The Cohen-Massaro model to start from: from --baselines when it was fitted on
    exactly these utterances and channels, else fitted now (as 'dam-live eval' fits it)."""
    from ..errors import ConfigError
    from ..train.baselines import fit_cohen_massaro, load_baselines
    from ..train.channels import resolve_channels
    from ..train.fit import choose_classes, common_channels, pack_utterances

    channels = resolve_channels(args.channels, common_channels(utterances))
    classes, fallbacks, _ = choose_classes(pack_utterances(utterances, channels), min_frames=args.min_frames)
    if args.baselines:
        try:
            fitted, uids = load_baselines(args.baselines)
        except OSError as error:
            raise ConfigError(f"--baselines {args.baselines}: {error}") from None
        cm = fitted.get("cohen_massaro")
        same = cm is not None and sorted(uids) == sorted(u.uid for u in utterances)
        if same and tuple(cm.channels) == tuple(channels) and tuple(cm.classes) == tuple(classes):
            print(f"dam-live train: starting from the Cohen-Massaro of {args.baselines}", file=sys.stderr)
            return cm
        print(f"dam-live train: {args.baselines} was fitted on other utterances or channels: fitting "
              "Cohen-Massaro again", file=sys.stderr)
    print("dam-live train: fitting Cohen-Massaro to start from", file=sys.stderr)
    limits = start_search_limits(iterations=args.start_iterations, tolerance=args.start_tolerance)
    cm = fit_cohen_massaro(utterances, channels=channels, classes=classes, fallbacks=fallbacks, progress=progress,
                           **limits)
    if limits:
        cm.info["search_limits"] = limits
    return cm


def start_search_limits(*, iterations: int | None = None, tolerance: float | None = None) -> dict:
    """The keyword arguments of :func:`~dam_live.train.baselines.fit_cohen_massaro` for a
    Cohen-Massaro start stopped early (``--start-iterations``, ``--start-tolerance``); {} for none."""
    from ..errors import ConfigError

    limits: dict = {}
    if iterations is not None:
        if iterations < 1:
            raise ConfigError(f"--start-iterations must be at least 1, got {iterations}")
        limits.update(max_shared_iterations=iterations, max_iterations=iterations)
    if tolerance is not None:
        if not (math.isfinite(tolerance) and 0 < tolerance < 1):
            raise ConfigError(f"--start-tolerance must be a fraction in (0, 1), got {tolerance!r}")
        limits["tolerance"] = tolerance
    return limits
