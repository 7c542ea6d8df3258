"""`phasematch plot`: pictures of a bundle (headless matplotlib, PNG).

- manifold.png: PCA (SVD) of the phase-manifold points of every database, coloured by
  codebook entry, one marker per character: curves shared by the characters;
- phase_frequency.png: phase and frequency over time for a few database clips, with
  their labels (ground-truth gaits where `--database-truth` finds them);
- codebook_usage.png: share of frames per codebook entry, per character;
- match_costs.png: histograms of the cost terms of the segments matched when a few
  clips of each character are replayed against every database.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from phasematch.clients.replay import EngineMatcher, run_replay, target_from_engine
from phasematch.engine import Engine
from phasematch.evaluation.queries import DatabaseTruth
from phasematch.motion import Motion

MARKERS = ["o", "^", "s", "D", "v", "P", "X", "*"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def pca_2d(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projection on the two main axes (numpy SVD) and the variance share of each axis."""
    x = np.asarray(points, dtype=np.float64)
    x = x - x.mean(axis=0, keepdims=True)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    var = s ** 2 / max((s ** 2).sum(), 1e-12)
    return x @ vt[:2].T, var[:2]


def plot_manifold(engine, out: Path, *, per_character: int = 4000, seed: int = 0) -> Path:
    plt = _pyplot()
    rng = np.random.default_rng(seed)
    points, codes, owner = [], [], []
    for i, (name, db) in enumerate(engine.databases.items()):
        n = len(db.embedding["code"])
        pick = np.sort(rng.choice(n, min(per_character, n), replace=False))
        points.append(np.asarray(db.embedding["manifold"][pick]))
        codes.append(np.asarray(db.embedding["code"][pick]))
        owner.append(np.full(len(pick), i))
    xy, var = pca_2d(np.concatenate(points))
    codes_all, owner_all = np.concatenate(codes), np.concatenate(owner)
    size = int(engine.manifest["training"]["model_config"].get("codebook_size", codes_all.max() + 1))
    fig, ax = plt.subplots(figsize=(8, 7), dpi=110)
    cmap = plt.get_cmap("tab20" if size <= 20 else "nipy_spectral")
    for i, name in enumerate(engine.databases):
        sel = owner_all == i
        sc = ax.scatter(xy[sel, 0], xy[sel, 1], c=codes_all[sel], cmap=cmap, vmin=0, vmax=max(size - 1, 1),
                        marker=MARKERS[i % len(MARKERS)], s=9, alpha=0.6, linewidths=0,
                        label=f"{name} ({sel.sum()} frames)")
    fig.colorbar(sc, ax=ax, label="codebook entry")
    leg = ax.legend(loc="upper right", markerscale=2.5)
    for h in leg.legend_handles:
        h.set_color("0.3")
    ax.set_xlabel(f"PC 1 ({100 * var[0]:.0f} % of variance)")
    ax.set_ylabel(f"PC 2 ({100 * var[1]:.0f} % of variance)")
    ax.set_title("Phase manifold of all characters (PCA), coloured by codebook entry")
    ax.set_aspect("equal", adjustable="datalim")
    path = out / "manifold.png"
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


CYCLIC_CONTENT = ("walk", "run", "jog", "trot", "gallop", "dash")  # shown first, in this order


def _clip_order(db) -> list[int]:
    """A database's clips worth showing first: not mirrored, one per content label, the
    cyclic gaits before the rest (a bow says little about the phase), then file order."""
    idx = [i for i, c in enumerate(db.clips) if not c.mirrored] or list(range(len(db.clips)))

    def rank(i: int) -> int:
        content = db.clips[i].labels.get("content")
        return CYCLIC_CONTENT.index(content) if content in CYCLIC_CONTENT else len(CYCLIC_CONTENT)

    first, seen = [], set()
    for i in sorted(idx, key=rank):
        content = db.clips[i].labels.get("content")
        if content is not None and content not in seen:
            first.append(i)
            seen.add(content)
    chosen = set(first)
    return first + [i for i in idx if i not in chosen]


