"""Pose-graph files: g2o / TORO (2D and 3D) and GTSAM's City10000, read into GTSAM and written back.

File IO only; solving is `jlaw_gtsam.slam.posegraph`, printing and arguments `jlaw_gtsam.commands.posegraph`.

Every file is read twice: once by a light parser of our own that validates each record
(field counts, numbers, finiteness, positive-definite information matrices, known vertex ids,
connectivity), and only then by GTSAM's own reader, which is not defensive about bad input.
Any problem is raised as `JlawError` with the file name and, where known, the line number.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.io import create_temp_beside

# Prior on the first pose, as GTSAM's own examples do (Pose3SLAMExample_g2o.py /
# Pose2SLAMExample_g2o.py): variances, in GTSAM tangent order (rotation first for Pose3,
# x, y, theta for Pose2).
PRIOR_VARIANCES_3D = (1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4)
PRIOR_VARIANCES_2D = (1e-6, 1e-6, 1e-8)

# tag -> (dimension, kind, number of whitespace-separated fields including the tag)
_RECORDS: dict[str, tuple[int, str, int]] = {
    "VERTEX_SE2": (2, "vertex", 5),  # id x y theta
    "VERTEX2": (2, "vertex", 5),  # TORO: id x y theta
    "EDGE_SE2": (2, "edge", 12),  # i j dx dy dtheta + 6 information entries
    "EDGE2": (2, "edge", 12),  # TORO: i j dx dy dtheta + 6 information entries
    "VERTEX_SE3:QUAT": (3, "vertex", 9),  # id x y z qx qy qz qw
    "VERTEX3": (3, "vertex", 8),  # TORO: id x y z roll pitch yaw
    "EDGE_SE3:QUAT": (3, "edge", 31),  # i j x y z qx qy qz qw + 21 information entries
    "EDGE3": (3, "edge", 30),  # TORO: i j x y z roll pitch yaw + 21 information entries
}
# Records that carry no pose-graph content; GTSAM's readers skip them too.
_IGNORED = {"FIX", "EQUIV"}

_FLOAT_RE = re.compile(r"^[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?$")
_INT_RE = re.compile(r"^\d+$")
_NONFINITE = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"}
_MAX_KEY = 2**63 - 1
_MAX_LINE = 4096
_WS_RE = re.compile(r"[ \t\r\f\v]+")


@dataclass
class PoseGraph:
    """A pose graph ready for GTSAM: the file's edges plus a prior on the first pose."""

    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    is3d: bool
    path: str
    first_key: int = 0
    initial_source: str = "vertices"  # "vertices" (from the file) or "chained" (composed along edges)
    num_edges: int = 0

    @property
    def num_poses(self) -> int:
        return int(self.initial.size())

    @property
    def num_factors(self) -> int:
        return int(self.graph.size())


def default_dataset() -> str:
    """The sphere2500 benchmark (TORO EDGE3 lines, 2500 poses) shipped inside the gtsam wheel."""
    return gtsam.findExampleDataFile("sphere2500.txt")


# --------------------------------------------------------------------------- parsing


@dataclass
class _Edge:
    i: int
    j: int
    line: int


def _number(tok: str, path: str, lineno: int, what: str) -> float:
    if tok.lower() in _NONFINITE:
        raise JlawError(f"{path}: line {lineno}: non-finite number {tok!r} in {what}")
    if not _FLOAT_RE.match(tok):
        raise JlawError(f"{path}: line {lineno}: {what} is not a number: {tok!r}")
    x = float(tok)
    if not math.isfinite(x):
        raise JlawError(f"{path}: line {lineno}: non-finite number {tok!r} in {what}")
    return x


def _vertex_id(tok: str, path: str, lineno: int) -> int:
    if not _INT_RE.match(tok) or int(tok) > _MAX_KEY:
        raise JlawError(f"{path}: line {lineno}: vertex id must be a non-negative integer, got {tok!r}")
    return int(tok)


def _upper_to_matrix(vals: Sequence[float], n: int) -> np.ndarray:
    m = np.zeros((n, n))
    k = 0
    for r in range(n):
        for c in range(r, n):
            m[r, c] = m[c, r] = vals[k]
            k += 1
    return m


