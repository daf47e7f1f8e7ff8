"""Classical pose-graph SLAM on GTSAM's bundled benchmarks: batch LM against iSAM2.

The same code path as ``jlaw posegraph``: final error, wall time, iterations
and, for iSAM2, per-step latency (median, p95, max).
"""

from __future__ import annotations

import gtsam

from jlaw_gtsam.experiments import markdown_table
from jlaw_gtsam.slam.g2o import load_pose_graph
from jlaw_gtsam.slam.posegraph import solve_batch, solve_isam2

TITLE = "Pose-graph benchmarks: batch LM vs iSAM2 (GTSAM's bundled data)"
FULL = ("sphere2500.txt", "w10000.graph", "T1_city10000_04.txt")
QUICK = ("pose3example.txt", "w100.graph")


def run(quick: bool = False, seed: int = 0, say=None, *, settings=None, datasets=None) -> dict:
    rows = []
    for name in datasets or (QUICK if quick else FULL):
        pg = load_pose_graph(gtsam.findExampleDataFile(name))
        for method in ("lm", "isam2"):
            _, res = solve_batch(pg) if method == "lm" else solve_isam2(pg)
            row = {
                "setting": name,
                "method": method,
                "poses": pg.num_poses,
                "factors": pg.num_factors,
                "initial_error": res.initial_error,
                "final_error": res.final_error,
                "iterations": res.iterations,
                "seconds": res.seconds,
            }
            if method == "isam2":
                lat = res.latency_summary()
                row.update(
                    {
                        "step_ms_median": 1e3 * lat["median"],
                        "step_ms_p95": 1e3 * lat["p95"],
                        "step_ms_max": 1e3 * lat["max"],
                    }
                )
            rows.append(row)
            if say:
                say(f"{name} {method}: final error {res.final_error:.6g} in {res.seconds:.2f} s")
    return {"rows": rows, "config": {"quick": quick, "datasets": list(datasets or (QUICK if quick else FULL))}}


def markdown(result: dict) -> str:
    cols = [
        "setting",
        "method",
        "poses",
        "factors",
        "final_error",
        "iterations",
        "seconds",
        "step_ms_median",
        "step_ms_p95",
        "step_ms_max",
    ]
    return f"## {TITLE}\n\n" + markdown_table(result["rows"], cols, floatfmt=".6g") + "\n"
