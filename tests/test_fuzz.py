"""Hostile input to the three parsers that read what a client or a file sends: the BVH reader,
the binary match body (decoded, checked and matched in-process on a real bundle) and the
continuation-token parser. Each raises only its documented error types and never hangs.

Derandomized and bounded here (PHASEMATCH_FUZZ_EXAMPLES per test, default 150); the long
random runs are benchmarks/fuzz.py. Every input that once failed is kept below as an
explicit regression test.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from fuzz_cases import (
    b64,
    binary_bodies,
    binary_inputs,
    bvh_texts,
    no_hang,
    rare,
    small_bvh,
    tokens,
)
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context

from phasematch.engine import MatchRequestError
from phasematch.motion import BVHError, parse_bvh
from phasematch.server.errors import ApiError, refusal
from phasematch.server.routes.match import decode_binary
from phasematch.server.tokens import TokenSigner
from phasematch.wire import MEDIA_TYPE, WireError, decode_match, encode_match

pytest_plugins = ["server_fixtures"]  # server_bundles

EXAMPLES = int(os.environ.get("PHASEMATCH_FUZZ_EXAMPLES", "150"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None,
                derandomize=os.environ.get("PHASEMATCH_FUZZ_RANDOM") != "1",
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])


# ------------------------------------------------------------------ BVH


def read_or_refuse(text: str) -> None:
    with no_hang():
        try:
            motion = parse_bvh(text)
        except BVHError:
            return
    assert np.isfinite(motion.rotations).all() and np.isfinite(motion.translations).all()
    assert motion.n_frames >= 1 and motion.fps > 0


def test_the_seed_bvh_is_valid():
    motion = parse_bvh(small_bvh())
    assert motion.n_frames == 3 and motion.skeleton.names == ["Hips", "Spine"]


@FUZZ
@given(bvh_texts)
def test_the_bvh_reader_raises_only_bvh_errors(text):
    read_or_refuse(text)


@pytest.mark.parametrize("text", [
    # found by the fuzzer: a subnormal frame time, 1/frame_time overflows to inf and the
    # rate's rounding raised OverflowError
    small_bvh().replace("Frame Time: 0.0333333", "Frame Time: 1e-320"),
    small_bvh().replace("Frame Time: 0.0333333", "Frame Time: 5e-324"),
    # the same family, finite: 1e300 fps would make a one-second window of 1e300 frames
    small_bvh().replace("Frame Time: 0.0333333", "Frame Time: 1e-300"),
])
def test_bvh_inputs_that_once_failed_are_refused_cleanly(text):
    with pytest.raises(BVHError, match="rate above"):
        parse_bvh(text)


# ------------------------------------------------------------------ the binary match body


@pytest.fixture(scope="module")
def served(server_bundles):
    """A real ServerState on the synthetic bundle, in-process (no HTTP: the fuzzer reaches
    the parser and the match path directly, hundreds of examples a second)."""
    import faiss
    from threadpoolctl import threadpool_limits

    from phasematch.server.metrics import Metrics
    from phasematch.server.settings import Settings
    from phasematch.server.state import ServerState

    state = ServerState(Settings(bundle=server_bundles["bundle"], secret="fuzz-secret-0123456789abcdef"),
                        Metrics())
    omp = faiss.omp_get_max_threads()
    # load() sets faiss's OpenMP and numpy's BLAS thread counts for this (pytest's) thread:
    # give the later tests the counts they had (test_server checks the match thread's)
    with threadpool_limits(limits=None, user_api="blas"):
        state.start()
        yield state
    state.close()
    faiss.omp_set_num_threads(omp)


def documented(exc: BaseException) -> bool:
    return refusal(exc) is not None and 400 <= refusal(exc)[0] < 500


def note(text: str) -> None:
    """A hypothesis event (--hypothesis-show-statistics: how far the examples got)."""
    if currently_in_test_context():
        event(text)


def match_or_refuse(state, body: bytes) -> None:
    """parse (decode + every check) then the match itself, as the match thread runs them."""
    from phasematch.server import service
    from phasematch.server.routes.match import parse

    with no_hang():
        try:
            pending = parse(state, MEDIA_TYPE, body)
        except Exception as exc:
            if not documented(exc):
                raise
            note(f"refused: {refusal(exc)[1]}")
            return
        [answer] = service.match_batch(state, [pending])
    note("matched" if not isinstance(answer, Exception) else f"match refused: {answer.code}")
    if isinstance(answer, Exception):
        assert isinstance(answer, MatchRequestError), repr(answer)
    else:
        assert answer["results"] and answer["continuation"]


@st.composite
def biped_bodies(draw, joints: int):
    """Binary bodies whose joint count is often the biped's, so that they reach the match."""
    if rare(draw):
        return draw(binary_inputs)
    return draw(binary_bodies((joints, joints, joints - 1, 1)))


