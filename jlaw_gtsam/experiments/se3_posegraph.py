"""J-LAW against the classical pose graph on recorded sequences, as a user runs them (`jlaw smooth SEQ`).

For every test sequence of ``--scenes DIR`` (the "test" split of its ``index.json``, or every sequence
directory in it) and one checkpoint (``--checkpoint``, written by `jlaw train tum` on other sequences of the
same room), the same pipeline as `jlaw smooth` is run four times: the pose graph (odometry + verified pose loops,
``--solver pose-graph``) in batch and online, and J-LAW (the default solver) in batch and online. Rows, per
sequence and on average: odometry, pose graph, pose graph online per frame, J-LAW batch, J-LAW online per
frame (the estimate available at each frame, `online_pose`), J-LAW online final; ATE (Umeyama SE(3), evo's
``-a``) and 1-frame RPE. Paired differences (J-LAW - pose graph, online per frame - odometry and - online
pose graph) get a 95 % bootstrap interval over sequences (each sequence one unit).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.experiments import markdown_table
from jlaw_gtsam.pipelines.stats import bootstrap_ci

TITLE = "SE(3) sequences: J-LAW against the classical pose graph (batch and online)"
METHODS = (
    "odometry",
    "pose graph",
    "pose graph online (per frame)",
    "J-LAW batch",
    "J-LAW online (per frame)",
    "J-LAW online (final)",
)
#: (method, against) pairs reported with a bootstrap interval
DIFFERENCES = (
    ("J-LAW batch", "pose graph"),
    ("J-LAW online (per frame)", "odometry"),
    ("J-LAW online (per frame)", "pose graph online (per frame)"),
    ("J-LAW online (final)", "J-LAW batch"),
)


def test_sequences(root: Path) -> list[Path]:
    index = root / "index.json"
    if index.is_file():
        try:
            scenes = json.loads(index.read_text())["scenes"]
            names = [s["name"] for s in scenes if s.get("split") == "test"]
        except (ValueError, KeyError, TypeError) as exc:
            raise JlawError(f"{index}: not a scene index ({exc})") from None
        dirs = [root / n for n in names]
    else:
        dirs = sorted(p for p in root.iterdir() if (p / "rgb.txt").is_file())
    dirs = [d for d in dirs if (d / "groundtruth.txt").is_file()]
    if not dirs:
        raise JlawError(f"--scenes {root}: no test sequence with a groundtruth.txt")
    return dirs


def run(quick: bool = False, seed: int = 0, say=None, *, settings=None, checkpoint=None) -> dict:
    from jlaw_gtsam.pipelines.sequence import SequenceOptions, smooth_sequence

    say = say or (lambda m: None)
    if checkpoint is None:
        raise JlawError("se3-posegraph needs --checkpoint (a `jlaw train tum` checkpoint of the same room)")
    if settings is None or settings.scene_dir is None:
        raise JlawError("se3-posegraph needs --scenes DIR (sequences of the room the checkpoint was trained on)")
    dirs = test_sequences(Path(settings.scene_dir))
    if quick:
        dirs = dirs[:1]
    runs = {
        "pose graph": SequenceOptions(solver="pose-graph", marginals=False),
        "pose graph online": SequenceOptions(solver="pose-graph", online=True, marginals=False),
        "J-LAW batch": SequenceOptions(marginals=False),
        "J-LAW online": SequenceOptions(online=True, marginals=False),
    }
    per: dict[str, dict[str, dict]] = {}
    seconds: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix="jlaw-se3-posegraph-") as tmp:
        for d in dirs:
            per[d.name], seconds[d.name] = {}, {}
            for name, opts in runs.items():
                out = Path(tmp) / f"{d.name}.{name.replace(' ', '_')}.h5"
                s = smooth_sequence(d, out, checkpoint=checkpoint, options=opts)
                m = s["metrics"]
                seconds[d.name][name] = float(s["seconds"])
                if name == "pose graph":
                    per[d.name]["odometry"] = m["odometry"]
                    per[d.name]["pose graph"] = m["smoothed"]
                elif name == "pose graph online":
                    per[d.name]["pose graph online (per frame)"] = m["online"]
                elif name == "J-LAW batch":
                    per[d.name]["J-LAW batch"] = m["smoothed"]
                else:
                    per[d.name]["J-LAW online (per frame)"] = m["online"]
                    per[d.name]["J-LAW online (final)"] = m["smoothed"]
            say(
                f"{d.name}: ATE "
                + ", ".join(f"{k} {v['ate']:.4f}" for k, v in per[d.name].items())
                + f" ({sum(seconds[d.name].values()):.0f} s)"
            )
    rows = []
    for scene, methods in per.items():
        for m in METHODS:
            v = methods[m]
            rows.append(
                {
                    "setting": scene,
                    "method": m,
                    "ate": v["ate"],
                    "rpe_trans": v.get("rpe_trans"),
                    "rpe_rot_deg": v.get("rpe_rot_deg"),
                }
            )
    for m in METHODS:
        rows.append(
            {
                "setting": "mean",
                "method": m,
                "ate": float(np.mean([per[s][m]["ate"] for s in per])),
                "rpe_trans": float(np.mean([per[s][m]["rpe_trans"] for s in per])),
                "rpe_rot_deg": float(np.mean([per[s][m]["rpe_rot_deg"] for s in per])),
            }
        )
    diffs = {}
    for a, b in DIFFERENCES:
        d = np.array([per[s][a]["ate"] - per[s][b]["ate"] for s in per])
        mean, lo, hi = bootstrap_ci(d, seed=seed)
        rel = float(np.mean([(per[s][a]["ate"] - per[s][b]["ate"]) / per[s][b]["ate"] for s in per]))
        diffs[f"{a} - {b}"] = {
            "mean": mean,
            "ci95": [lo, hi],
            "relative_mean": rel,
            "better_on": int(np.sum(d < 0)),
            "sequences": int(len(d)),
        }
    return {
        "rows": rows,
        "config": {
            "checkpoint": str(checkpoint),
            "scenes": str(settings.scene_dir),
            "sequences": [d.name for d in dirs],
            "paired_differences_ate": diffs,
            "seconds": seconds,
        },
    }


def markdown(result: dict) -> str:
    rows = [r for r in result["rows"] if r["setting"] == "mean"] + [r for r in result["rows"] if r["setting"] != "mean"]
    out = [f"## {TITLE}", "", markdown_table(rows, ["setting", "method", "ate", "rpe_trans", "rpe_rot_deg"]), ""]
    out += ["ATE paired differences over sequences (bootstrap 95 %):", ""]
    for k, v in result["config"]["paired_differences_ate"].items():
        out.append(
            f"- {k}: {v['mean']:+.4f} m [{v['ci95'][0]:+.4f}, {v['ci95'][1]:+.4f}], relative "
            f"{100 * v['relative_mean']:+.1f} %, lower on {v['better_on']} of {v['sequences']}"
        )
    return "\n".join(out)
