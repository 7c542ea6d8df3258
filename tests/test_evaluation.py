"""Evaluation: footfall frequency, the evaluate report and its gates, the plots."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from phasematch.cli import main
from phasematch.evaluation.cadence import footfall_frequency
from phasematch.evaluation.evaluate import evaluate
from phasematch.evaluation.goals import goal_checks, goals_markdown, rank_reports, shortfall
from phasematch.evaluation.report import check_thresholds
from phasematch.motion import compute_features, detect
from phasematch.motion.skeleton import leg_length
from phasematch.motion.synthetic import generate_clip, write_dataset
from phasematch.phase import circular_difference


def _feet(character: str, gait: str, seed: int):
    motion, truth = generate_clip(character, [gait], seed=seed, segment_seconds=5.0)
    pos = motion.global_positions()
    info = detect(motion, positions=pos)
    f = compute_features(pos, info, motion.skeleton.parents, motion.fps)
    return f, motion, info, truth


@pytest.mark.parametrize("character,gait", [("biped", "walk"), ("biped", "run"),
                                            ("quadruped", "walk"), ("quadruped", "trot")])
def test_footfall_frequency_recovers_ground_truth(character, gait):
    f, motion, info, truth = _feet(character, gait, seed=3)
    est = footfall_frequency(f.foot_heights, f.foot_speeds, motion.fps,
                             size=leg_length(motion.skeleton, info))
    want = float(np.mean(truth["frequency"]))
    assert est is not None and abs(est / want - 1) < 0.10, (est, want)


def test_footfall_frequency_is_none_when_standing():
    f, motion, info, _ = _feet("biped", "idle", seed=1)
    assert footfall_frequency(f.foot_heights, f.foot_speeds, motion.fps,
                              size=leg_length(motion.skeleton, info)) is None


def test_circular_difference_wraps():
    assert np.allclose(circular_difference([0.95, 0.05, 0.5], [0.05, 0.95, 0.0]), [-0.1, 0.1, -0.5])


@pytest.fixture(scope="module")
def held_out(tmp_path_factory) -> Path:
    """Two short synthetic biped clips that are not in the tiny bundle (renamed: split by clip)."""
    raw = tmp_path_factory.mktemp("heldout_raw")
    write_dataset(raw, "biped", clips=2, seed=123, segment_seconds=2.5)
    out = tmp_path_factory.mktemp("heldout")
    for p in raw.iterdir():
        shutil.copy(p, out / f"held-{p.name}")
    return out


@pytest.fixture(scope="module")
def evaluated(tiny_bundle, synth_dirs, held_out, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "report.json"
    rc = main(["evaluate", str(tiny_bundle), "--queries", str(held_out), "--json", str(out),
               "--database-truth", str(synth_dirs["biped"]), "--database-truth", str(synth_dirs["quadruped"]),
               "--min-label-accuracy", "0", "--max-clip-share", "1", "--no-progress", "--online"])
    return rc, json.loads(out.read_text())


def test_evaluate_reports_every_metric(evaluated):
    rc, report = evaluated
    assert rc == 0 and report["passed"]
    assert report["clips"] == 2 and report["clips_with_truth"] == 2
    assert set(report["databases"]) == {"biped", "quad"}
    assert report["databases"]["biped"]["relation"] == "same"
    assert report["databases"]["quad"]["relation"] == "cross"
    assert not report["overlap"]["biped"]
    for entry in report["databases"].values():
        for mode in ("scaled", "unscaled"):
            m = entry[mode]
            assert {"cadence", "speed", "gait", "phase", "cost", "start"} <= set(m)
            assert {"median_ratio", "p25", "p75", "iqr", "error", "windows"} <= set(m["cadence"])
            assert {"spearman", "units"} <= set(m["speed"])
            assert {"walk_target_speed", "run_target_speed", "walk_spearman", "run_spearman",
                    "top_clip_share", "per_label"} <= set(m["gait"])
            assert 0 < m["gait"]["top_clip_share"] <= 1
            assert m["gait"]["per_label"]  # (synthetic gaits carry labels)
            for label, g in m["gait"]["per_label"].items():  # the top clip of each gait too
                assert 0 < g["top_clip_share"] <= 1 and g["source_clips_used"] >= 1
                assert not g["top_clip"].endswith("_mirror")  # (a mirror counts as its clip)
                assert g["top_clip_share"] >= 1 / g["source_clips_used"]
            assert m["phase"]["frames"] > 0 and 0 <= m["phase"]["median_error"] <= 0.5
        s = entry["smoothness"]
        assert {"jump", "jump_no_inertialization", "motion_elsewhere", "ratio"} <= set(s)
        assert s["transitions"] > 0 and s["motion_elsewhere"] > 0
        for mode in ("scaled", "online"):  # footfalls from the motion, offline and online
            steps = entry[mode]["footfalls"]["all"]
            assert steps["clips"] == 2 and 0 <= steps["cadence_hit"] <= 1
            assert 0 <= steps["offset_median"] <= 0.5 and steps["footfalls"] > 0
        assert entry["replayed"] == {"scaled": 2, "unscaled": 2, "online": 2}
    tables = report["tables"]
    assert set(tables["avgpose_error"]) == set(tables["manifold_overlap"]) == {"biped", "quad"}
    for name, t1 in tables["avgpose_error"].items():
        assert t1["frames"] > 0 and 0 < t1["median_cm"] and np.isfinite(t1["mean_cm"])
        assert 0 <= tables["manifold_overlap"][name]["overlap"] <= 1
    label = report["databases"]["biped"]["scaled"]["label_retrieval"]
    assert label["label_source"] == "ground-truth gait per frame"
    assert label["frames"] > 0 and 0 <= label["accuracy"] <= 1
    # the product's goals read the report's own numbers, on both paths
    goals = {(g["goal"], g["path"], g["database"]): g for g in report["goals"]}
    for path, mode in (("offline", "scaled"), ("online", "online")):
        spearman = goals[("speed Spearman", path, "quad")]
        assert spearman["value"] == report["databases"]["quad"][mode]["speed"]["spearman"]
        assert spearman["met"] == (spearman["value"] >= 0.9)
        assert ("same character: gait accuracy", path, "biped") in goals
    assert goals[("Table 2: manifold overlap", None, "quad")]["value"] == \
        report["tables"]["manifold_overlap"]["quad"]["overlap"]
    # The tiny model is barely trained: the cadence is measured, not judged, here.
    cad = report["databases"]["biped"]["scaled"]["cadence"]
    assert cad["windows"] > 0 and cad["median_ratio"] > 0 and cad["p25"] <= cad["median_ratio"] <= cad["p75"]


def test_impossible_threshold_exits_3(tiny_bundle, held_out, capsys):
    rc = main(["evaluate", str(tiny_bundle), "--queries", str(held_out), "--max-clips", "1",
               "--no-unscaled", "--no-progress", "--min-label-accuracy", "1.01"])
    assert rc == 3
    assert "--min-label-accuracy 1.01" in capsys.readouterr().err


def test_thresholds_fail_when_unmeasured_and_pass_when_met():
    def db(rel, **scaled):
        base = {"label_retrieval": {"accuracy": None}, "speed": {"spearman": None},
                "cadence": {"error": None}, "gait": {"top_clip_share": None}}
        for k, v in scaled.items():
            base[k] = v
        return {"relation": rel, "scaled": base}

    report = {"databases": {"human": db("same", label_retrieval={"accuracy": 0.8}),
                            "dog": db("cross", speed={"spearman": 0.6}, cadence={"error": 0.05},
                                      gait={"top_clip_share": 0.2})}}
    ok = check_thresholds(report, min_label_accuracy=0.7, min_speed_spearman=0.5,
                          max_cadence_error=0.1, max_clip_share=0.3)
    assert len(ok) == 4 and all(c["ok"] for c in ok)
    bad = check_thresholds(report, min_label_accuracy=0.9, max_cadence_error=0.01)
    assert [c["ok"] for c in bad] == [False, False]
    report["databases"]["dog"]["scaled"]["speed"]["spearman"] = None
    (c,) = check_thresholds(report, min_speed_spearman=-1)
    assert not c["ok"] and "not measured" in c["message"]


def _goal_report(spearman: float, offset: float, *, online_spearman: float | None = 0.95,
                 tables: bool = False) -> dict:
    def mode(spearman):
        return {"speed": {"spearman": spearman},
                "footfalls": {"run": {"offset_median": offset, "cadence_hit": 0.9}}}
    report = {"databases": {"dog": {"relation": "cross", "scaled": mode(spearman),
                                    "online": mode(online_spearman)},
                            "human": {"relation": "same", "scaled": {}}}}
    if tables:
        report["tables"] = {"avgpose_error": {"dog": {"mean_cm": 1.0}},
                            "manifold_overlap": {"dog": {"overlap": 1.0}}}
    return report


def test_goals_are_met_at_their_target_and_missed_beyond_it():
    checks = {(c["goal"], c["path"]): c for c in goal_checks(_goal_report(0.9, 0.10, online_spearman=None))}
    assert checks[("speed Spearman", "offline")]["met"]  # at least 0.9: 0.9 is met
    assert checks[("runs: footfall offset, steps", "offline")]["met"]  # at most 0.10
    assert not checks[("speed Spearman", "online")]["met"]  # not measured
    assert shortfall(checks[("speed Spearman", "online")]) == 1.0
    assert not checks[("same character: gait accuracy", "offline")]["met"]
    missed = {(c["goal"], c["path"]): c for c in goal_checks(_goal_report(0.72, 0.15))}
    assert not missed[("speed Spearman", "offline")]["met"]
    assert shortfall(missed[("speed Spearman", "offline")]) == pytest.approx(0.2)
    assert shortfall(missed[("runs: footfall offset, steps", "offline")]) == pytest.approx(0.5)
    assert "MISSED" in goals_markdown(list(missed.values()))


def test_trainings_rank_by_goals_met_then_by_shortfall_on_the_checks_all_share():
    ranked = rank_reports({"near": _goal_report(0.89, 0.11), "far": _goal_report(0.5, 0.3),
                           "met": _goal_report(0.95, 0.05)})
    assert [r["name"] for r in ranked] == ["met", "near", "far"]
    assert ranked[1]["met"] == ranked[2]["met"] and ranked[1]["shortfall"] < ranked[2]["shortfall"]
    # the tables' checks count only where every report has them
    ranked = rank_reports({"tables": _goal_report(0.5, 0.3, tables=True), "plain": _goal_report(0.89, 0.11)})
    assert ranked[0]["name"] == "plain" and ranked[0]["checks"] == ranked[1]["checks"]


def test_queries_inside_the_database_are_flagged(tiny_bundle, synth_dirs):
    report = evaluate(tiny_bundle, synth_dirs["biped"], max_clips=1, compare_unscaled=False,
                      log=lambda m: None)
    assert len(report["overlap"]["biped"]) == 1
    assert any("in database 'biped'" in w for w in report["warnings"])
    assert report["databases"]["biped"]["scaled"]["label_retrieval"]["accuracy"] is None


def test_plot_writes_four_pngs(tiny_bundle, synth_dirs, tmp_path):
    import matplotlib.image as mpimg

    rc = main(["plot", str(tiny_bundle), "--out", str(tmp_path), "--clips", "2",
               "--database-truth", str(synth_dirs["biped"])])
    assert rc == 0
    names = ["manifold.png", "phase_frequency.png", "codebook_usage.png", "match_costs.png"]
    for name in names:
        path = tmp_path / name
        assert path.stat().st_size > 1000
        img = mpimg.imread(path)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
        assert float(np.ptp(img[..., :3])) > 0  # not a blank canvas


def test_phase_plot_shows_cyclic_gaits_first():
    from types import SimpleNamespace as NS

    from phasematch.evaluation.plots import _clip_order

    contents = ["bow", "walk", "bow", "run", "walk", "jump"]
    clips = [NS(mirrored=False, labels={"content": c}) for c in contents]
    clips.insert(1, NS(mirrored=True, labels={"content": "walk"}))  # a mirror is never shown
    order = _clip_order(NS(clips=clips))
    # one clip per label, walk and run first, then the other labels, then the remaining clips
    assert order[:4] == [2, 4, 0, 6]
    assert sorted(order) == [0, 2, 3, 4, 5, 6]


def test_table_1_is_the_mean_joint_distance_and_table_2_the_share_of_shared_codes(tiny_bundle):
    """Against known answers: an average-pose network off by (3, 4, 0) cm on every joint has
    a 5 cm error; codes used by the other character count, the others do not."""
    from phasematch.engine import Engine
    from phasematch.evaluation.tables import avgpose_error, manifold_overlap
    from phasematch.motion import Motion, compute_features

    engine = Engine(tiny_bundle)
    ch, db = engine.character("quad"), engine.database("quad")

    class Offset:  # the clip's own local positions, shifted: stands in for the network
        def __init__(self):
            self.calls = []

        def predict(self, manifold):
            clip, start = self.calls.pop(0)
            n = len(manifold)
            m = Motion(ch.skeleton, clip.fps, np.asarray(db.rotations[start:start + n], np.float64),
                       np.asarray(db.translations[start:start + n], np.float64))
            local = compute_features(m.global_positions(), ch.info, ch.skeleton.parents,
                                     clip.fps).local_positions.astype(np.float64)
            return (local + np.array([3.0, 4.0, 0.0])).reshape(n, -1)

    fake = Offset()
    fake.calls = [(c, int(s)) for c, s in zip(db.clips, db.clip_starts)]
    ch.avgpose = fake
    t1 = avgpose_error(engine, "quad", batch=10**9)
    assert t1["mean_cm"] == pytest.approx(5.0) and t1["frames"] == sum(c.frames for c in db.clips)

    engine.databases["biped"].embedding["code"] = np.array([0, 0, 1, 2])
    engine.databases["quad"].embedding["code"] = np.array([1, 3, 3, 3, 2])
    t2 = manifold_overlap(engine)
    assert t2["biped"] == {"overlap": 0.5, "codes_used": 3, "codes_shared": 2, "frames": 4}
    assert t2["quad"] == {"overlap": 0.4, "codes_used": 3, "codes_shared": 2, "frames": 5}


def test_walk_and_run_accuracy_counts_the_frames_whose_speed_agrees_by_content_and_by_gait():
    """A walk that starts standing (30 frames) and then walks at 1.2 leg lengths/s, and a
    run at 3: the standing start is left out (a frame counts once its 1 s mean reaches 0.5,
    from frame 27 on); a run played from a dash is a miss by content and a hit by gait."""
    from types import SimpleNamespace

    from phasematch.evaluation.metrics import gait_accuracy
    from phasematch.evaluation.queries import QueryClip

    def query(content, speed):
        n = len(speed)
        return QueryClip(content, Path(content), "human", 30.0, np.zeros((n, 2, 3)),
                         np.asarray(speed) * 0.9, [], [content] * n, content, None, leg=0.9)

    walk = query("walk", [0.0] * 30 + [1.2] * 60)
    run = query("run", [3.0] * 60)
    db_content = ["walk", "walk-left", "run", "dash"]
    walked = np.zeros(90, int)
    walked[50:60] = 2  # ten steady walk frames played from a run: a miss either way
    walked[60:70] = 1  # ten from a sideways walk: a miss by content, a hit by gait
    out = gait_accuracy([(walk, SimpleNamespace(clip=walked)),
                         (run, SimpleNamespace(clip=np.full(60, 3)))], db_content)
    assert out["excluded_frames"] == 27 and out["frames"] == 63 + 60
    assert out["per_label"]["walk"]["accuracy"] == pytest.approx(round(43 / 63, 4))
    assert out["per_label"]["walk"]["gait_accuracy"] == pytest.approx(round(53 / 63, 4))
    assert out["per_label"]["run"] == {"accuracy": 0.0, "gait_accuracy": 1.0, "frames": 60}
    assert out["gait_accuracy"] == pytest.approx(round(113 / 123, 4))


def test_the_start_is_counted_in_source_cycles_from_the_source_moving_to_the_target_moving():
    """A source standing 30 frames, then walking at 1.2 leg lengths/s and striking once a
    second (30 fps): it moves from frame 22 (its 1 s mean reaches 0.3); a target that moves
    from frame 45 on took 23 frames, 0.77 cycles; one that stops within half a second of
    starting has not started; one that never moves is counted apart."""
    from types import SimpleNamespace

    from phasematch.evaluation.metrics import STILL_BODY_SPEED, start_cycles, start_metrics
    from phasematch.evaluation.queries import QueryClip

    n = 120
    speed = np.r_[np.zeros(30), np.full(n - 30, 1.2)]
    walk = QueryClip("walk", Path("walk"), "human", 30.0, np.zeros((n, 2, 3)), speed * 0.9, [],
                     ["walk"] * n, "walk", None, {"rate": 1.0, "footfalls": np.zeros(0)}, 0.9)
    still, moves = STILL_BODY_SPEED - 0.1, STILL_BODY_SPEED + 0.1
    late = np.r_[np.full(45, still), np.full(n - 45, moves)]
    assert start_cycles(walk, late) == pytest.approx(23 / 30)
    flicker = late.copy()
    flicker[30:40] = moves  # ten frames, under the half second it must hold
    assert start_cycles(walk, flicker) == pytest.approx(23 / 30)
    assert start_cycles(walk, np.full(n, still)) == float("inf")
    assert start_cycles(dataclasses.replace(walk, steps=None), late) is None
    global_speed = np.r_[late, np.full(n, still)]  # database body speed: two "clips"
    report = start_metrics([(walk, SimpleNamespace(global_frame=np.arange(n))),
                            (walk, SimpleNamespace(global_frame=np.arange(n, 2 * n)))], global_speed)
    assert report["walk"] == {"clips": 2, "median_cycles": round(23 / 30, 4),
                              "within_one_cycle": 0.5, "never": 1}
