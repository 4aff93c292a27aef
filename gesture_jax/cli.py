"""``gesture-jax`` command line: parse flags and the config, call the library, report errors.

Errors a user can cause (bad file, bad flag, bad config) print one line
``error: <file>: <what is wrong>`` on stderr and exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

from gesture_jax import config as config_lib
from gesture_jax.errors import ConfigError, GestureError, Preempted, UsageError, WorkerDied


class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's error contract: a bad flag is one ``error:`` line and status 2."""

    def error(self, message: str):
        raise UsageError(self.prog, message)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one ``warning: <file>: <what>`` line each (no source line, no location)."""
    text = " ".join(str(message).splitlines())
    print(f"warning: {text}", file=sys.stderr if file is None else file)


def _cmd_synth(args) -> None:
    from gesture_jax import synthetic

    out = synthetic.write_corpus(args.out, utterances=args.utterances, seed=args.seed)
    print(f"wrote a synthetic corpus of {args.utterances} utterances to {out}")


def _cmd_train(args) -> None:
    config = config_lib.resolve(args.config, args.overrides)  # before the heavy imports
    from gesture_jax import distributed

    distributed.initialize(  # several processes: join them before any JAX computation
        args.coordinator, args.num_processes, args.process_id, args.coordinator_timeout
    )
    from gesture_jax import train

    train.fit(config, args.workdir)
    if distributed.is_primary():
        print(
            f"trained {config.model} ({config.data.features}, {config.seeds} seeds) in "
            f"{args.workdir}"
        )


def _cmd_evaluate(args) -> None:
    if args.compare and args.view is None:
        raise UsageError("evaluate", "--compare adds runs to the viewer page: it needs --view")
    _require_trained(args.workdir)
    from gesture_jax import evaluate, evaluate_tables

    if args.view is not None:  # first: a wrong test file name fails before the long evaluation
        page = evaluate.write_viewer(
            args.workdir, test_file=args.view or None, compare=args.compare
        )
        print(f"wrote {page}")
    report = evaluate.evaluate(
        args.workdir,
        fgd=args.fgd,
        beats=args.beats,
        rigid_output=args.rigid,
        follows=args.follows,
        samples=args.samples,
    )
    print(evaluate_tables.markdown_table([report]))
    if "follows_speech" in report:
        print("\n" + evaluate_tables.follows_table([report]))
    if "sampled" in report:
        print("\n" + evaluate_tables.sampled_table([report]))
    print(f"wrote {Path(args.workdir) / 'eval' / 'metrics.json'}")


def _require_trained(workdir: Path) -> None:
    """A work directory without a trained run is refused before the heavy imports (seconds)."""
    from gesture_jax.workdir import Workdir

    Workdir(workdir).load_config()


def _cmd_generate(args) -> None:
    _require_trained(args.workdir)
    from gesture_jax import generate

    paths = generate.generate_files(
        args.workdir,
        args.audio,
        args.out,
        seed_index=args.seed_index,
        smooth=args.smooth,
        video=not args.no_video,
        skeleton=args.skeleton,
        name_map=args.name_map,
        up=args.up,
        start_pose=args.start_pose,
        end_pose=args.end_pose,
        blend_frames=args.blend_frames,
        samples=args.samples,
        sample_seed=args.sample_seed,
        steps=args.steps,
    )
    for p in paths:
        if p.name.endswith(".retarget.json"):
            from gesture_jax import retarget_report

            report = json.loads(p.read_text(encoding="utf-8"))
            print("\n".join(retarget_report.format_report(report)))
        print(f"wrote {p}")


def _cmd_view(args) -> None:
    from gesture_jax import viewer

    out = viewer.write(args.out, args.clips, audio_path=args.audio, skeleton=args.skeleton)
    print(f"wrote {out}")


def _cmd_serve(args) -> None:
    from gesture_jax import serve

    serve.check_host(args.host, args.token_file)  # before the slow loading of the run
    token = None if args.token_file is None else serve.read_token(args.token_file)
    _require_trained(args.workdir)
    target = names = None
    if args.skeleton is not None:
        from gesture_jax import bvh, retarget_names

        target = bvh.read(args.skeleton)
        names = None if args.name_map is None else retarget_names.read_name_map(args.name_map)
    else:
        for flag, value in (("--name-map", args.name_map), ("--up", args.up)):
            if value is not None:
                raise UsageError(flag, "only applies with --skeleton (the skeleton it maps)")
    server = serve.GestureServer(
        args.workdir,
        seed_index=args.seed_index,
        target=target,
        name_map=names,
        up=args.up,
        target_path=args.skeleton,
        token=token,
        limits=serve.Limits(max_connections=args.max_connections),
    )
    if server.matching is not None:
        from gesture_jax import retarget_report

        report = server.matching.report(server.skeleton)
        print("\n".join(retarget_report.format_report(report)), flush=True)
    server.warmup()
    serve.serve_until_interrupted(server, args.host, args.port)


def _cmd_client(args) -> None:
    import asyncio

    import numpy as np

    from gesture_jax import audio, client, serve

    signal, sr = audio.read_audio(args.audio)
    token = None if args.token_file is None else serve.read_token(args.token_file)
    outputs = ("positions", "bvh") if args.bvh else ("positions",)
    try:
        received = asyncio.run(
            client.stream(
                args.url,
                signal,
                sr,
                outputs=outputs,
                skeleton=args.skeleton,
                chunk_s=args.chunk_ms / 1000,
                realtime=args.realtime,
                token=token,
                sample_seed=args.sample_seed,
            )
        )
    except (OSError, client.ServerRefused) as exc:
        raise UsageError(args.url, str(exc)) from None
    for p in client.write_outputs(received, args.out):
        print(f"wrote {p}")
    for kind, lat in received.latency_s.items():
        ms = 1000 * lat
        print(
            f"{kind}: {len(lat)} frames, latency after the completing chunk "
            f"p50 {np.median(ms):.1f} ms, p99 {np.percentile(ms, 99):.1f} ms"
        )


def _cmd_demo(args) -> None:
    from gesture_jax import demo

    demo.end_to_end(
        args.workdir, utterances=args.utterances, seeds=args.seeds, sampled=args.sampled
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="gesture-jax", description="Speech-driven 3D gesture generation.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("synth", help="write a synthetic speech + motion corpus (generic layout)")
    p.add_argument("--out", required=True)
    p.add_argument("--utterances", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser(
        "train",
        help="train a config (N seeds together); resumes an existing workdir",
        epilog="Override any config field with --config.a.b=value.",
    )
    p.add_argument("--config", required=True, help="FILE.py:variant, e.g. configs/proposed.py:mfcc")
    p.add_argument("--workdir", required=True)
    p.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="several processes: process 0's address, with --num-processes and --process-id "
        "(the same on every process but the id); without them a SLURM or Open MPI job of "
        "several tasks is detected",
    )
    p.add_argument("--num-processes", type=int, metavar="N")
    p.add_argument("--process-id", type=int, metavar="I", help="0..N-1; 0 writes the files")
    p.add_argument(
        "--coordinator-timeout",
        type=int,
        default=300,
        metavar="S",
        help="seconds to wait for every process to join (default 300)",
    )
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate", help="evaluate a trained workdir on its test split")
    p.add_argument("--workdir", required=True)
    p.add_argument(
        "--view",
        nargs="?",
        const="",
        default=None,
        metavar="TEST_FILE",
        help="also write W/eval/view_<file>.html: ground truth and generated motion of one test "
        "file (default: the first) in a browser viewer",
    )
    p.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="WORKDIR",
        help="another trained run to show on the --view page (repeatable), e.g. the baseline",
    )
    p.add_argument(
        "--no-fgd",
        dest="fgd",
        action="store_false",
        help="skip FGD (it trains a feature extractor, eval.fgd_steps steps)",
    )
    p.add_argument(
        "--no-beats", dest="beats", action="store_false", help="skip the beat-alignment metric"
    )
    p.add_argument(
        "--no-rigid",
        dest="rigid",
        action="store_false",
        help="skip scoring the rigid (.bvh) motion, which fits bone rotations to every output",
    )
    p.add_argument(
        "--no-follows",
        dest="follows",
        action="store_false",
        help="skip the follows-the-speech report (own vs another test file's speech)",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=None,
        metavar="K",
        help="a sampled run: K samples per test file and seed for its sampled report "
        "(diversity, and the true re-draws of a synthetic corpus; default 4)",
    )
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser(
        "generate", help="speech audio → gestures (PREFIX.npy, .bvh, .mp4, .raw.npy)"
    )
    p.add_argument("--workdir", required=True)
    p.add_argument("--audio", required=True)
    p.add_argument("--out", required=True, help="output prefix")
    p.add_argument("--seed-index", type=int, default=0)
    p.add_argument(
        "--smooth", action="store_true", help="Savitzky–Golay smoothing (as the authors' demo)"
    )
    p.add_argument("--no-video", action="store_true", help="skip the MP4")
    p.add_argument(
        "--skeleton",
        default=None,
        help="retarget onto this BVH's skeleton (its hierarchy, names, offsets, channel order; "
        "chains matched by structure, names as hints; report in PREFIX.retarget.json)",
    )
    p.add_argument(
        "--name-map",
        default=None,
        help='JSON {"<--skeleton joint>": "<training joint>" or null} pinning joints (and '
        "sides) the matching by structure cannot settle",
    )
    p.add_argument(
        "--up",
        default=None,
        help="the --skeleton's up axis (y, z, --up=-z …; default: found from its rest pose)",
    )
    for end in ("start", "end"):
        p.add_argument(
            f"--{end}-pose",
            choices=("rest", "mean"),
            default=None,
            help=f"blend the {'first' if end == 'start' else 'last'} --blend-frames frames "
            "from/into the rest pose or the training mean pose",
        )
    p.add_argument(
        "--blend-frames", type=int, default=None, help="frames --start/--end-pose blend (10)"
    )
    p.add_argument(
        "--samples",
        type=int,
        default=None,
        help="a sampled run: K motions for the speech (PREFIX.sample0 … when K > 1; default 1)",
    )
    p.add_argument(
        "--sample-seed", type=int, default=None, help="a sampled run: its noise seed (default 0)"
    )
    p.add_argument(
        "--steps", type=int, default=None, help="a sampled run: Euler steps (default the run's)"
    )
    p.set_defaults(func=_cmd_generate)

    p = sub.add_parser(
        "view",
        help="clips side by side as 3D skeletons with the speech → one self-contained HTML page",
    )
    p.add_argument("out", help="the page to write (.html)")
    p.add_argument("clips", nargs="+", help=".bvh (at its own frame rate) or .npy (20 fps) clips")
    p.add_argument(
        "--audio", default=None, help="speech played in sync; each clip must last as long ±0.5 s"
    )
    p.add_argument(
        "--skeleton",
        default=None,
        help="BVH or work directory giving .npy clips their bones (default: the same-named .bvh "
        "beside each .npy)",
    )
    p.set_defaults(func=_cmd_view)

    p = sub.add_parser(
        "serve",
        help="real-time gestures over WebSocket (audio chunks in, pose frames out) and a live "
        "page at http://HOST:PORT/",
    )
    p.add_argument("--workdir", required=True)
    p.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine)"
    )
    p.add_argument("--port", type=int, default=8765)
    p.add_argument(
        "--token-file",
        default=None,
        help="file holding a shared secret every client must present; required for a host "
        "other than loopback",
    )
    p.add_argument("--seed-index", type=int, default=0)
    p.add_argument("--skeleton", default=None, help="retarget the BVH output onto this BVH")
    p.add_argument("--name-map", default=None, help="JSON name map for --skeleton")
    p.add_argument("--up", default=None, help="the --skeleton's up axis (default: found)")
    p.add_argument("--max-connections", type=int, default=32)
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser("client", help="stream a speech file to gesture-jax serve; write the frames")
    p.add_argument("--url", default="ws://127.0.0.1:8765")
    p.add_argument("--audio", required=True)
    p.add_argument("--out", required=True, help="output prefix: PREFIX.raw.npy (.bvh, .npy)")
    p.add_argument("--bvh", action="store_true", help="also ask for BVH channel values")
    p.add_argument(
        "--skeleton",
        choices=("training", "target"),
        default="training",
        help="BVH output on the run's skeleton or the server's --skeleton",
    )
    p.add_argument("--realtime", action="store_true", help="send at the speech's own pace")
    p.add_argument("--chunk-ms", type=float, default=100.0, help="audio per message (100 ms)")
    p.add_argument("--token-file", default=None)
    p.add_argument(
        "--sample-seed",
        type=int,
        default=None,
        help="a sampled run: the sample seed of this stream (default the server's, 0)",
    )
    p.set_defaults(func=_cmd_client)

    p = sub.add_parser("demo", help="synth → train proposed + baseline → evaluate → generate")
    p.add_argument("--workdir", default="demo_run")
    p.add_argument("--utterances", type=int, default=None)
    p.add_argument("--seeds", type=int, default=None)
    p.add_argument(
        "--sampled",
        action="store_true",
        help="also train and evaluate the sampled model (proposed:sampled; several minutes more)",
    )
    p.set_defaults(func=_cmd_demo)
    return parser


def run_reporting_errors(
    command: Callable[[], object],
    interrupted: str = "rerun the same command to resume from the last checkpoint",
) -> int:
    """Run ``command`` under the CLI's error contract; returns the exit status.

    A user's mistake (a ``GestureError``, or an ``OSError`` about a path) prints one
    ``error: <file>: <problem>`` line and gives 2; warnings print as one ``warning:`` line each;
    Ctrl-C prints ``interrupted`` and gives 130; training stopped by SIGTERM (checkpoint saved)
    prints one ``error:`` line saying so and gives 143 (128 + SIGTERM, as if the signal had ended
    it: not a finished run); a worker process that died prints one ``error:`` line naming the step
    and its log and gives 1. Shared by ``gesture-jax`` and the experiment scripts.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")  # gesture-jax's own warnings: once per message
            for developer_only in (DeprecationWarning, PendingDeprecationWarning):
                warnings.simplefilter("ignore", developer_only)  # libraries' API notes
            warnings.showwarning = _show_warning
            command()
    except GestureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Preempted as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 143
    except WorkerDied as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        if exc.filename is None:  # not about a path the user gave: a bug, keep the traceback
            raise
        print(f"error: {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"error: interrupted; {interrupted}", file=sys.stderr)
        return 130
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)

    def command() -> None:
        rest, overrides = config_lib.split_overrides(argv)
        args = build_parser().parse_args(rest)
        if overrides and args.command != "train":
            raise ConfigError(
                f"--config.{next(iter(overrides))}", "config overrides only apply to train"
            )
        args.overrides = overrides
        args.func(args)

    return run_reporting_errors(command)


if __name__ == "__main__":
    sys.exit(main())
