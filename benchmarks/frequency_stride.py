"""The model's frequency against the stride measured from the feet, by speed band (issue 24).

    python benchmarks/frequency_stride.py BUNDLE [--seconds 2] [--json OUT]

Per database of the bundle (its clips, embedded by the bundle's model: the training data when
the bundle holds it), 2 s windows with a 1 s hop.  Per window: the mean root speed; the
stride rate of the counting foot (evaluation.footfalls: one hind foot of a quadruped, one foot
of a biped; strike to strike, at least two strikes in the window); the predicted frequency
(median over the window's frames); the rate the phase advances (its unwrapped advance over
the window).  Bands: still (root under 5 cm/s and no foot strike), body still (no joint
faster than the training's stillness threshold anywhere in the window: data.still_frames),
0-20, 20-60, 60-150, 150-250, over 250 cm/s.  Printed per band: windows, median predicted
f, median stride, the median of predicted / stride, the share within 15%, the median of
phase advance / predicted f, the median amplitude (mean |A| over the latent channels) over
that of the windows moving faster than 20 cm/s, and the share of windows whose amplitude
is under a fifth of it (near zero).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from phasematch.database_builder.data import still_frames
from phasematch.engine import Engine
from phasematch.motion import Motion, compute_features
from phasematch.motion.footfalls import stepping_feet, strike_times
from phasematch.motion.skeleton import leg_length

BANDS = [("0-20", 0, 20), ("20-60", 20, 60), ("60-150", 60, 150), ("150-250", 150, 250),
         ("over 250", 250, np.inf)]


def windows_of(engine: Engine, name: str, seconds: float) -> list[dict]:
    db, ch = engine.database(name), engine.character(name)
    size = leg_length(ch.skeleton, ch.info)
    out = []
    for clip, start in zip(db.clips, db.clip_starts):
        start, n, fps = int(start), clip.frames, clip.fps
        if n < seconds * fps:
            continue
        motion = Motion(ch.skeleton, fps, np.asarray(db.rotations[start:start + n], np.float64),
                        np.asarray(db.translations[start:start + n], np.float64))
        feats = compute_features(motion.global_positions(), ch.info, ch.skeleton.parents, fps)
        one, _ = stepping_feet(feats.local_positions, ch.info)
        still = still_frames(feats, size)
        strikes = strike_times(feats.foot_heights[:, one], feats.foot_speeds[:, one], fps,
                               size=size)
        any_strike = np.sort(np.concatenate([
            strike_times(feats.foot_heights[:, f], feats.foot_speeds[:, f], fps, size=size)
            for f in range(len(ch.info.feet))]))
        freq = np.asarray(db.embedding["frequency"][start:start + n], np.float64)
        phase = np.asarray(db.embedding["phase"][start:start + n], np.float64)
        amp = np.linalg.norm(np.asarray(db.embedding["amplitude"][start:start + n]), axis=-1)
        w, hop = round(seconds * fps), round(fps)
        for a in range(0, n - w + 1, hop):
            b = a + w
            t0, t1 = a / fps, (b - 1) / fps
            inside = strikes[(strikes >= t0) & (strikes <= t1)]
            stride = (len(inside) - 1) / (inside[-1] - inside[0]) if len(inside) >= 2 else None
            advance = np.mod(np.diff(phase[a:b]) + 0.5, 1.0) - 0.5
            out.append({
                "clip": clip.name,
                "speed": float(feats.root_speed[a:b].mean()),
                "stride": None if stride is None else float(stride),
                "stepping": bool(((any_strike >= t0) & (any_strike <= t1)).any()),
                "f": float(np.median(freq[a:b])),
                "advance": float(advance.sum() / (t1 - t0)),
                "amplitude": float(amp[a:b].mean()),
                "body_still": bool(still[a:b].all()),
            })
    return out


def band_table(rows: list[dict]) -> list[dict]:
    table = []
    still = [r for r in rows if r["speed"] < 5 and not r["stepping"]]
    body_still = [r for r in rows if r["body_still"]]
    groups = [("still", still), ("body still", body_still)] + [
        (label, [r for r in rows if lo <= r["speed"] < hi]) for label, lo, hi in BANDS]
    moving = np.median([r["amplitude"] for r in rows if r["speed"] >= 20] or [np.nan])
    for label, sel in groups:
        strided = [r for r in sel if r["stride"] is not None and r["f"] > 0]
        ratio = np.array([r["f"] / r["stride"] for r in strided])
        adv = np.array([r["advance"] / r["f"] for r in sel if r["f"] > 0])
        table.append({
            "band": label, "windows": len(sel), "with_stride": len(strided),
            "f_median": _med([r["f"] for r in sel]),
            "stride_median": _med([r["stride"] for r in strided]),
            "f_over_stride": _med(ratio),
            "within_15pct": round(float(np.mean(np.abs(ratio - 1) <= 0.15)), 3) if len(ratio) else None,
            "advance_over_f": _med(adv),
            "advance_within_15pct": round(float(np.mean(np.abs(adv - 1) <= 0.15)), 3) if len(adv) else None,
            "amplitude_median": _med([r["amplitude"] for r in sel]),
            "amplitude_over_moving": _med([r["amplitude"] / moving for r in sel]),
            "near_zero_amplitude": round(float(np.mean(
                [r["amplitude"] < 0.2 * moving for r in sel])), 3) if sel else None})
    return table


def _med(x) -> float | None:
    x = np.asarray(list(x), dtype=np.float64)
    return round(float(np.median(x)), 3) if len(x) else None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bundle")
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--json", help="write the tables as JSON")
    args = p.parse_args()
    engine = Engine(args.bundle)
    report = {}
    for name in engine.databases:
        rows = windows_of(engine, name, args.seconds)
        report[name] = band_table(rows)
        print(f"\n{name}: {len(rows)} windows of {args.seconds:g} s\n")
        print("| band cm/s | windows (with stride) | predicted f | foot stride | f / stride | "
              "within 15% | phase advance / f | advance within 15% | amplitude | "
              "/ moving | near zero |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in report[name]:
            print(f"| {r['band']} | {r['windows']} ({r['with_stride']}) | {r['f_median']} | "
                  f"{r['stride_median']} | {r['f_over_stride']} | {r['within_15pct']} | "
                  f"{r['advance_over_f']} | {r['advance_within_15pct']} | {r['amplitude_median']} | "
                  f"{r['amplitude_over_moving']} | {r['near_zero_amplitude']} |")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