def _pick_clips(engine, n: int) -> list[tuple[str, int]]:
    """n database clips taken in turn from each database, in `_clip_order`."""
    lists = {name: _clip_order(db) for name, db in engine.databases.items()}
    out, k = [], 0
    while len(out) < n and any(k < len(v) for v in lists.values()):
        for name, idx in lists.items():
            if k < len(idx) and len(out) < n:
                out.append((name, idx[k]))
        k += 1
    return out


def plot_phase_frequency(engine, out: Path, *, clips: int = 4, truth_dirs: list | None = None) -> Path:
    plt = _pyplot()
    picked = _pick_clips(engine, clips)
    truths = ({name: DatabaseTruth(db, [Path(d) for d in truth_dirs])
               for name, db in engine.databases.items()}
              if truth_dirs else {})
    fig, axes = plt.subplots(len(picked), 1, figsize=(11, 2.4 * len(picked) + 0.6), dpi=100, squeeze=False)
    for ax, (name, ci) in zip(axes[:, 0], picked):
        db = engine.database(name)
        clip = db.clips[ci]
        s, n = int(db.clip_starts[ci]), clip.frames
        t = np.arange(n) / clip.fps
        phase = np.asarray(db.embedding["phase"][s:s + n])
        freq = np.asarray(db.embedding["frequency"][s:s + n])
        ax.scatter(t, phase, s=3, color="tab:blue", label="phase (cycles)")
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("phase", color="tab:blue")
        ax2 = ax.twinx()
        ax2.plot(t, freq, color="tab:red", lw=1.4, label="frequency (Hz)")
        ax2.set_ylabel("Hz", color="tab:red")
        ax2.set_ylim(0, max(3.0, float(np.percentile(freq, 99)) * 1.15))
        tr = truths.get(name)
        label = clip.labels.get("content", clip.name)
        if tr is not None and tr.available and tr.files.get(ci) is not None:
            gaits, _ = tr.at(np.full(n, ci), np.arange(n))
            edges = [0] + [i for i in range(1, n) if gaits[i] != gaits[i - 1]] + [n]
            palette = {"idle": "0.85", "walk": "#cde8c4", "run": "#f6d6a8", "trot": "#f6d6a8",
                       "gallop": "#f3b6b6"}
            for a, b in itertools.pairwise(edges):
                g = gaits[a]
                ax.axvspan(t[a], t[b - 1], color=palette.get(g, "white"), alpha=0.6, lw=0, zorder=0)
                if g is not None and b - a > clip.fps * 0.8:
                    ax.text((t[a] + t[b - 1]) / 2, 0.97, g, ha="center", va="top", fontsize=9,
                            transform=ax.get_xaxis_transform(), zorder=5,
                            bbox={"facecolor": "white", "alpha": 0.8, "lw": 0, "pad": 1.5})
            ax2.plot(t, tr.frequency[ci], color="tab:red", lw=1.0, ls="--", label="true frequency (Hz)")
            label = "ground-truth gaits shaded"
        ax.set_title(f"{name}: {clip.name}  [{label}]", fontsize=10, loc="left")
        handles = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
        ax.legend(handles, [h.get_label() for h in handles], loc="lower right", fontsize=7,
                  markerscale=3, framealpha=0.9).set_zorder(6)
        ax.set_xlim(0, t[-1] if n > 1 else 1)
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    path = out / "phase_frequency.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_codebook_usage(engine, out: Path) -> Path:
    plt = _pyplot()
    names = list(engine.databases)
    size = int(engine.manifest["training"]["model_config"].get("codebook_size", 0))
    counts = {n: np.bincount(np.asarray(engine.database(n).embedding["code"]).astype(int),
                             minlength=size) for n in names}
    size = max(len(c) for c in counts.values())
    fig, ax = plt.subplots(figsize=(max(7, 0.32 * size + 2), 4.2), dpi=100)
    width = 0.8 / len(names)
    x = np.arange(size)
    for i, n in enumerate(names):
        c = np.pad(counts[n], (0, size - len(counts[n])))
        share = c / max(c.sum(), 1)
        ax.bar(x + (i - (len(names) - 1) / 2) * width, share, width,
               label=f"{n}: {int((c > 0).sum())} of {size} entries used")
    ax.set_xticks(x)
    ax.set_xticklabels([str(i) for i in x], fontsize=7)
    ax.set_xlabel("codebook entry")
    ax.set_ylabel("share of the character's frames")
    ax.set_title("Codebook usage per character")
    ax.legend()
    fig.tight_layout()
    path = out / "codebook_usage.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def replay_costs(engine, clips: int = 2) -> dict[tuple[str, str], dict]:
    """Cost terms of every matched segment when `clips` database clips of each character
    (as query motion, from the bundle's own playback data) are replayed against each database:
    {(source, target): {"costs": [cost dicts], "widened": segments answered widened}}."""
    out = {}
    for source, sdb in engine.databases.items():
        ch = engine.character(source)
        idx = [i for i, c in enumerate(sdb.clips) if not c.mirrored][:clips]
        for ci in idx:
            c = sdb.clips[ci]
            s = int(sdb.clip_starts[ci])
            motion = Motion(ch.skeleton, sdb.fps, np.asarray(sdb.rotations[s:s + c.frames], dtype=np.float64),
                            np.asarray(sdb.translations[s:s + c.frames], dtype=np.float64))
            positions = motion.global_positions()
            emb = engine.embed_clip_frames(source, positions)
            for target in engine.databases:
                tdb, frames = target_from_engine(engine, target)
                m = EngineMatcher(engine, source, target, positions, sdb.fps, embedding=emb)
                entry = out.setdefault((source, target), {"costs": [], "widened": 0})
                _, segs = run_replay(m, tdb, frames, len(positions), sdb.fps)
                entry["costs"].extend(s.cost for s in segs)
                entry["widened"] += sum(s.widened for s in segs)
    return out