def test_the_seed_binary_body_is_answered(served):
    joints = served.current.engine.characters["biped"].skeleton.n_joints
    walk = np.cumsum(np.random.default_rng(0).normal(0, 1, (31, joints, 3)), axis=0)
    body = encode_match({"character": "biped", "database": "quad", "fps": 30.0}, walk)
    match_or_refuse(served, body)
    _, positions = decode_binary(body)
    assert positions.shape == (31, joints, 3)


@FUZZ
@given(data=st.data())
def test_the_binary_body_raises_only_documented_refusals(served, data):
    joints = served.current.engine.characters["biped"].skeleton.n_joints
    match_or_refuse(served, data.draw(biped_bodies(joints)))


@FUZZ
@given(binary_inputs)
def test_the_binary_decoder_alone_raises_only_api_errors(body):
    with no_hang():
        try:
            header, positions = decode_binary(body)
        except ApiError as exc:
            assert exc.status_code in (400, 422)
            return
    assert positions.shape == (header.frames, header.joint_count, 3)


@FUZZ
@given(binary_inputs)
def test_the_wire_codec_alone_raises_only_wire_errors(body):
    """phasematch.wire.decode_match: the codec, without the server's header schema."""
    with no_hang():
        try:
            header, positions = decode_match(body)
        except WireError:
            return
    assert positions.shape == (header["frames"], header["joint_count"], 3)


def test_the_wire_codec_round_trips_a_match_body():
    positions = np.random.default_rng(1).normal(size=(5, 4, 3))
    header, got = decode_match(encode_match({"character": "biped", "fps": 30.0}, positions))
    assert header == {"character": "biped", "fps": 30.0, "frames": 5, "joint_count": 4}
    np.testing.assert_array_equal(got, positions.astype(np.float32))


# ------------------------------------------------------------------ continuation tokens

SIGNER = TokenSigner(b"fuzz-secret-0123456789abcdef", ttl_s=60.0)


def verify_or_refuse(token: str) -> None:
    with no_hang():
        try:
            c = SIGNER.verify(token, bundle="B", database="quad", character="biped", now=1.0)
        except ApiError as exc:
            assert exc.status_code == 400 and exc.code == "bad_token", exc
            return
    assert isinstance(c.clip, int) and math.isfinite(c.frame) and math.isfinite(c.issued)


@FUZZ
@given(tokens(SIGNER))
def test_the_token_parser_raises_only_bad_token(token):
    verify_or_refuse(token)


def signed(payload: dict) -> str:
    raw = json.dumps(payload).encode()
    return f"{b64(raw)}.{b64(SIGNER._mac(raw))}"


GOOD = {"v": 1, "b": "B", "d": "quad", "c": "biped", "i": 0, "f": 1.5, "t": 0.0}


@pytest.mark.parametrize("change", [
    {"i": float("inf")},  # found by the fuzzer: int(inf) raised OverflowError (a 500)
    {"i": float("nan")},
    {"t": float("nan")},  # a NaN issue time passed every TTL comparison: it never expired
    {"f": float("inf")},
    {"i": 1.5}, {"i": True}, {"b": 7}, {"t": "0"},
], ids=repr)
def test_tokens_that_once_failed_are_refused_cleanly(change):
    with pytest.raises(ApiError, match="malformed"):
        SIGNER.verify(signed({**GOOD, **change}), bundle="B", database="quad",
                      character="biped", now=1.0)


def test_a_well_formed_token_still_verifies():
    c = SIGNER.verify(signed(GOOD), bundle="B", database="quad", character="biped", now=1.0)
    assert (c.clip, c.frame) == (0, 1.5)
