"""Hypothesis strategies and targets of the fuzz tests (tests/test_fuzz.py) and of the long
runs (benchmarks/fuzz.py): hostile BVH text, binary match bodies and continuation tokens.

Each strategy starts from a valid input and damages it (truncation, deleted or repeated
lines, swapped tokens, flipped bytes, lengths that lie), so most examples get past the first
checks and reach the deeper code; a share of examples is plain random text or bytes.
Each target returns normally or raises one of the documented error types.
"""

from __future__ import annotations

import json
import signal
import struct
from contextlib import contextmanager

import numpy as np
from hypothesis import strategies as st

HANG_S = 5.0  # one example taking this long is a hang (a fuzzed input is at most a few KiB)

# Tokens that break a BVH line's meaning: keywords out of place, numbers that overflow or
# are not numbers, braces.
BVH_TOKENS = ["{", "}", "ROOT", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "MOTION",
              "HIERARCHY", "Frames:", "Frame", "Time:", "0", "-1", "1", "3", "6", "7",
              "99999999999999999999", "1e309", "-1e309", "nan", "inf", "-0", "0x10", "1e-320",
              "Xrotation", "Yposition", "Zrotation", "\t", "\x00", "é", ""]


def rare(draw) -> bool:
    """True one time in ten. Hypothesis leans to the smallest value of a strategy, so the
    undamaged choice is the small one (0) and the damage the rare one."""
    return draw(st.integers(0, 9)) == 9


class Hang(Exception):
    """An example ran past HANG_S."""


@contextmanager
def no_hang(seconds: float = HANG_S):
    """Raise Hang in the calling (main) thread when the block runs past `seconds`."""
    def alarm(signum, frame):
        raise Hang(f"no answer after {seconds} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# ------------------------------------------------------------------ BVH text


def small_bvh() -> str:
    """A valid two-joint BVH with an end site, three frames."""
    return """\
HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
0 90 0 0 0 0 10 0 0
1 90 0 5 0 0 10 5 0
2 90 0 10 0 0 10 10 0
"""


odd_numbers = st.one_of(
    st.floats().map(repr),
    st.floats(min_value=0, max_value=1e-300).map(repr),  # subnormal frame times: 1/t overflows
    st.integers(-2**70, 2**70).map(str),
    st.sampled_from(["1e309", "-1e309", "nan", "inf", "1e-320", "5e-324", "0", "-0", "1.", ".5",
                     "1e", "0x1", "1_000", "+3", "--1"]))


def _numbers(line: str) -> list[int]:
    """Positions of the words of `line` that read as numbers."""
    out = []
    for j, w in enumerate(line.split()):
        try:
            float(w)
        except ValueError:
            continue
        out.append(j)
    return out


@st.composite
def damaged_bvh(draw) -> str:
    lines = small_bvh().splitlines()
    for _ in range(draw(st.integers(1, 4))):
        how = draw(st.sampled_from(["drop", "repeat", "token", "insert", "swap", "number",
                                    "number"]))
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        if how == "drop":
            del lines[i]
        elif how == "repeat":
            lines.insert(i, lines[i])
        elif how == "token":
            words = lines[i].split()
            j = draw(st.integers(0, max(0, len(words) - 1)))
            new = draw(st.sampled_from(BVH_TOKENS))
            words[j:j + 1] = [new]
            lines[i] = " ".join(words)
        elif how == "number":  # a number of the file becomes an extreme or odd one
            numeric = [n for n, line in enumerate(lines) if _numbers(line)]
            n = draw(st.sampled_from(numeric)) if numeric else i
            words = lines[n].split()
            spots = _numbers(lines[n]) or [0]
            j = draw(st.sampled_from(spots))
            words[j:j + 1] = [draw(odd_numbers)]
            lines[n] = " ".join(words)
        elif how == "insert":
            lines.insert(i, " ".join(draw(st.lists(st.sampled_from(BVH_TOKENS), max_size=6))))
        else:
            k = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[k] = lines[k], lines[i]
    text = "\n".join(lines)
    if draw(st.booleans()):
        text = text[:draw(st.integers(0, len(text)))]
    return text


bvh_texts = st.one_of(damaged_bvh(), st.text(max_size=400))


# ------------------------------------------------------------------ binary match bodies

_PREFIX = struct.Struct("<4sI")
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64) | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner,
                                                                 max_size=4),
    max_leaves=12)
