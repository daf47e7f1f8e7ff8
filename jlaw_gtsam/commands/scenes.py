"""`jlaw scenes generate|info|export-tum`: the rendered stand-in SE(3) scenes in the TUM layout."""

from __future__ import annotations

import sys
import time

from jlaw_gtsam.core.errors import JlawError


def register(sub) -> None:
    p = sub.add_parser(
        "scenes",
        help="render stand-in dynamic-room scenes in the TUM RGB-D layout",
        description="Stand-in scenes for WildGS-style data: a textured room (photographs from scikit-image) with "
        "moving boxes, seen by a hand-held camera flying several laps, rendered headless on the CPU "
        "(moderngl on EGL). Each scene is a TUM-layout directory (rgb/, depth/, rgb.txt, depth.txt, "
        "groundtruth.txt) plus odometry.txt (drifting simulated odometry) and scene.json.",
    )
    ssub = p.add_subparsers(dest="scenes_command", metavar="ACTION")
    ssub.required = True
    g = ssub.add_parser(
        "generate",
        help="render a set of scenes into a directory",
        description="Renders scenes scene_00, scene_01, ... under DIR (the first half split "
        "'train', the rest 'test') and DIR/index.json; by default all of one room (--layout shared-room). "
        "Deterministic: the same seed gives "
        "identical pixels; scenes already there with the same parameters are kept.",
    )
    g.add_argument(
        "-o", "--output", required=True, metavar="DIR", help="output directory (created if its parent exists)"
    )
    g.add_argument("--frames", type=int, default=600, help="frames per scene, at 30 fps (default 600)")
    g.add_argument("--size", type=int, default=128, help="image width = height in pixels (default 128)")
    g.add_argument("--scenes", type=int, default=8, help="number of scenes (default 8: 4 train, 4 test)")
    g.add_argument("--seed", type=int, default=0, help="base seed; scene i is drawn from (seed, i) (default 0)")
    g.add_argument(
        "--supersample",
        type=int,
        default=2,
        help="render at this many times the resolution and filter down (anti-aliasing; default 2)",
    )
    g.add_argument(
        "--layout",
        choices=("shared-room", "per-room"),
        default="shared-room",
        help="shared-room (default): one room, N sequences with their own camera paths, moving distractors "
        "and lighting (as Wild-SLAM scene1); per-room: a different room for every sequence",
    )
    g.add_argument("--no-depth", action="store_true", help="skip depth images (no depth/ and depth.txt)")
    g.add_argument("--overwrite", action="store_true", help="replace scenes generated with other parameters")
    g.add_argument("--quiet", action="store_true", help="no progress bar or messages")
    g.set_defaults(handler=run_generate)
    i = ssub.add_parser(
        "info",
        help="check and summarise a generated scene set",
        description="Loads every scene listed in DIR/index.json (validating the files) and prints "
        "frames, split, distractors, odometry drift and revisit counts.",
    )
    i.add_argument("directory", metavar="DIR")
    i.set_defaults(handler=run_info)
    e = ssub.add_parser(
        "export-tum",
        help="render one scene as a TUM RGB-D download (no odometry, no intrinsics file)",
        description="Writes DIR/rgbd_dataset_freiburgN_NAME laid out exactly as a TUM RGB-D download: rgb/, "
        "depth/, rgb.txt, depth.txt, groundtruth.txt, accelerometer.txt with TUM's three header lines; 640 x 480 "
        "with the published calibration of --camera; 16-bit depth at 5000 units per metre with Kinect-like "
        "noise, quantisation and holes; rgb and depth on their own 30 Hz clocks (depth 10-30 ms off), ground "
        "truth at 100 Hz on its own stamps; a few frames dropped. No odometry.txt and no scene.json: "
        "'jlaw smooth' computes the odometry from the depth stream (see docs/sequences.md).",
    )
    e.add_argument("-o", "--output", required=True, metavar="DIR", help="existing parent directory")
    e.add_argument("--name", help="sequence name (default jlaw<seed>_<scene>)")
    e.add_argument("--frames", type=int, default=600, help="frames at 30 fps (default 600)")
    e.add_argument("--seed", type=int, default=0, help="seed of the room (default 0)")
    e.add_argument("--scene", type=int, default=1, help="which camera path / distractors of the room (default 1)")
    e.add_argument("--camera", default="fr1", help="fr1 (default), fr2 or fr3: calibration and directory name")
    e.add_argument("--width", type=int, default=640, help="image width (default 640; the height follows 4:3)")
    e.add_argument(
        "--layout",
        choices=("shared-room", "per-room"),
        default="shared-room",
        help="as 'generate' (default shared-room)",
    )
    e.add_argument("--clean", action="store_true", help="exact depth: no noise, quantisation, holes or drops")
    e.add_argument("--quiet", action="store_true", help="no progress messages")
    e.set_defaults(handler=run_export_tum)


def run_generate(args) -> int:
    for name in ("frames", "size", "scenes", "supersample"):
        if getattr(args, name) < 1:
            raise JlawError(f"--{name} must be positive, got {getattr(args, name)}")
    from jlaw_gtsam.data.scenes import generate_scenes

    say = None if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    paths = generate_scenes(
        args.output,
        frames=args.frames,
        size=args.size,
        scenes=args.scenes,
        seed=args.seed,
        depth=not args.no_depth,
        supersample=args.supersample,
        overwrite=args.overwrite,
        progress=not args.quiet,
        say=say,
        layout=args.layout,
    )
    if say:
        say(f"{len(paths)} scenes in {args.output} ({time.perf_counter() - t0:.1f} s)")
    return 0


def run_export_tum(args) -> int:
    from jlaw_gtsam.data.tum_download import ExportOptions, export_tum

    if args.width < 16 or args.width % 4:
        raise JlawError(f"--width must be a multiple of 4 and at least 16, got {args.width}")
    opts = ExportOptions(
        frames=args.frames,
        width=args.width,
        height=args.width * 3 // 4,
        camera=args.camera,
        noise=not args.clean,
        quantize=not args.clean,
        drops=not args.clean,
    )
    say = None if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    t0 = time.perf_counter()

    def progress(k):
        if say and (k % 100 == 0 or k == args.frames):
            say(f"  {k}/{args.frames} frames ({time.perf_counter() - t0:.0f} s)")

    out = export_tum(
        args.output,
        name=args.name,
        seed=args.seed,
        index=args.scene,
        options=opts,
        layout=args.layout,
        progress=progress,
    )
    if say:
        say(f"wrote {out} ({args.frames} frames, {time.perf_counter() - t0:.1f} s)")
    print(out)
    return 0


def run_info(args) -> int:
    import numpy as np

    from jlaw_gtsam.core.lie import dead_reckon
    from jlaw_gtsam.data.revisits import find_pose_revisits
    from jlaw_gtsam.data.scenes import load_scenes

    print(
        f"{'scene':<10} {'split':<6} {'frames':>6} {'dropped':>7} {'distr.':>6} {'odo end err m':>13} {'revisits':>8}"
    )
    for s in load_scenes(args.directory):
        dead = dead_reckon(s.poses[0], s.odometry)
        err = float(np.linalg.norm(dead[-1, :3, 3] - s.poses[-1, :3, 3]))
        print(
            f"{s.sequence.root.name:<10} {s.split:<6} {len(s):>6} {s.sequence.dropped:>7} "
            f"{s.meta['distractors']:>6} {err:>13.3f} {len(find_pose_revisits(s.poses)):>8}"
        )
    return 0
