"""The numbers (JSON) and figure (PNG) of docs/sequences.md from the outputs of experiments/sequences.sh.

python experiments/sequences_doc.py WORKDIR OUTDIR     (writes OUTDIR/sequences.json, OUTDIR/sequences.png)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np

METHODS = ("alternating", "joint", "pose-graph")
LABELS = {"alternating": "J-LAW (alternating + IRLS)", "joint": "J-LAW (joint LM)", "pose-graph": "pose graph"}


def load(path: Path) -> dict:
    with h5py.File(path) as f:
        out = {k: f[k][()] for k in ("timestamp", "pose", "odometry_pose", "groundtruth") if k in f}
        for k in ("pose_sigma", "online_pose", "online_step_seconds"):
            if k in f:
                out[k] = f[k][()]
        out["summary"] = json.loads(f.attrs["summary"])
    return out


def rows(work: Path) -> list[dict]:
    out = []
    for ev in sorted(work.glob("eval_*.json")):
        scene = ev.stem[len("eval_") :]
        r = {"scene": scene}
        for row in json.loads(ev.read_text())["rows"]:
            name = row["trajectory"]
            key = "odometry" if name == "odometry" else Path(name).parent.name
            r[key] = {k: row[k] for k in ("ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse_deg")}
        for m in METHODS:
            s = load(work / m / f"{scene}.h5")["summary"]
            r[m].update(
                {
                    "seconds": s["seconds"],
                    "solve_seconds": s["solve"]["seconds"],
                    "marginals_seconds": s["marginals_seconds"],
                    "pose_loops": s["pose_loops"],
                    "proposals": s["proposals"],
                    "landmarks": s["landmarks"],
                }
            )
        out.append(r)
    return out


def online_row(work: Path) -> dict | None:
    f = work / "online" / "scene_03.h5"
    if not f.is_file():
        return None
    on, joint, alt = load(f), load(work / "joint" / "scene_03.h5"), load(work / "alternating" / "scene_03.h5")
    d_joint = np.linalg.norm(on["pose"][:, :3, 3] - joint["pose"][:, :3, 3], axis=1)
    d_alt = np.linalg.norm(on["pose"][:, :3, 3] - alt["pose"][:, :3, 3], axis=1)
    s = on["summary"]
    pg = {}
    if (work / "online-pg" / "scene_03.h5").is_file():
        opg, bpg = load(work / "online-pg" / "scene_03.h5"), load(work / "pose-graph" / "scene_03.h5")
        d = np.linalg.norm(opg["pose"][:, :3, 3] - bpg["pose"][:, :3, 3], axis=1)
        pg = {
            "pose_graph_final_vs_batch_end_m": float(d[-1]),
            "pose_graph_final_vs_batch_max_m": float(d.max()),
            "pose_graph_sigma_online_vs_batch_max_rel": float(
                np.nanmax(np.abs(opg["pose_sigma"] / bpg["pose_sigma"] - 1))
            ),
            "pose_graph_step_seconds_median": opg["summary"]["solve"]["step_seconds_median"],
            "pose_graph_step_seconds_p95": opg["summary"]["solve"]["step_seconds_p95"],
        }
    rel = np.abs(on["pose_sigma"][-1] / joint["pose_sigma"][-1] - 1)
    return {
        **pg,
        "sigma_last_frame_online_vs_batch_joint_max_rel": float(rel.max()),
        "scene": "scene_03",
        "final_vs_batch_joint_end_m": float(d_joint[-1]),
        "final_vs_batch_joint_max_m": float(d_joint.max()),
        "final_vs_batch_alternating_end_m": float(d_alt[-1]),
        "final_vs_batch_alternating_max_m": float(d_alt.max()),
        "ate_final": s["metrics"]["smoothed"]["ate"],
        "ate_per_frame_online": s["metrics"]["online"]["ate"],
        "step_seconds_median": s["solve"]["step_seconds_median"],
        "step_seconds_p95": s["solve"]["step_seconds_p95"],
        "step_seconds_max": s["solve"]["step_seconds_max"],
        "finish_seconds": s["solve"]["finish_seconds"],
        "seconds": s["seconds"],
        "marginals_seconds": s["marginals_seconds"],
    }


def figure(work: Path, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    alt, pg = load(work / "alternating" / "scene_03.h5"), load(work / "pose-graph" / "scene_03.h5")
    gt = alt["groundtruth"]
    fig, ax = plt.subplots(1, 2, figsize=(12, 5))
    for P, lab, st in (
        (gt, "ground truth", "k-"),
        (alt["odometry_pose"], "integrated odometry", "C3--"),
        (pg["pose"], "pose graph (odometry + verified loops)", "C2-"),
        (alt["pose"], LABELS["alternating"], "C0-"),
    ):
        ax[0].plot(P[:, 0, 3], P[:, 1, 3], st, lw=1.2 if lab != "ground truth" else 2.0, label=lab)
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("x [m]")
    ax[0].set_ylabel("y [m]")
    ax[0].set_title("scene_03, top view (all anchored at the first ground-truth pose)")
    ax[0].legend(fontsize=8, loc="best")
    t = np.arange(len(gt))
    for P, lab, c in (
        (alt["odometry_pose"], "odometry", "C3"),
        (pg["pose"], "pose graph", "C2"),
        (alt["pose"], "J-LAW", "C0"),
    ):
        ax[1].plot(t, np.linalg.norm(P[:, :3, 3] - gt[:, :3, 3], axis=1), color=c, lw=1.2, label=f"{lab} error")
    sig = np.linalg.norm(alt["pose_sigma"][:, 3:], axis=1)
    ax[1].fill_between(t, 0, 2 * sig, color="C0", alpha=0.25, label="J-LAW 2σ (marginal, translation)")
    onf = work / "online" / "scene_03.h5"
    if onf.is_file():
        on = load(onf)
        ax[1].plot(
            t,
            np.linalg.norm(on["online_pose"][:, :3, 3] - gt[:, :3, 3], axis=1),
            color="C1",
            lw=0.8,
            label="online (iSAM2) estimate at each frame",
        )
    for j in load_loops(work / "alternating" / "scene_03.h5")[:, 1]:
        ax[1].axvline(j, color="0.85", lw=0.5, zorder=0)
    ax[1].set_xlabel("frame (grey: a verified loop closes at this frame)")
    ax[1].set_ylabel("position error, anchored [m]")
    ax[1].set_title("per-frame error and uncertainty")
    ax[1].legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def load_loops(path: Path) -> np.ndarray:
    with h5py.File(path) as f:
        return f["loops/pose_loops"][()]


def main(work: str, out: str) -> None:
    work, outdir = Path(work), Path(out)
    ck = json.loads((work / "ckpt" / "config.json").read_text())["meta"]
    result = {
        "setup": {
            "scenes": "jlaw scenes generate --frames 600 --size 64 --scenes 6 --seed 0 "
            "(default --layout shared-room: one room, a camera path per scene)",
            "train": ["scene_00", "scene_01", "scene_02"],
            "test": ["scene_03", "scene_04", "scene_05"],
            "checkpoint": {
                "metrics": {k: v for k, v in ck["metrics"].items() if k != "heldout_decoder"},
                "heldout_decoder": ck["metrics"]["heldout_decoder"],
                "sigmas": ck["sigmas"],
                "place_threshold": ck["places"]["loop"]["threshold"],
                "places_eval": ck["places_eval"],
                "train_seconds": {k: ck["train"][k] for k in ("phase1_seconds", "phase2_seconds", "places_seconds")},
            },
        },
        "rows": rows(work),
        "online": online_row(work),
    }
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "sequences.json").write_text(json.dumps(result, indent=1))
    figure(work, outdir / "sequences.png")
    print(f"wrote {outdir / 'sequences.json'} and {outdir / 'sequences.png'}")


if __name__ == "__main__":
    main(*sys.argv[1:3])
