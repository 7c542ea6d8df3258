"""Client subcommands: replay (in-process or through a server) and loadtest.

The handlers import what they run: `phasematch --help` loads no httpx or onnxruntime.
"""

from __future__ import annotations

import argparse
import sys

from phasematch.clients import loadtest


def _replay(args: argparse.Namespace) -> int:
    from phasematch.clients._exceptions import PhasematchError  # light: no httpx
    from phasematch.clients.replay import (
        EngineMatcher,
        check_joints,
        guess_source,
        load_source,
        run_replay,
        target_from_engine,
        write_log,
    )
    from phasematch.motion import write_bvh

    if not args.server and not args.bundle:
        print("phasematch replay: error: give --bundle BUNDLE (in-process), or --server URL",
              file=sys.stderr)
        return 2
    if args.server and args.online:
        print("phasematch replay: error: --online is the in-process imitation of --server; "
              "give one of them", file=sys.stderr)
        return 2
    if not args.server:
        from phasematch.engine import Engine

        engine = Engine(args.bundle)
        if args.target not in engine.databases:
            print(f"phasematch replay: error: no database {args.target!r} in {args.bundle} "
                  f"(it has {', '.join(engine.databases)})", file=sys.stderr)
            return 2
        from phasematch.motion import read_bvh

        clip = read_bvh(args.source)
        source = args.source_character or guess_source(engine, clip)
        character = engine.character(source)
        check_joints(args.source, clip.skeleton.names, source, character.skeleton.names)
        fps = character.fps
        motion = load_source(args.source, fps)
        positions = motion.global_positions()
        matcher = EngineMatcher(engine, source, args.target, positions, fps, online=args.online,
                                frequency_scaling=not args.no_frequency_scaling,
                                tags=args.tag, exclude_tags=args.exclude_tag,
                                footfall_sync=not args.no_footfall_sync)
        target, clip_frames = target_from_engine(engine, args.target)
    else:
        from phasematch.clients.remote import remote_setup

        try:
            matcher, target, clip_frames, motion, fps, source = remote_setup(args)
        except PhasematchError as exc:
            print(f"phasematch replay: error: {exc}", file=sys.stderr)
            return 2
    try:
        out_motion, segments = run_replay(matcher, target, clip_frames, motion.n_frames, fps,
                                          halflife=args.halflife, realtime=not args.fast)
    except PhasematchError as exc:
        print(f"phasematch replay: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if hasattr(matcher, "close"):
            matcher.close()
    write_bvh(out_motion, args.out)
    rates = [s.playback_rate for s in segments]
    print(f"{args.source} ({source}, {motion.n_frames} frames at {fps:g} fps) -> {args.out} "
          f"({args.target}, {out_motion.n_frames} frames): {len(segments)} segments, "
          f"median playback rate {sorted(rates)[len(rates) // 2]:.2f}")
    widened = [s for s in segments if s.widened]
    if widened:  # no target window was within the frequency ratio: the least-cost one played
        print(f"{len(widened)} segment(s) answered with the frequency-ratio filter widened "
              f"(no {args.target} window within it; up to ratio "
              f"{max(s.widened_ratio for s in widened):.2f})")
    if args.log:
        write_log(args.log, segments, {"source": str(args.source), "source_character": source,
                                       "target": args.target, "fps": fps,
                                       "frequency_scaling": not args.no_frequency_scaling})
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "replay", help="stream a BVH clip through the matcher and write the target's motion",
        description="Simulates a game loop: feeds SOURCE frame by frame, asks for a new segment "
        "when the current one ends, plays the returned frames on the target skeleton with "
        "inertialization, and writes the result as BVH (viewable in Blender). Matching runs "
        "in-process against --bundle, or through a running server with --server URL: the "
        "server matches and sends the target's skeleton and motion (with --bundle too, "
        "the one the server serves, those are read from the bundle instead). With --server, "
        "$PHASEMATCH_API_KEY (if set) is sent as Authorization: Bearer.")
    p.add_argument("source", metavar="SOURCE.bvh")
    p.add_argument("--target", required=True, help="the database (character) to play, e.g. dog")
    p.add_argument("--bundle", metavar="BUNDLE",
                   help="the bundle: matched in-process, or with --server the target's motion "
                   "(default with --server: fetched from the server)")
    p.add_argument("--server", metavar="URL",
                   help="match through a running phasematch server")
    p.add_argument("--payload", choices=["json", "binary"], default="json",
                   help="with --server: the request body (default json)")
    p.add_argument("--out", required=True, metavar="OUT.bvh")
    p.add_argument("--log", metavar="OUT.json", help="write every segment (frames, rate, costs)")
    p.add_argument("--source-character", help="the source's character (default: by skeleton)")
    p.add_argument("--no-frequency-scaling", action="store_true")
    p.add_argument("--no-footfall-sync", action="store_true",
                   help="match the manifold phase as it is and play each segment at one "
                   "uniform rate (default: matched where the target's feet strike with the "
                   "source's, and warped so that its footfalls land on the source's)")
    p.add_argument("--tag", action="append", default=[], metavar="TAG",
                   help="segments start only on frames carrying this tag (repeat: all of them; "
                   "docs/annotations.md)")
    p.add_argument("--exclude-tag", action="append", default=[], metavar="TAG",
                   help="segments never start on frames carrying this tag (repeat)")
    p.add_argument("--halflife", type=float, default=0.1, metavar="S",
                   help="inertialization half-life in seconds (default 0.1; 0 turns it off)")
    p.add_argument("--fast", action="store_true", help="as fast as possible, not at the clip's rate")
    p.add_argument("--online", action="store_true",
                   help="with --bundle: query like the server (last second, extrapolated) "
                   "instead of the whole clip's centred embeddings")
    p.set_defaults(func=_replay)
    loadtest.register(sub)
