"""Dataset statistics (the paper's "Data statistics" and its statistics
figure) over annotated stores: PNG plots and a JSON summary. The library
returns the files and the summary; the caller (a task) logs them.

What is computed (frames = annotated timeline frames with a pad reading):

- share of contact frames: the pad reads more than `noise_floor_kpa`
  (0.5 kPa, the paper's noise floor) somewhere; overall, per gesture, per hand;
- per-vertex contact ratio: over the contact frames, how often a vertex
  touches, and the maximum pressure per vertex (kPa). A vertex's pressure in a
  frame is the largest UV-map pressure among the texels of its faces (the
  texel -> face-corner tables of `UVScatter`); left hands use the same vertex
  indices as right ones (the left model mirrors the right);
- mean sequence length per gesture, seconds (timeline frames / `fps`);
- distribution of betas across participants (per participant and hand: the
  median over its annotated frames);
- a t-SNE embedding (sklearn) of the articulation (full_pose[3:], 45 values)
  of up to `tsne_max_frames` frames, coloured by gesture.

Files: `sequence_lengths.png`, `vertex_contact_ratio.png`,
`vertex_max_pressure.png`, `betas.png`, `pose_tsne.png`, `statistics.json`.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from egopressure.configbase import ConfigBase
from egopressure.io.release_schema import read_shape_annotation
from egopressure.rig.pad import NOISE_FLOOR_KPA


class StatisticsConfig(ConfigBase):
    """The dataset statistics report."""

    noise_floor_kpa: float = NOISE_FLOOR_KPA
    """Contact where pressure exceeds this (paper: 0.5 kPa)."""
    fps: float = 30.0
    """Timeline frame rate, Hz."""
    tsne_max_frames: int = 2000
    """Frames in the pose embedding (evenly subsampled)."""
    tsne_perplexity: float = 30.0
    """t-SNE perplexity (capped at (N - 1) / 3 for small sets)."""
    seed: int = 0
    """t-SNE random state."""
    dpi: int = 110


def _vertex_pressure_tables(num_vertices: int = 778):
    """(texel_vertices (S*S, 3), valid (S*S,)) of the hand's UV layout."""
    from egopressure.hand.uv import UVScatter
    from egopressure.learn.hand_render import hand_uv_layout

    sc = UVScatter(hand_uv_layout())
    return sc.texel_vertices.numpy(), sc.valid_texels.numpy().reshape(-1), sc


def vertex_pressure(uv_kpa: np.ndarray, texel_vertices: np.ndarray, valid: np.ndarray,
                    num_vertices: int = 778) -> np.ndarray:
    """(T, S, S) UV pressure kPa -> (T, V) per-vertex pressure: the maximum over
    the texels of the vertex's faces."""
    flat = uv_kpa.reshape(len(uv_kpa), -1)
    out = np.zeros((len(uv_kpa), num_vertices), np.float32)
    idx = np.flatnonzero(valid)
    tv = texel_vertices[idx]
    for t in range(len(flat)):
        p = flat[t, idx]
        hot = p > 0
        if hot.any():
            for k in range(3):
                np.maximum.at(out[t], tv[hot, k], p[hot])
    return out


