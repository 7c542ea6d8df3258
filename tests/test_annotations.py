"""The annotation file (database_builder/annotations.py): its one-line errors, the per-frame
controls it makes, tags from file names, `phasematch tag`, and the file in a bundle."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from phasematch.database_builder.annotations import (
    BUNDLE_FILE,
    AnnotationError,
    Annotations,
    database_annotations,
    parse_annotations,
    resolve_annotations,
)
from phasematch.database_builder.frame_controls import (
    ClipTable,
    clip_tags,
    controls_for,
    frame_controls,
)
from phasematch.database_builder.gait_tags import GAITS, propose_gaits
from phasematch.matching.controls import MAX_TAGS, TagFilter

LABELS = {"dataset": "dataset-1", "content": "walk", "style": "active", "take": "001"}


def _cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "phasematch.cli", *args], capture_output=True,
                          text=True, check=False, timeout=300, cwd=cwd)


def _table(lengths=(100, 100, 50, 50), fps=10.0) -> ClipTable:
    """D1_001 and its mirror, dataset-1_walk_active_001 and its mirror."""
    names = ["D1_001", "D1_001_mirror", "dataset-1_walk_active_001",
             "dataset-1_walk_active_001_mirror"]
    lengths = np.array(lengths)
    return ClipTable(names, np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths,
                     np.array([False, True, False, True]), [{"content": "D1_001"}] * 2
                     + [LABELS] * 2, fps, "dog")


def _controls(text: str, table: ClipTable | None = None):
    return frame_controls(parse_annotations(text, "dog.toml"), table or _table())


def _frames(controls, tag: str) -> np.ndarray:
    return np.flatnonzero(controls.tags & controls.mask([tag]))


# ---------------------------------------------------------------- the parser's errors

# (file, words the one line must hold: the file, the line where it can tell, the key)
BAD_FILES = [
    ("colour = 1", ["dog.toml, line 1", "colour: unknown key"]),
    ("continuing_pose_bias = -0.5", ["line 1", "continuing_pose_bias", ">= 0"]),
    ("continuing_pose_bias = nan", ["continuing_pose_bias", "finite"]),
    ("continuing_pose_bias = true", ["continuing_pose_bias"]),
    ("name_tags = ['take']", ["name_tags", "content"]),
    ("clips = 3", ["clips", "array of tables"]),
    ("clips = [1, 2]", ["clips", "array of tables"]),
    ("clips = [{match = 'a', ranges = 3}]", ["clips[0].ranges", "array of tables"]),
    ("[[clips]]\ntags = ['a']", ["line 1", "clips[0].match: required"]),
    ("[[clips]]\nmatch = 'a'\nmatch_all = true", ["line 3", "clips[0].match_all: unknown key"]),
    ("[[clips]]\nmatch = 'a'\ncost_bias = inf", ["line 3", "clips[0].cost_bias", "finite"]),
    ("[[clips]]\nmatch = 'a'\ncost_bias = '1'", ["clips[0].cost_bias"]),
    ("[[clips]]\nmatch = 'a'\nblocked = 1", ["line 3", "clips[0].blocked", "true or false"]),
    ("[[clips]]\nmatch = 'a'\ntags = ['two words']", ["line 3", "clips[0].tags", "two words"]),
    ("[[clips]]\nmatch = 'a'\nmirrored = 'yes'", ["clips[0].mirrored"]),
    ("[[clips]]\nmatch = 'a'\n[[clips.ranges]]\ntags = ['x']",
     ["line 3", "clips[0].ranges[0]", "exactly one of frames"]),
    ("[[clips]]\nmatch = 'a'\n[[clips.ranges]]\nframes = [0, 5]\nseconds = [0, 1]",
     ["clips[0].ranges[0]", "both given"]),
    ("[[clips]]\nmatch = 'a'\n\n[[clips]]\nmatch = 'b'\n[[clips.ranges]]\nframes = [30, 10]",
     ["line 7", "clips[1].ranges[0].frames", "end 10", "start 30"]),
    ("[[clips]]\nmatch = 'a'\n[[clips.ranges]]\nframes = [-1, 10]", ["line 4", "start -1"]),
    ("[[clips]]\nmatch = 'a'\n[[clips.ranges]]\nframes = [0.5, 10]",
     ["line 4", "clips[0].ranges[0].frames", "whole frame numbers"]),
    ("[[clips]]\nmatch = 'a'\n[[clips.ranges]]\nseconds = [1, inf]",
     ["clips[0].ranges[0].seconds", "finite"]),
    ("[[clips]]\nmatch = 'a'\n[[clips.ranges]]\nframes = [1, 2]\nsit = true",
     ["line 5", "clips[0].ranges[0].sit: unknown key"]),
    ("clips = [{match = 'a', ranges = [{frames = [0, 1], tag = 'x'}]}]",
     ["dog.toml: clips[0].ranges[0].tag: unknown key"]),  # inline tables: no line
    ("[[clips]]\nmatch = 'a' 'b'\ntags = []", ["dog.toml, line 2", "not valid TOML"]),
    ("[[clips]]\nmatch = 'a'\ntags = [" + ", ".join(f"'t{i}'" for i in range(MAX_TAGS + 1))
     + "]", [f"{MAX_TAGS + 1} distinct tags", f"at most {MAX_TAGS}"]),
]


@pytest.mark.parametrize("text, words", BAD_FILES, ids=[f"bad-{i}" for i in range(len(BAD_FILES))])
def test_a_mistake_in_the_file_is_one_line_naming_the_file_the_line_and_the_key(text, words):
    with pytest.raises(AnnotationError) as caught:
        _controls(text)
    message = str(caught.value)
    assert "\n" not in message and message.startswith("dog.toml")
    assert all(word in message for word in words), message


# (file, words): mistakes only the clips show
BAD_FOR_THE_CLIPS = [
    ("[[clips]]\nmatch = 'D2_*'", ["line 2", "clips[0].match", "'D2_*' matches no clip of dog",
                                   "D1_001"]),
    ("[[clips]]\nmatch = 'D1_001_mirror'", ["matches no clip", "mirrored = true"]),
    ("[[clips]]\nmatch = 'D1_*'\n[[clips.ranges]]\nframes = [90, 101]",
     ["line 4", "clips[0].ranges[0].frames: end 101 is past clip D1_001's 100 frames"]),
    ("[[clips]]\nmatch = '*'\n[[clips.ranges]]\nframes = [0, 80]",  # the 50-frame clips
     ["end 80 is past clip dataset-1_walk_active_001's 50 frames"]),
    ("[[clips]]\nmatch = 'D1_*'\n[[clips.ranges]]\nseconds = [9.5, 10.5]",
     ["line 4", "clips[0].ranges[0].seconds: end 10.5 s is past", "10.000 s", "10 fps"]),
    ("[[clips]]\nmatch = 'D1_*'\n[[clips.ranges]]\nseconds = [1.01, 1.05]",
     ["[1.01, 1.05) holds no frame at 10 fps"]),
]


@pytest.mark.parametrize("text, words", BAD_FOR_THE_CLIPS,
                         ids=[f"clips-{i}" for i in range(len(BAD_FOR_THE_CLIPS))])
def test_a_pattern_or_range_the_clips_do_not_have_is_one_line(text, words):
    with pytest.raises(AnnotationError) as caught:
        _controls(text)
    message = str(caught.value)
    assert "\n" not in message and message.startswith("dog.toml")
    assert all(word in message for word in words), message


# ---------------------------------------------------------------- per-frame arrays


def test_ranges_in_frames_and_seconds_become_tags_biases_and_blocked_and_excluded_frames():
    controls = _controls("""