def _toro2d_matrix(v: Sequence[float]) -> np.ndarray:
    # TORO order: I_xx I_xy I_yy I_tt I_xt I_yt
    return np.array([[v[0], v[1], v[4]], [v[1], v[2], v[5]], [v[4], v[5], v[3]]])


def _is_pd(m: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(m)
    except np.linalg.LinAlgError:
        return False
    return True


def _read_text(path: str) -> str:
    if not os.path.exists(path):
        raise JlawError(f"{path}: no such file")
    if os.path.isdir(path):
        raise JlawError(f"{path}: is a directory, not a pose-graph file")
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise JlawError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if b"\x00" in data:
        raise JlawError(f"{path}: binary data (NUL byte), not a g2o/TORO text file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise JlawError(f"{path}: line {line}: not a text file (undecodable byte)") from None


def _parse(path: str, text: str | None = None):
    """Validate the whole file (``text``: its contents, already read); return (is3d, vertex ids with their
    lines, edges, 2D noise format)."""
    text = _read_text(path) if text is None else text
    dim_seen: tuple[int, str, int] | None = None  # (dim, tag, line) of the first pose record
    vertices: dict[int, int] = {}
    edges: list[_Edge] = []
    edge2_lines: list[tuple[int, list[float]]] = []  # TORO-tag 2D edges: noise order decided later
    se2_edge_seen = False

    # Lines end at "\n" only and fields are split on ASCII white space only, as GTSAM's C++
    # reader sees them (str.splitlines / str.split would also break on other characters).
    for lineno, raw in enumerate(text.split("\n"), start=1):
        if len(raw) > _MAX_LINE:
            raise JlawError(f"{path}: line {lineno}: longer than {_MAX_LINE} characters, not a pose-graph record")
        toks = _WS_RE.split(raw.strip(" \t\r\f\v"))
        if toks == [""]:
            toks = []
        if not toks or toks[0].startswith("#"):
            continue
        tag = toks[0]
        if tag in _IGNORED:
            continue
        if tag not in _RECORDS:
            shown = tag if len(tag) <= 40 else tag[:40] + "..."
            raise JlawError(
                f"{path}: line {lineno}: unknown or unsupported record {shown!r} "
                "(pose graphs use VERTEX_SE2/EDGE_SE2, VERTEX2/EDGE2, VERTEX_SE3:QUAT/EDGE_SE3:QUAT, VERTEX3/EDGE3)"
            )
        dim, kind, nfields = _RECORDS[tag]
        if dim_seen is None:
            dim_seen = (dim, tag, lineno)
        elif dim_seen[0] != dim:
            raise JlawError(
                f"{path}: line {lineno}: {tag} is a {dim}D record but line {dim_seen[2]} "
                f"({dim_seen[1]}) is {dim_seen[0]}D; a file must be all 2D or all 3D"
            )
        if len(toks) != nfields:
            raise JlawError(
                f"{path}: line {lineno}: {tag} needs {nfields - 1} fields after the tag, got {len(toks) - 1}"
            )

        if kind == "vertex":
            vid = _vertex_id(toks[1], path, lineno)
            nums = [_number(t, path, lineno, tag) for t in toks[2:]]
            if vid in vertices:
                raise JlawError(f"{path}: line {lineno}: vertex {vid} already defined on line {vertices[vid]}")
            if tag == "VERTEX_SE3:QUAT" and np.linalg.norm(nums[3:7]) < 1e-9:
                raise JlawError(f"{path}: line {lineno}: vertex {vid} has a zero quaternion")
            vertices[vid] = lineno
            continue

        i = _vertex_id(toks[1], path, lineno)
        j = _vertex_id(toks[2], path, lineno)
        if i == j:
            raise JlawError(f"{path}: line {lineno}: edge connects vertex {i} to itself")
        nums = [_number(t, path, lineno, tag) for t in toks[3:]]
        if dim == 3:
            nmeas = 7 if tag == "EDGE_SE3:QUAT" else 6
            if tag == "EDGE_SE3:QUAT" and np.linalg.norm(nums[3:7]) < 1e-9:
                raise JlawError(f"{path}: line {lineno}: edge {i}-{j} has a zero quaternion")
            info = _upper_to_matrix(nums[nmeas:], 6)
            if not _is_pd(info):
                raise JlawError(f"{path}: line {lineno}: edge {i}-{j}: information matrix is not positive definite")
        else:
            vals = nums[3:]
            if tag == "EDGE_SE2":
                se2_edge_seen = True
                if not _is_pd(_upper_to_matrix(vals, 3)):
                    raise JlawError(
                        f"{path}: line {lineno}: edge {i}-{j}: information matrix "
                        "(g2o order I11 I12 I13 I22 I23 I33) is not positive definite"
                    )
            else:
                edge2_lines.append((lineno, vals))
        edges.append(_Edge(i, j, lineno))

    if dim_seen is None:
        raise JlawError(f"{path}: no vertices and no edges (not a g2o/TORO pose graph, or empty)")
    is3d = dim_seen[0] == 3

    # 2D noise order: EDGE_SE2 is always g2o order (I11 I12 I13 I22 I23 I33); the TORO tag EDGE2
    # is found in both TORO order (I11 I12 I22 I33 I13 I23, e.g. w100.graph) and g2o order
    # (e.g. w20000.txt). GTSAM reads one order per file, so decide once for the whole file.
    noise2d = "g2o"
    if edge2_lines:

        def valid(order: str, v: Sequence[float]) -> bool:
            if order == "toro":  # GTSAM's own sanity check plus positive definiteness
                return v[0] != 0 and v[2] != 0 and v[3] != 0 and _is_pd(_toro2d_matrix(v))
            return v[0] != 0 and v[3] != 0 and v[5] != 0 and _is_pd(_upper_to_matrix(v, 3))

        if not se2_edge_seen and all(valid("toro", v) for _, v in edge2_lines):
            noise2d = "toro"
        else:
            for lineno, v in edge2_lines:
                if not valid("g2o", v):
                    raise JlawError(
                        f"{path}: line {lineno}: information matrix is not positive definite in g2o order "
                        "(I11 I12 I13 I22 I23 I33)"
                        + ("" if se2_edge_seen else " nor in TORO order (I11 I12 I22 I33 I13 I23)")
                    )
    if not edges:
        raise JlawError(f"{path}: {len(vertices)} vertices but no edges; nothing to optimise")
    if vertices:
        for e in edges:
            for v in (e.i, e.j):
                if v not in vertices:
                    raise JlawError(f"{path}: line {e.line}: edge {e.i}-{e.j} refers to unknown vertex {v}")
    return is3d, vertices, edges, noise2d


def _check_connected(path: str, keys: Sequence[int], edges: Sequence[_Edge]) -> None:
    adj: dict[int, list[int]] = {k: [] for k in keys}
    for e in edges:
        adj[e.i].append(e.j)
        adj[e.j].append(e.i)
    start = min(keys)
    seen = {start}
    stack = [start]
    while stack:
        for n in adj[stack.pop()]:
            if n not in seen:
                seen.add(n)
                stack.append(n)
    if len(seen) != len(keys):
        missing = sorted(set(keys) - seen)
        raise JlawError(
            f"{path}: pose graph is not connected: {len(missing)} of {len(keys)} poses "
            f"(e.g. {missing[0]}) have no path of edges to pose {start}, so they cannot be anchored"
        )


# --------------------------------------------------------------------------- graph helpers


def relative_pose(factor) -> gtsam.Pose2 | gtsam.Pose3 | None:
    """The measured relative pose of a BetweenFactorPose2/3, else None."""
    measured = getattr(factor, "measured", None)
    if measured is None:
        return None
    try:
        m = measured()
    except TypeError:
        return None
    return m if isinstance(m, (gtsam.Pose2, gtsam.Pose3)) else None


def value_at(values: gtsam.Values, key: int, is3d: bool) -> gtsam.Pose2 | gtsam.Pose3:
    return values.atPose3(key) if is3d else values.atPose2(key)


def _chain_initial(keys: Sequence[int], factors: Sequence, start_value) -> gtsam.Values:
    """Initial estimate for a file without vertices: compose relative measurements outwards from
    the lowest key, preferring for each pose the edge to the most recent already-placed pose
    (the odometry edge in a sequential file)."""
    adj: dict[int, list[tuple[int, object, bool]]] = {k: [] for k in keys}
    for f in factors:
        m = relative_pose(f)
        if m is None:
            continue
        a, b = f.keys()[0], f.keys()[1]
        adj[b].append((a, m, True))  # x_b = x_a * m
        adj[a].append((b, m, False))  # x_a = x_b * m^-1
    placed: dict[int, object] = {keys[0]: start_value}
    pending = list(keys[1:])
    while pending:
        left = []
        for k in pending:
            cands = [(n, m, fwd) for n, m, fwd in adj[k] if n in placed]
            if not cands:
                left.append(k)
                continue
            n, m, fwd = max(cands, key=lambda c: c[0])
            placed[k] = placed[n].compose(m if fwd else m.inverse())
        if len(left) == len(pending):  # cannot happen after _check_connected
            raise JlawError(f"cannot place pose {left[0]}: no edge to an already placed pose")
        pending = left
    values = gtsam.Values()
    for k in keys:
        values.insert(k, placed[k])
    return values


def _prior_factor(key: int, value, is3d: bool, variances: Sequence[float] | None):
    var = np.asarray(
        variances if variances is not None else (PRIOR_VARIANCES_3D if is3d else PRIOR_VARIANCES_2D), float
    )
    if var.shape != ((6,) if is3d else (3,)) or not np.all(np.isfinite(var)) or np.any(var <= 0):
        raise JlawError(f"prior variances must be {6 if is3d else 3} positive finite numbers, got {var.tolist()}")
    model = gtsam.noiseModel.Diagonal.Variances(var)
    return gtsam.PriorFactorPose3(key, value, model) if is3d else gtsam.PriorFactorPose2(key, value, model)


def gtsam_message(exc: Exception) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return " ".join(lines[:2]) if lines else type(exc).__name__


# --------------------------------------------------------------------------- public API


# City10000 (GTSAM's T1_city10000_04.txt): "EDGE2 i 1 j 0 m  x y th [x y th ...]" with m measurement
# hypotheses per edge and no noise in the file; GTSAM's own City10000 examples use these sigmas, and
# their iSAM2 baseline "without ambiguities" takes the first hypothesis of every edge.
CITY10000_ODOMETRY_SIGMAS = (1.0 / 30.0, 1.0 / 30.0, 1.0 / 100.0)
CITY10000_PRIOR_SIGMAS = (1e-4, 1e-4, 1e-4)


def _looks_like_city10000(text: str) -> bool:
    for line in text[:4096].splitlines():
        toks = line.split()
        if not toks or toks[0].startswith("#"):
            continue
        if toks[0] != "EDGE2" or len(toks) < 9 or not toks[5].isdigit():
            return False
        return len(toks) == 6 + 3 * int(toks[5])
    return False


def load_city10000(path: str, max_edges: int | None = None, text: str | None = None) -> PoseGraph:
    """GTSAM's City10000 multi-hypothesis file as a classical 2D pose graph (first hypothesis per edge);
    ``text``: the file's contents when they are already read."""
    path = os.fspath(path)
    text = _read_text(path) if text is None else text
    edges: list[tuple[int, int, gtsam.Pose2]] = []
    for lineno, raw in enumerate(text.split("\n"), start=1):
        toks = raw.split()
        if not toks or toks[0].startswith("#"):
            continue
        if toks[0] != "EDGE2" or len(toks) < 9:
            raise JlawError(f"{path}: line {lineno}: expected 'EDGE2 i 1 j 0 m x y theta ...'")
        i, j = _vertex_id(toks[1], path, lineno), _vertex_id(toks[3], path, lineno)
        modes = _vertex_id(toks[5], path, lineno)
        if modes < 1 or len(toks) != 6 + 3 * modes:
            raise JlawError(f"{path}: line {lineno}: {modes} hypotheses need {6 + 3 * modes} fields, got {len(toks)}")
        if i == j:
            raise JlawError(f"{path}: line {lineno}: edge from pose {i} to itself")
        x, y, th = (_number(t, path, lineno, "measurement") for t in toks[6:9])
        edges.append((i, j, gtsam.Pose2(x, y, th)))
        if max_edges is not None and len(edges) >= max_edges:
            break
    if not edges:
        raise JlawError(f"{path}: no edges")
    keys = sorted({k for i, j, _ in edges for k in (i, j)})
    model = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(CITY10000_ODOMETRY_SIGMAS))
    graph = gtsam.NonlinearFactorGraph()
    for i, j, m in edges:
        graph.add(gtsam.BetweenFactorPose2(i, j, m, model))
    factors = [graph.at(k) for k in range(graph.size())]
    _check_connected(path, keys, [_Edge(i, j, 0) for i, j, _ in edges])
    initial = _chain_initial(keys, factors, gtsam.Pose2())
    graph.add(
        gtsam.PriorFactorPose2(
            keys[0], gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas(np.asarray(CITY10000_PRIOR_SIGMAS))
        )
    )
    return PoseGraph(
        graph=graph,
        initial=initial,
        is3d=False,
        path=path,
        first_key=keys[0],
        initial_source="chained",
        num_edges=len(edges),
    )


@contextmanager
def _regular_file(path: str, text: str) -> Iterator[str]:
    """``path`` itself when it is a regular file, else (a pipe, a device) a temporary copy of ``text``."""
    if os.path.isfile(path):
        yield path
        return
    fd, tmp = tempfile.mkstemp(suffix=".g2o")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        yield tmp
    finally:
        os.unlink(tmp)


def load_pose_graph(path: str, prior_variances: Sequence[float] | None = None) -> PoseGraph:
    """Read a g2o or TORO pose graph (2D or 3D, detected from its records) and add a prior on the
    first (lowest-key) pose at its initial value.

    Files with vertices use them as the initial estimate; edge-only files (such as sphere2500.txt)
    get one by composing the edges outwards from the lowest key, which is placed at the origin.
    `prior_variances` defaults to GTSAM's g2o examples: (1e-6,)*3 + (1e-4,)*3 for Pose3
    (rotation first), (1e-6, 1e-6, 1e-8) for Pose2.
    """
    path = os.fspath(path)
    text = _read_text(path)  # read once: a pipe (``/dev/stdin``) cannot be read again
    if _looks_like_city10000(text):
        return load_city10000(path, text=text)
    is3d, vertices, edges, noise2d = _parse(path, text)
    keys = sorted(vertices) if vertices else sorted({k for e in edges for k in (e.i, e.j)})
    _check_connected(path, keys, edges)

    with _regular_file(path, text) as readable:  # GTSAM reads the file itself, by name
        try:
            if is3d or noise2d == "g2o":
                graph, values = gtsam.readG2o(readable, is3d)
            else:
                graph, values = gtsam.load2D(readable, None, 0, False, True, gtsam.NoiseFormat.NoiseFormatTORO)
        except (RuntimeError, ValueError) as exc:
            raise JlawError(f"{path}: GTSAM could not read it: {gtsam_message(exc)}") from None
    if graph.size() != len(edges):
        raise JlawError(f"{path}: GTSAM read {graph.size()} edges but the file has {len(edges)}")
    if vertices and values.size() != len(vertices):
        raise JlawError(f"{path}: GTSAM read {values.size()} vertices but the file has {len(vertices)}")

    factors = [graph.at(i) for i in range(graph.size())]
    if vertices:
        initial, source = values, "vertices"
    else:
        initial = _chain_initial(keys, factors, gtsam.Pose3() if is3d else gtsam.Pose2())
        source = "chained"
    first = keys[0]
    graph.add(_prior_factor(first, value_at(initial, first, is3d), is3d, prior_variances))
    return PoseGraph(
        graph=graph, initial=initial, is3d=is3d, path=path, first_key=first, initial_source=source, num_edges=len(edges)
    )


def write_pose_graph(pg: PoseGraph, values: gtsam.Values, out_path: str) -> str:
    """Write `values` as vertices and the file's edges (not the added prior) as a g2o file,
    atomically (temporary file in the same directory, then os.replace). Returns the path.
    ``out_path`` must not be the file the graph was read from (also through links).

    GTSAM's `writeG2o` prints only 6 significant digits, which would move optimised poses by up
    to ~1e-4 m on a map tens of metres wide; this writer emits the same records (VERTEX_SE2 /
    EDGE_SE2 or VERTEX_SE3:QUAT / EDGE_SE3:QUAT, information in g2o order) at full double
    precision, and GTSAM's `readG2o` reads them back exactly.
    """
    out_path = os.fspath(out_path)
    directory = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(directory):
        raise JlawError(f"{out_path}: directory {directory} does not exist")
    if os.path.isdir(out_path):
        raise JlawError(f"{out_path}: is a directory")
    check_not_input(pg.path, out_path)
    lines = _g2o_lines(pg, values)
    fd, tmp = create_temp_beside(out_path)  # mode 0o666 & ~umask, as the user expects of a new file
    try:
        with os.fdopen(fd, "w", encoding="ascii") as fh:
            fh.write("\n".join(lines))
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out_path)
    except OSError as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise JlawError(f"{out_path}: cannot write: {exc.strerror or exc}") from None
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return out_path