# values at the edges of a numeric field's type: json.dumps writes the non-finite ones as
# NaN / Infinity, which json.loads reads back
edge_values = st.sampled_from([float("inf"), float("-inf"), float("nan"), 1e300, -1, 2**63,
                               -2**63 - 1, True, "1", "", None, [], {}, 0.5])
HEADER_FIELDS = ["character", "database", "fps", "frames", "joint_count", "joints", "k",
                 "continuation", "start", "session", "frequency_scaling", "positions", "extra"]


def good_header(frames: int = 31, joints: int = 4) -> dict:
    return {"character": "biped", "database": "quad", "fps": 30.0, "frames": frames,
            "joint_count": joints}


@st.composite
def damaged_header(draw, joint_counts=(1, 2, 4, 6)) -> dict:
    # a second or more at 30 fps half the time, so that the window reaches the encoder
    frames = draw(st.one_of(st.sampled_from([31, 32, 45]), st.integers(1, 64)))
    header = good_header(frames, draw(st.sampled_from(joint_counts)))
    for _ in range(draw(st.sampled_from([0, 0, 1, 1, 2, 3]))):
        key = draw(st.sampled_from(HEADER_FIELDS))
        if draw(st.booleans()):
            header.pop(key, None)
        else:
            header[key] = draw(st.one_of(json_values, edge_values))
    return header


@st.composite
def binary_bodies(draw, joint_counts=(1, 2, 4, 6)) -> bytes:
    """A binary match body (phasematch.wire's layout) with its parts damaged."""
    header = draw(damaged_header(joint_counts))
    text = draw(st.binary(max_size=60)) if rare(draw) else json.dumps(header).encode()
    frames, joints = header.get("frames"), header.get("joint_count")
    count = frames * joints * 3 if isinstance(frames, int) and isinstance(joints, int) \
        and 0 < frames * joints * 3 <= 1 << 15 else draw(st.integers(0, 64))
    if rare(draw):
        count += draw(st.sampled_from([-1, 1, 2]))
    floats = draw(st.sampled_from(["motion", "motion", "special", "random"]))
    if floats == "motion":
        data = np.random.default_rng(max(count, 0)).normal(0, 50, max(count, 0)).astype("<f4").tobytes()
    elif floats == "special":
        data = np.full(max(count, 0), draw(st.sampled_from([np.nan, np.inf, -np.inf, 3e38, 0.0])),
                       dtype="<f4").tobytes()
    else:  # any bit pattern: NaNs, infinities, subnormals, huge values
        seed = draw(st.integers(0, 2**32 - 1))
        data = np.random.default_rng(seed).bytes(4 * max(count, 0))
    if count < 0:
        data = data[:-1]
    magic = draw(st.binary(min_size=4, max_size=4)) if rare(draw) else b"PMB1"
    n = draw(st.integers(0, 2**32 - 1)) if rare(draw) else len(text)
    body = _PREFIX.pack(magic, n) + text + data
    if rare(draw):
        body = body[:draw(st.integers(0, len(body)))]
    return body


binary_inputs = st.one_of(binary_bodies(), st.binary(max_size=200))


# ------------------------------------------------------------------ continuation tokens


def b64(data: bytes) -> str:
    import base64

    return base64.urlsafe_b64encode(data).rstrip(b"=").decode("ascii")


@st.composite
def tokens(draw, signer) -> str:
    """A token from `signer` (so its signature is right) over a damaged payload, or a
    damaged token string."""
    payload = {"v": 1, "b": "B", "d": "quad", "c": "biped", "i": 0, "f": 1.5, "t": 0.0}
    for _ in range(draw(st.integers(0, 3))):
        key = draw(st.sampled_from(list(payload) + ["x"]))
        if draw(st.booleans()):
            payload.pop(key, None)
        else:
            payload[key] = draw(st.one_of(json_values, edge_values))
    if rare(draw):
        raw = draw(st.binary(max_size=80))
    else:
        raw = json.dumps(payload).encode()  # signed garbage: only the parser stands in the way
    token = f"{b64(raw)}.{b64(signer._mac(raw))}"
    how = draw(st.sampled_from(["as is", "as is", "cut", "flip", "text"]))
    if how == "cut":
        token = token[:draw(st.integers(0, len(token)))]
    elif how == "flip":
        i = draw(st.integers(0, len(token) - 1))
        token = token[:i] + draw(st.sampled_from("A_-.=+/!é\x00")) + token[i + 1:]
    elif how == "text":
        token = draw(st.text(max_size=1100))
    return token
