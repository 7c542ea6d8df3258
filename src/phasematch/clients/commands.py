"""Client subcommands: replay (loadtest joins with the SDK)."""

from __future__ import annotations

import argparse
import sys


def _replay(args: argparse.Namespace) -> int:
    from phasematch.clients.replay import (
        EngineMatcher,
        guess_source,
        load_source,
        run_replay,
        target_from_engine,
        write_log,
    )
    from phasematch.motion import write_bvh

    if args.bundle:
        from phasematch.engine import Engine

        engine = Engine(args.bundle)
        if args.target not in engine.databases:
            print(f"phasematch replay: error: no database {args.target!r} in {args.bundle} "
                  f"(it has {', '.join(engine.databases)})", file=sys.stderr)
            return 2
        from phasematch.motion import read_bvh

        source = args.source_character or guess_source(engine, read_bvh(args.source))
        fps = engine.character(source).fps
        motion = load_source(args.source, fps)
        positions = motion.global_positions()
        matcher = EngineMatcher(engine, source, args.target, positions, fps, online=args.online,
                                frequency_scaling=not args.no_frequency_scaling)
        target, clip_frames = target_from_engine(engine, args.target)
    else:
        from phasematch.clients.remote import remote_setup

        matcher, target, clip_frames, motion, fps, source = remote_setup(args)
    out_motion, segments = run_replay(matcher, target, clip_frames, motion.n_frames, fps,
                                      halflife=args.halflife, realtime=not args.fast)
    write_bvh(out_motion, args.out)
    rates = [s.playback_rate for s in segments]
    print(f"{args.source} ({source}, {motion.n_frames} frames at {fps:g} fps) -> {args.out} "
          f"({args.target}, {out_motion.n_frames} frames): {len(segments)} segments, "
          f"median playback rate {sorted(rates)[len(rates) // 2]:.2f}")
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
        "inertialization, and writes the result as BVH (viewable in Blender).")
    p.add_argument("source", metavar="SOURCE.bvh")
    p.add_argument("--target", required=True, help="the database (character) to play, e.g. dog")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--server", metavar="URL", help="a running phasematch server")
    where.add_argument("--bundle", metavar="BUNDLE", help="match in-process against a bundle")
    p.add_argument("--out", required=True, metavar="OUT.bvh")
    p.add_argument("--log", metavar="OUT.json", help="write every segment (frames, rate, costs)")
    p.add_argument("--source-character", help="the source's character (default: by skeleton)")
    p.add_argument("--no-frequency-scaling", action="store_true")
    p.add_argument("--halflife", type=float, default=0.1, metavar="S",
                   help="inertialization half-life in seconds (default 0.1; 0 turns it off)")
    p.add_argument("--fast", action="store_true", help="as fast as possible, not at the clip's rate")
    p.add_argument("--online", action="store_true",
                   help="with --bundle: query like the server (last second, extrapolated) "
                   "instead of the whole clip's centred embeddings")
    p.set_defaults(func=_replay)
