"""In-process replay: the game loop, the written BVH, inertialization."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from phasematch.clients.replay import EngineMatcher, load_source, run_replay, target_from_engine
from phasematch.engine import Engine
from phasematch.motion import read_bvh


@pytest.fixture(scope="module")
def engine(tiny_bundle):
    return Engine(tiny_bundle)


def _source(synth_dirs):
    return sorted(synth_dirs["biped"].glob("*.bvh"))[1]


def _replay(engine, path, halflife=0.1, online=False, footfall_sync=True):
    motion = load_source(path, engine.character("biped").fps)
    matcher = EngineMatcher(engine, "biped", "quad", motion.global_positions(), motion.fps, online=online,
                            footfall_sync=footfall_sync)
    target, clip_frames = target_from_engine(engine, "quad")
    return motion, *run_replay(matcher, target, clip_frames, motion.n_frames, motion.fps, halflife=halflife)


def test_replay_cli_writes_a_target_bvh_and_a_log(tiny_bundle, synth_dirs, tmp_path):
    src = _source(synth_dirs)
    out, log = tmp_path / "dog.bvh", tmp_path / "log.json"
    result = subprocess.run([sys.executable, "-m", "phasematch.cli", "replay", str(src), "--target", "quad",
                             "--bundle", str(tiny_bundle), "--out", str(out), "--log", str(log), "--fast"],
                            capture_output=True, check=False, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    written = read_bvh(out)
    source = read_bvh(src)
    quad = Engine(tiny_bundle).character("quad").skeleton
    assert written.skeleton.names == quad.names
    assert written.n_frames == source.n_frames and written.fps == source.fps
    segments = json.loads(log.read_text())["segments"]
    assert sum(len(s["frames"]) for s in segments) >= source.n_frames
    assert all({"clip", "playback_rate", "cost", "source_frame"} <= set(s) for s in segments)
    assert [s["source_frame"] for s in segments] == sorted(s["source_frame"] for s in segments)


def test_segments_play_their_frames_at_the_reported_rate(engine, synth_dirs):
    """Without the footfall sync at one rate; with it warped, but from the same first frame
    to the same end, never more than MAX_WARP off the rate, and some segments warped (over
    four source clips: where the search already starts a clip's segments in step, Engine.
    phase_shift, its warp may find nothing to move)."""
    from phasematch.engine.footfall_sync import MAX_WARP

    sources = sorted(synth_dirs["biped"].glob("*.bvh"))[:4]
    uniform = [seg for path in sources for seg in _replay(engine, path, footfall_sync=False)[2]]
    synced = [seg for path in sources for seg in _replay(engine, path)[2]]
    for seg in uniform:
        steps = np.diff(seg.frames)
        if len(steps):
            np.testing.assert_allclose(steps, seg.playback_rate, rtol=1e-9)
        clip = engine.database("quad").clips[seg.clip_index]
        assert seg.clip == clip.name and 0 <= seg.frames[0] < clip.frames
    warped = 0
    for seg in synced:
        steps = np.diff(seg.frames)
        assert (steps >= seg.playback_rate / MAX_WARP - 1e-9).all()
        assert (steps <= seg.playback_rate * MAX_WARP + 1e-9).all()
        warped += not np.allclose(steps, seg.playback_rate, rtol=1e-9)
    assert warped >= len(synced) // 4


def test_inertialization_smooths_transitions(engine, synth_dirs):
    src = _source(synth_dirs)
    jumps = {}
    for halflife in (0.0, 0.15):
        _, motion, segments = _replay(engine, src, halflife=halflife)
        pos = motion.global_positions()
        starts = np.cumsum([len(s.frames) for s in segments])[:-1]
        starts = starts[starts < len(pos)]
        step = np.linalg.norm(np.diff(pos, axis=0), axis=-1).mean(axis=1)  # mean joint step per frame
        jumps[halflife] = step[starts - 1].mean()
    assert jumps[0.15] < jumps[0.0]


def test_online_replay_runs_the_servers_path(engine, synth_dirs):
    source, motion, segments = _replay(engine, _source(synth_dirs), online=True)
    assert motion.n_frames == source.n_frames and len(segments) > 1


def test_a_transition_to_a_lower_clip_lowers_the_root_gradually(engine):
    """Two segments whose clips stand 10 cm apart in height: with inertialization the root
    starts where the last segment left it and decays to the new clip's height (halving
    every half-life); without it, the body drops the whole 10 cm in one frame."""
    from dataclasses import replace

    from phasematch.clients.replay import Player, Segment

    target, clip_frames = target_from_engine(engine, "quad")
    up, root = target.info.up_axis, target.info.root
    lowered = target.translations.copy()
    second = int(target.clip_starts[1])
    lowered[second:second + clip_frames[1], 0, up] -= 10.0
    target = replace(target, translations=lowered)

    def root_heights(halflife: float) -> np.ndarray:
        player = Player(target, clip_frames, halflife=halflife, output_fps=target.fps)
        for clip in (0, 1):
            frames = [float(f) for f in range(10, 40)]
            player.play(Segment(0, "", clip, frames, 1.0, {}, 40.0), len(frames))
        return player.motion("m").global_positions()[:, root, up]

    plain = target.sample(1, np.arange(10.0, 40.0), clip_frames[1]).global_positions()[:, root, up]
    blended, popped = root_heights(0.1), root_heights(0.0)
    np.testing.assert_allclose(popped[30:], plain, atol=1e-6)  # the clip's own height
    offset = blended[30:] - plain
    assert abs(blended[30] - blended[29]) < 2.0 < abs(popped[30] - popped[29])
    assert offset[0] == pytest.approx(blended[29] - plain[0], abs=1e-6)
    half = round(0.1 * target.fps)
    assert offset[half] == pytest.approx(offset[0] / 2, rel=1e-6)