def check_not_input(in_path: str, out_path: str) -> None:
    """Refuse an output that is the input file (the same file by ``os.path.samefile``: links, ``..``)."""
    try:
        same = os.path.exists(out_path) and os.path.samefile(in_path, out_path)
    except OSError:
        same = False
    if same:
        raise JlawError(f"{out_path}: is the input file {in_path}; write the optimised graph to another file")


def _fmt(x: float) -> str:
    return repr(float(x))


_G2O_FROM_GTSAM_3D = [3, 4, 5, 0, 1, 2]  # g2o tangent (x y z, rotation) from GTSAM's (rotation, x y z)


def _g2o_lines(pg: PoseGraph, values: gtsam.Values) -> list[str]:
    is3d = pg.is3d
    keys = sorted(int(k) for k in values.keys())
    lines: list[str] = []
    for k in keys:
        if is3d:
            p = values.atPose3(k)
            t = p.translation()
            q = p.rotation().toQuaternion()
            nums = [t[0], t[1], t[2], q.x(), q.y(), q.z(), q.w()]
            lines.append(f"VERTEX_SE3:QUAT {k} " + " ".join(map(_fmt, nums)))
        else:
            p = values.atPose2(k)
            lines.append(f"VERTEX_SE2 {k} {_fmt(p.x())} {_fmt(p.y())} {_fmt(p.theta())}")
    for i in range(pg.graph.size()):
        f = pg.graph.at(i)
        m = relative_pose(f)
        if m is None:  # the added prior, or anything that is not an edge
            continue
        a, b = (int(x) for x in f.keys())
        model = f.noiseModel()
        info = _information(model)
        if info is None:
            raise JlawError(f"{pg.path}: edge {a}-{b} has a noise model g2o cannot store ({type(model).__name__})")
        if is3d:
            t = m.translation()
            q = m.rotation().toQuaternion()
            meas = [t[0], t[1], t[2], q.x(), q.y(), q.z(), q.w()]
            P = _G2O_FROM_GTSAM_3D
            info = info[np.ix_(P, P)]
            tag, n = "EDGE_SE3:QUAT", 6
        else:
            meas = [m.x(), m.y(), m.theta()]
            tag, n = "EDGE_SE2", 3
        upper = [info[r, c] for r in range(n) for c in range(r, n)]
        lines.append(f"{tag} {a} {b} " + " ".join(map(_fmt, meas + upper)))
    return lines


def _information(model) -> np.ndarray | None:
    try:
        R = np.asarray(model.R(), float)
    except (AttributeError, RuntimeError, TypeError):
        return None
    return R.T @ R


__all__ = [
    "PoseGraph",
    "default_dataset",
    "load_pose_graph",
    "load_city10000",
    "write_pose_graph",
    "check_not_input",
    "gtsam_message",
    "relative_pose",
    "value_at",
    "CITY10000_ODOMETRY_SIGMAS",
    "CITY10000_PRIOR_SIGMAS",
    "PRIOR_VARIANCES_2D",
    "PRIOR_VARIANCES_3D",
]