def dataset_statistics(sequences, out_dir: str | os.PathLike, cfg: StatisticsConfig | None = None
                       ) -> tuple[dict[str, str], dict]:
    """Compute the statistics of `sequences` (`AnnotatedSequence`s), write the
    plots and `statistics.json` into `out_dir`; returns ({name: path}, summary)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from egopressure.hand.loader import load_hand_model
    from egopressure.io.frames import SequenceFrames

    cfg = cfg or StatisticsConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    texel_vertices, valid_texels, _ = _vertex_pressure_tables()
    V = 778
    contact_count = np.zeros(V, np.int64)
    max_kpa = np.zeros(V, np.float32)
    n_contact_frames = 0
    frames_total = 0
    per_gesture = defaultdict(lambda: {"frames": 0, "contact": 0, "lengths_s": []})
    per_hand = defaultdict(lambda: {"frames": 0, "contact": 0})
    betas_by = defaultdict(list)
    poses, labels = [], []
    participants = set()
    for seq in sequences:
        ann = read_shape_annotation(seq.shape.path)
        with SequenceFrames(seq.ingest, seq.sync, seq.tracking) as fr:
            meta = fr.meta
            kpa = fr.pressure_kpa()
        participants.add(meta.participant_id)
        ok = ann.has_annotation & np.isfinite(kpa).all(axis=(1, 2))
        contact = ok & (np.nan_to_num(kpa).reshape(len(kpa), -1).max(1) > cfg.noise_floor_kpa)
        g = per_gesture[meta.gesture]
        g["frames"] += int(ok.sum())
        g["contact"] += int(contact.sum())
        g["lengths_s"].append(len(fr) / cfg.fps)
        h = per_hand[meta.hand_side]
        h["frames"] += int(ok.sum())
        h["contact"] += int(contact.sum())
        frames_total += int(ok.sum())
        n_contact_frames += int(contact.sum())
        if contact.any():
            vp = vertex_pressure(ann.uv_pressure_kpa()[contact], texel_vertices, valid_texels, V)
            contact_count += (vp > cfg.noise_floor_kpa).sum(0)
            max_kpa = np.maximum(max_kpa, vp.max(0))
        if ok.any():
            betas_by[(meta.participant_id, meta.hand_side)].append(ann.betas[ok])
            poses.append(ann.full_pose[ok][:, 3:].astype(np.float64))
            labels += [meta.gesture] * int(ok.sum())
    if frames_total == 0:
        raise ValueError("dataset_statistics: no annotated frames with pressure")
    ratio = contact_count / max(n_contact_frames, 1)
    files: dict[str, str] = {}

    # (a) mean sequence length per gesture
    gestures = sorted(per_gesture)
    mean_len = {g: float(np.mean(per_gesture[g]["lengths_s"])) for g in gestures}
    fig, ax = plt.subplots(figsize=(max(4, 0.5 * len(gestures) + 2), 3.2))
    ax.bar(range(len(gestures)), [mean_len[g] for g in gestures], color="#4c72b0")
    ax.set_xticks(range(len(gestures)), gestures, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("mean length [s]")
    ax.set_title("Mean sequence length per gesture")
    fig.tight_layout()
    files["sequence_lengths"] = _save(fig, out / "sequence_lengths.png", cfg.dpi)

    # (b), (c) per-vertex contact ratio and maximum pressure on the rest hand, seen from the palm and the back:
    # the template's thin axis is the palm normal (MANO: the palm faces -y); the other two span the hand.
    template = np.asarray(load_hand_model("synthetic", "right").v_template)
    ext = template.max(0) - template.min(0)
    normal = int(np.argmin(ext))
    a, b = [i for i in range(3) if i != normal]
    if ext[a] < ext[b]:
        a, b = b, a  # long axis (fingers) horizontal
    for name, values, label, cmap in (("vertex_contact_ratio", ratio, "contact ratio", "viridis"),
                                      ("vertex_max_pressure", max_kpa, "max pressure [kPa]", "inferno")):
        fig, axes = plt.subplots(1, 2, figsize=(8, 3.0))
        for ax, (title, sign) in zip(axes, (("palm side", -1.0), ("back side", 1.0))):
            # nearest to the viewer last, so the visible side stays on top
            toward = template[:, normal] * sign
            idx = np.argsort(toward)
            x = template[idx, a] * (1.0 if sign < 0 else -1.0)
            sc = ax.scatter(x, template[idx, b], c=values[idx], s=7, cmap=cmap,
                            vmin=0, vmax=max(float(values.max()), 1e-6))
            ax.set_title(title, fontsize=9)
            ax.set_aspect("equal")
            ax.axis("off")
        fig.colorbar(sc, ax=axes, label=label, shrink=0.8)
        fig.suptitle(f"{label} per vertex ({n_contact_frames} contact frames)", fontsize=10)
        files[name] = _save(fig, out / f"{name}.png", cfg.dpi)

    # betas across participants
    keys = sorted(betas_by)
    betas = np.stack([np.median(np.concatenate(betas_by[k]), axis=0) for k in keys]) if keys else np.zeros((0, 10))
    fig, ax = plt.subplots(figsize=(6, 3.2))
    if len(betas):
        ax.boxplot([betas[:, i] for i in range(betas.shape[1])], showfliers=True)
        ax.set_xticks(range(1, betas.shape[1] + 1), [f"β{i}" for i in range(betas.shape[1])])
    ax.set_ylabel("value")
    ax.set_title(f"MANO betas across {len(participants)} participants ({len(keys)} hands)")
    fig.tight_layout()
    files["betas"] = _save(fig, out / "betas.png", cfg.dpi)

    # t-SNE of the articulation, coloured by gesture
    X = np.concatenate(poses) if poses else np.zeros((0, 45))
    lab = np.asarray(labels)
    if len(X) > cfg.tsne_max_frames:
        sel = np.linspace(0, len(X) - 1, cfg.tsne_max_frames).round().astype(int)
        X, lab = X[sel], lab[sel]
    emb = np.zeros((len(X), 2))
    if len(X) >= 5:
        from sklearn.manifold import TSNE

        perp = float(min(cfg.tsne_perplexity, max(2.0, (len(X) - 1) / 3)))
        # Repeated poses (a held pose, a static hand) crash sklearn's Barnes-Hut tree: a tiny
        # deterministic jitter separates them, and small sets use the exact gradient.
        jitter = np.random.default_rng(cfg.seed).normal(size=X.shape) * 1e-6 * max(float(X.std()), 1e-9)
        method = "exact" if len(X) <= 1000 else "barnes_hut"
        emb = TSNE(n_components=2, perplexity=perp, random_state=cfg.seed, init="pca",
                   method=method).fit_transform(X + jitter)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for i, gname in enumerate(gestures):
        m = lab == gname
        ax.scatter(emb[m, 0], emb[m, 1], s=5, label=gname, color=plt.cm.tab20(i % 20))
    ax.legend(fontsize=7, markerscale=2, loc="best")
    ax.set_title(f"t-SNE of hand articulation ({len(X)} frames)")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    files["pose_tsne"] = _save(fig, out / "pose_tsne.png", cfg.dpi)

    summary = {
        "scalars": {
            "contact_frame_share": n_contact_frames / frames_total,
            "frames": float(frames_total),
            "contact_frames": float(n_contact_frames),
            "sequences": float(len(list(sequences))),
            "participants": float(len(participants)),
            "mean_sequence_length_s": float(np.mean([v for g in gestures for v in per_gesture[g]["lengths_s"]])),
            "left_frame_share": per_hand["left"]["frames"] / frames_total,
            "vertices_ever_in_contact": float((contact_count > 0).sum()),
            "max_pressure_kpa": float(max_kpa.max()),
        },
        "per_gesture": {g: {"frames": per_gesture[g]["frames"],
                            "contact_share": per_gesture[g]["contact"] / max(per_gesture[g]["frames"], 1),
                            "mean_length_s": mean_len[g], "sequences": len(per_gesture[g]["lengths_s"])}
                        for g in gestures},
        "per_hand": {k: {"frames": v["frames"], "contact_share": v["contact"] / max(v["frames"], 1)}
                     for k, v in per_hand.items()},
        "betas": {"hands": [f"{p}:{s}" for p, s in keys], "median": betas.tolist(),
                  "mean": betas.mean(0).tolist() if len(betas) else [], "std": betas.std(0).tolist() if len(betas) else []},
        "vertex": {"contact_ratio": ratio.round(5).tolist(), "max_pressure_kpa": max_kpa.round(4).tolist()},
        "tsne": {"frames": int(len(X)), "gestures": gestures},
        "config": cfg.model_dump(mode="json"),
    }
    p = out / "statistics.json"
    p.write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    files["statistics"] = str(p)
    return files, summary


def _save(fig, path: Path, dpi: int) -> str:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return str(path)


__all__ = ["StatisticsConfig", "dataset_statistics", "vertex_pressure"]