def plot_costs(engine, out: Path, *, clips: int = 2) -> Path:
    plt = _pyplot()
    costs = replay_costs(engine, clips)
    terms = ["total", "phase", "pose", "frequency"]
    if any(c.get("speed", 0.0) > 0 for v in costs.values() for c in v["costs"]):
        terms.append("speed")  # the bundle's windows carry a speed coordinate
    fig, axes = plt.subplots(1, len(terms), figsize=(3.75 * len(terms), 4.4), dpi=100)
    for ax, term in zip(axes, terms):
        allv = np.array([c.get(term, 0.0) for v in costs.values() for c in v["costs"]])
        hi = float(np.percentile(allv, 99)) if len(allv) else 1.0
        bins = np.linspace(0, max(hi, 1e-6) * 1.05, 30)
        for (src, tgt), v in costs.items():
            note = f", {v['widened']} widened" if v["widened"] else ""
            if not v["costs"]:
                ax.plot([], [], ls=":", color="0.5", label=f"{src} -> {tgt} (no segments{note})")
                continue
            vals = np.clip([c.get(term, 0.0) for c in v["costs"]], 0, bins[-1])
            ax.hist(vals, bins=bins, histtype="step", lw=1.8 if src != tgt else 1.0,
                    ls="-" if src != tgt else "--",
                    label=f"{src} -> {tgt} ({len(v['costs'])} segments{note})")
        ax.set_yscale("log")
        ax.set_title(f"{term} cost")
        ax.set_xlabel("cost per matched segment")
    axes[0].set_ylabel("segments")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=8)
    fig.suptitle(f"Cost terms of matched segments (replays of {clips} clip(s) per character, "
                 "frequency scaling on; dashed: same character)")
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    path = out / "match_costs.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_bundle(bundle: str | Path, out: str | Path, *, clips: int = 4,
                truth_dirs: list | None = None) -> list[Path]:
    engine = Engine(bundle)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return [plot_manifold(engine, out),
            plot_phase_frequency(engine, out, clips=clips, truth_dirs=truth_dirs),
            plot_codebook_usage(engine, out),
            plot_costs(engine, out, clips=max(1, min(clips, 3)))]