continuing_pose_bias = 0.25
name_tags = []
[[clips]]
match = "D1_*"
mirrored = false
tags = ["dog"]
cost_bias = 0.5
[[clips.ranges]]
frames = [10, 30]
tags = ["sit"]
cost_bias = 1.0
blocked = true
[[clips.ranges]]
seconds = [2.0, 4.0]          # frames 20..39 at 10 fps: overlaps the first range
tags = ["sit", "look"]
cost_bias = 2.0
[[clips.ranges]]
seconds = [9.0, 10.0]
excluded = true
""")
    assert controls.tag_names == ("dog", "sit", "look")
    assert controls.continuing_bias == 0.25
    np.testing.assert_array_equal(_frames(controls, "dog"), np.arange(100))
    np.testing.assert_array_equal(_frames(controls, "sit"), np.arange(10, 40))  # the union
    np.testing.assert_array_equal(_frames(controls, "look"), np.arange(20, 40))
    want = np.zeros(300)
    want[:100] = 0.5
    want[10:30] += 1.0
    want[20:40] += 2.0  # overlapping biases add
    np.testing.assert_array_equal(controls.bias, want)
    np.testing.assert_array_equal(np.flatnonzero(controls.blocked), np.arange(10, 30))
    np.testing.assert_array_equal(np.flatnonzero(controls.excluded), np.arange(90, 100))
    eligible = TagFilter(frozenset({"sit"}), frozenset({"look"})).eligible(controls)
    np.testing.assert_array_equal(np.flatnonzero(eligible), np.arange(10, 20))


def test_a_rule_covers_the_mirrored_copy_unless_it_says_which_side():
    both = _controls("name_tags = []\n[[clips]]\nmatch = 'D1_001'\ntags = ['a']")
    np.testing.assert_array_equal(_frames(both, "a"), np.arange(200))  # clip and mirror
    mirrored = _controls("name_tags = []\n[[clips]]\nmatch = 'D1_*'\nmirrored = true\n"
                         "[[clips.ranges]]\nframes = [0, 5]\nexcluded = true")
    np.testing.assert_array_equal(np.flatnonzero(mirrored.excluded), np.arange(100, 105))
    several = _controls("name_tags = []\n[[clips]]\nmatch = ['D1_*', 'dataset-?_walk_*']\n"
                        "mirrored = false\nblocked = true")
    np.testing.assert_array_equal(np.flatnonzero(several.blocked),
                                  np.r_[np.arange(100), np.arange(200, 250)])


def test_labelled_file_names_become_tags_unless_turned_off():
    table = _table()
    default = frame_controls(Annotations.none(), table)
    assert default.tag_names == ("active", "walk")
    np.testing.assert_array_equal(_frames(default, "walk"), np.arange(200, 300))
    assert clip_tags(default, table) == [[], [], ["active", "walk"], ["active", "walk"]]
    style = _controls("name_tags = ['style']")
    assert style.tag_names == ("active",)
    assert _controls("name_tags = []").tag_names == ()
    # a tag of the file and a file name's tag of one name are one tag
    union = _controls("[[clips]]\nmatch = 'D1_*'\ntags = ['walk']")
    assert union.tag_names == ("walk", "active")
    np.testing.assert_array_equal(_frames(union, "walk"), np.arange(300))


def test_file_name_tags_count_towards_the_limit():
    text = "[[clips]]\nmatch = 'D1_*'\ntags = [" + ", ".join(f"'t{i}'" for i in range(63)) + "]"
    with pytest.raises(AnnotationError, match="65 distinct tags .2 from file names, "
                                              "name_tags = \\[\\] drops those"):
        _controls(text)
    assert len(_controls("name_tags = []\n" + text).tag_names) == 63


def test_a_character_folder_gives_its_clips_to_the_annotations(synth_dirs, tmp_path):
    from phasematch.motion import CharacterData

    folder = tmp_path / "human"
    folder.mkdir()
    for i, bvh in enumerate(sorted(synth_dirs["biped"].glob("*.bvh"))[:2]):
        os.symlink(bvh, folder / f"dataset-2_{['run', 'walk'][i]}_tired_00{i}.bvh")
    data = CharacterData.load("human", folder, mirror=True)
    n = data.clips[0].features.n_frames
    annotations = parse_annotations(f"[[clips]]\nmatch = '*_run_*'\n[[clips.ranges]]\n"
                                    f"seconds = [0, 1]\ntags = ['start']\n"
                                    f"[[clips.ranges]]\nframes = [{n - 3}, {n}]\nexcluded = true")
    controls = controls_for(data, annotations)
    assert controls.tag_names == ("start", "run", "tired", "walk")
    assert controls.tags.shape == (data.n_frames,)
    fps = int(data.fps)
    np.testing.assert_array_equal(_frames(controls, "start"), np.r_[0:fps, n:n + fps])
    np.testing.assert_array_equal(np.flatnonzero(controls.excluded), np.r_[n - 3:n, 2 * n - 3:2 * n])
    assert _frames(controls, "tired").size == data.n_frames


def test_the_annotations_come_from_the_flag_else_the_folder_else_the_bundle(tmp_path):
    folder, bundle = tmp_path / "clips", tmp_path / "bundle"
    (bundle / "databases" / "dog").mkdir(parents=True)
    folder.mkdir()
    stored = bundle / "databases" / "dog" / BUNDLE_FILE
    stored.write_text("continuing_pose_bias = 3")
    given = tmp_path / "given.toml"
    given.write_text("continuing_pose_bias = 1")
    assert resolve_annotations(folder).source is None
    assert resolve_annotations(folder, stored=stored).continuing_pose_bias == 3
    (folder / "phasematch.toml").write_text("continuing_pose_bias = 2")
    assert resolve_annotations(folder, stored=stored).continuing_pose_bias == 2
    assert resolve_annotations(folder, given, stored).continuing_pose_bias == 1
    assert resolve_annotations(folder, "none", stored).text is None
    (tmp_path / "binary.toml").write_bytes(b"\xff\xfe")
    with pytest.raises(AnnotationError, match="binary.toml: not UTF-8 text"):
        resolve_annotations(folder, tmp_path / "binary.toml")
    chosen = database_annotations({"dog": str(folder)}, {}, bundle)
    assert chosen["dog"].source == str(folder / "phasematch.toml")
    with pytest.raises(ValueError, match="--annotations cat=FILE: no --character cat"):
        database_annotations({"dog": str(folder)}, {"cat": str(given)})


# ---------------------------------------------------------------- phasematch tag


def test_short_runs_join_the_neighbour_nearest_in_frequency():
    fps, gaits = 10.0, GAITS["quadruped"]
    speed = np.r_[np.full(20, 1.0), np.full(3, 2.5), np.full(20, 5.0)]  # walk, trot, gallop
    freq = np.r_[np.full(20, 1.0), np.full(3, 1.1), np.full(20, 3.0)]  # the blip's cadence: walk
    ranges = propose_gaits(speed, freq, fps, gaits, min_seconds=0.5)
    assert [(r.gait, r.start, r.end) for r in ranges] == [("walk", 0, 23), ("gallop", 23, 43)]
    assert ranges[0].speed == pytest.approx((20 * 1.0 + 3 * 2.5) / 23)
    assert ranges[0].frequency == pytest.approx((20 * 1.0 + 3 * 1.1) / 23)
    ranges = propose_gaits(speed, np.r_[freq[:20], np.full(3, 2.9), freq[23:]], fps, gaits)
    assert [(r.gait, r.start, r.end) for r in ranges] == [("walk", 0, 20), ("gallop", 20, 43)]
    assert [r.gait for r in propose_gaits(np.full(4, 9.0), np.ones(4), fps, gaits)] == ["gallop"]


def test_tag_proposes_the_synthetic_gaits_as_a_file_that_parses_back(tiny_bundle, synth_dirs,
                                                                      tmp_path):
    from phasematch.motion.synthetic import read_truth

    out = tmp_path / "quad.toml"
    result = _cli("tag", str(tiny_bundle), "--database", "quad", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"wrote {out}: database quad (quadruped):")
    text = out.read_text()
    annotations = parse_annotations(text, str(out))
    clips = json.loads((tiny_bundle / "databases" / "quad" / "clips.json").read_text())
    controls = frame_controls(annotations, ClipTable.from_clips_json(clips, "quad"))
    assert set(controls.tag_names) <= {g for g, _ in GAITS["quadruped"]}
    gaits = sum(((controls.tags & controls.mask([t])) != 0).astype(int)
                for t in controls.tag_names)
    assert (gaits == 1).all()  # every frame of every clip, one gait
    doc = tomllib.loads(text)
    assert len(doc["clips"]) == len(clips) // 2  # a rule per source clip covers its mirror
    agree = steady = 0
    for rule in doc["clips"]:
        gait = np.array(read_truth(synth_dirs["quadruped"] / f"{rule['match']}.bvh")["gait"])
        proposed = np.empty(len(gait), object)
        for r in rule["ranges"]:
            (a, b), (tag,) = r["frames"], r["tags"]
            assert b - a >= 30 or len(rule["ranges"]) == 1  # 0.5 s at 60 fps
            proposed[a:b] = tag
        assert proposed[-1] is not None and None not in proposed  # whole clips, no gaps
        keep = gait != "transition"
        agree += int((proposed[keep] == gait[keep]).sum())
        steady += int(keep.sum())
    assert agree / steady > 0.9
    # a comment per range gives its mean speed and frequency
    assert text.count("leg lengths/s, frequency ") == sum(len(c["ranges"]) for c in doc["clips"])


def test_tag_without_out_prints_the_file_and_keeps_an_existing_one(tiny_bundle, tmp_path):
    printed = _cli("tag", str(tiny_bundle), "--database", "biped", "--threshold", "walk=1.5")
    assert printed.returncode == 0, printed.stderr
    assert "walk < 1.5" in printed.stdout
    parse_annotations(printed.stdout)
    kept = tmp_path / "mine.toml"
    kept.write_text("# edited by hand\n")
    result = _cli("tag", str(tiny_bundle), "--database", "biped", "--out", str(kept))
    assert result.returncode == 2 and "--force" in result.stderr
    assert kept.read_text() == "# edited by hand\n"


def test_tags_help_states_the_thresholds_of_the_code():
    result = _cli("tag", "--help")
    for gaits in GAITS.values():
        line = " <= ".join(f"{g} < {b:.1f}" for g, b in gaits[:-1]) + f" <= {gaits[-1][0]}"
        assert line in result.stdout


# ---------------------------------------------------------------- the CLI's one line


@pytest.fixture(scope="module")
def bad_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("annotations") / "bad.toml"
    path.write_text("[[clips]]\nmatch = '*'\n[[clips.ranges]]\nframes = [10, 5]\n")
    return path


@pytest.fixture(scope="module")
def bad_bundle(tiny_bundle, tmp_path_factory):
    """tiny_bundle with a stored annotation file that does not parse."""
    path = tmp_path_factory.mktemp("annotations") / "garbage-bundle"
    shutil.copytree(tiny_bundle, path)
    (path / "databases" / "quad" / BUNDLE_FILE).write_text("colour = 'red'\n")
    return path


@pytest.mark.parametrize("line, words", [
    (("build --character biped={biped} --annotations biped={bad} --model {root}/none.pt "
      "--out {root}/b"), ["bad.toml, line 4", "clips[0].ranges[0].frames", "end 5"]),
    (("reindex {bundle} --character biped={biped} --character quad={quad} "
      "--annotations quad={bad} --out {root}/b"), ["bad.toml, line 4"]),
    (("reindex {bundle} --character biped={biped} --character quad={quad} "
      "--annotations cat={bad} --out {root}/b"), ["--annotations cat"]),
    ("build --character biped={biped} --annotations biped={root}/missing.toml --out {root}/b",
     ["missing.toml"]),
    ("build --character biped={biped} --annotations biped --out {root}/b", ["NAME=FILE"]),
    ("tag {bundle}", ["2 databases", "--database"]),
    ("tag {bundle} --database cat", ["cat", "biped, quad"]),
    ("tag {bundle} --database quad --threshold run=2", ["--threshold run", "walk, trot"]),
    ("tag {bundle} --database quad --threshold walk=5", ["--threshold", "increase"]),
    ("inspect {bad_bundle}", ["annotations.toml, line 1", "colour"]),
], ids=["build", "reindex", "reindex-name", "missing", "no-file", "tag-which", "tag-unknown",
        "tag-gait", "tag-order", "inspect"])
def test_a_bad_annotation_file_or_flag_is_one_line_and_exit_code_2(line, words, bad_file,
                                                                   bad_bundle, tiny_bundle,
                                                                   synth_dirs, tmp_path):
    values = {"bad": bad_file, "bad_bundle": bad_bundle, "root": tmp_path, "bundle": tiny_bundle,
              "biped": synth_dirs["biped"], "quad": synth_dirs["quadruped"]}
    result = _cli(*line.format(**values).split(), cwd=tmp_path)
    command = line.split()[0]
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert (last.startswith((f"phasematch {command}: ", f"usage: phasematch {command}"))
            or f"phasematch {command}: error:" in last), last
    assert all(word in last for word in words), last
    assert not (tmp_path / "b").exists()


# ---------------------------------------------------------------- in the bundle


def test_reindex_stores_the_file_tags_the_clips_and_applies_a_change(tiny_bundle, synth_dirs,
                                                                     tmp_path):
    from phasematch.bundle import read_manifest
    from phasematch.database_builder.build import assemble_bundle

    quad = tmp_path / "quad"
    quad.mkdir()
    for bvh in sorted(synth_dirs["quadruped"].glob("*.bvh")):
        os.symlink(bvh, quad / bvh.name)
    first = min(p.stem for p in quad.glob("*.bvh"))
    (quad / "phasematch.toml").write_text(
        f"continuing_pose_bias = 0.5\n[[clips]]\nmatch = '{first}'\ntags = ['chosen']\n"
        "[[clips.ranges]]\nframes = [0, 60]\nblocked = true\ncost_bias = 1.5\n")
    characters = {"quad": str(quad), "biped": str(synth_dirs["biped"])}
    out = tmp_path / "annotated"
    assemble_bundle(out, characters, source_bundle=tiny_bundle, calibration_queries=0,
                    log=lambda m: None)
    stored = out / "databases" / "quad" / BUNDLE_FILE
    assert stored.read_text() == (quad / "phasematch.toml").read_text()
    assert f"databases/quad/{BUNDLE_FILE}" in read_manifest(out)["files"]  # hashed, verified
    assert not (out / "databases" / "biped" / BUNDLE_FILE).exists()
    clips = json.loads((out / "databases" / "quad" / "clips.json").read_text())
    assert [c["name"] for c in clips if c["tags"]] == [first, f"{first}_mirror"]

    # the folder's file gone, a reindex keeps the stored one; an edit passed on applies
    (quad / "phasematch.toml").unlink()
    again = tmp_path / "again"
    assemble_bundle(again, characters, source_bundle=out, calibration_queries=0,
                    log=lambda m: None)
    assert (again / "databases" / "quad" / BUNDLE_FILE).read_text() == stored.read_text()
    edited = tmp_path / "edited.toml"
    edited.write_text(f"[[clips]]\nmatch = '{first}'\nexcluded = true\n")
    changed = tmp_path / "changed"
    result = _cli("reindex", str(again), "--character", f"quad={quad}", "--character",
                  f"biped={synth_dirs['biped']}", "--annotations", f"quad={edited}",
                  "--calibration-queries", "0", "--quiet", "--out", str(changed))
    assert result.returncode == 0, result.stderr
    shown = _cli("inspect", str(changed), "--json")
    quad_db = json.loads(shown.stdout)["databases"]["quad"]
    length = next(c["frames"] for c in clips if c["name"] == first)
    assert quad_db["excluded_frames"] == 2 * length and quad_db["blocked_frames"] == 0
    assert quad_db["tags"] == {} and quad_db["continuing_pose_bias"] == 0
    text = _cli("inspect", str(again)).stdout
    assert "annotations: databases/quad/annotations.toml" in text
    assert f"tags (1, frames each): chosen {2 * length}" in text
    assert "blocked frames 120, excluded frames 0" in text
    assert "cost bias: 120 frames (0 to 1.5); continuing pose bias 0.5" in text
