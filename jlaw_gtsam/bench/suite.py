"""The benchmark suite behind ``jlaw bench``: which sizes, which methods, one table, the targets.

`run_suite` returns a `SuiteResult` (rows for the table, targets, raw
numbers, machine description); `format_table` renders it. Nothing here prints.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import platform
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from importlib.metadata import version

import gtsam
import numpy as np
import torch

from jlaw_gtsam.bench.choice import synthetic_graphs, time_choice
from jlaw_gtsam.bench.linsolve import study
from jlaw_gtsam.bench.problems import ChainSpec, make_problem
from jlaw_gtsam.bench.profile import lm_profile
from jlaw_gtsam.bench.smoother import TARGET_WINDOW, SmootherConfig, callback_seconds, run_smoother
from jlaw_gtsam.bench.solve import METHOD_LABELS, THESEUS_NOTE, SolveCase, bench_solve
from jlaw_gtsam.bench.startup import FIRST_SOLVE, first_solve, help_seconds
from jlaw_gtsam.bench.windows import solve_window, window_specs, worker_pid
from jlaw_gtsam.core.parallel import available_cores, init_worker, map_windows
from jlaw_gtsam.solvers.incremental import DEFAULT_RELINEARIZE_THRESHOLD as DEFAULT_THRESHOLD
from jlaw_gtsam.solvers.lm import LMParams, optimize

Say = Callable[[str], None]


@dataclass
class Row:
    section: str
    case: str
    method: str
    figure: str  # the measured number, formatted with its unit
    n: str = ""  # how many runs the median is over
    detail: str = ""
    ratio: str = ""
    note: str = ""


@dataclass
class Target:
    name: str
    goal: str
    measured: str
    met: bool | None  # None: not measured
    limit: str = ""


@dataclass
class SuiteResult:
    rows: list[Row] = field(default_factory=list)
    targets: list[Target] = field(default_factory=list)
    machine: dict = field(default_factory=dict)
    data: dict = field(default_factory=dict)
    seconds: float = 0.0

    def to_json(self) -> dict:
        return {
            "machine": self.machine,
            "seconds": self.seconds,
            "rows": [asdict(r) for r in self.rows],
            "targets": [asdict(t) for t in self.targets],
            "data": self.data,
        }


@dataclass
class SuitePlan:
    """What to run. `quick` and `full` are the two presets."""

    solve_cases: list[tuple[ChainSpec, dict]]  # (problem, keyword arguments of bench_solve)
    smoother_runs: list[tuple[int, object]]  # (T, SmootherConfig)
    linsolve: list[tuple[int, int]]  # (T, D)
    windows: tuple[int, int, int] | None  # (n windows, T, D) or None
    repeats: int = 3
    theseus_spec: ChainSpec = field(default_factory=lambda: ChainSpec(T=256, D=64))  # the size
    profile_spec: ChainSpec | None = field(default_factory=lambda: ChainSpec(T=512, D=64))
    startup_repeats: int = 3
    smoother_D: int = 64
    linsolve_budget_s: float = 30.0  # a way of solving slower than this on its first run is not repeated
    solve_budget_s: float = 30.0  # an LM method slower than this on its first run is not repeated
    choice: tuple[int, int] | None = (200, 16)  # (T, D) of the solver-choice graphs, None to skip

    @classmethod
    def quick(cls, repeats: int = 3) -> SuitePlan:
        return cls(
            solve_cases=[
                (ChainSpec(T=128, D=64), dict(methods=("a", "a_gtsam", "b", "c"))),
                (ChainSpec(T=256, D=64), dict(methods=("a", "c", "e"))),
                (ChainSpec(T=512, D=64), dict(methods=("a", "a_gtsam", "b", "c"), b_max_iterations=1)),
                (ChainSpec(T=64, D=192), dict(methods=("a", "c"))),
                (ChainSpec(T=128, D=64, poses=True), dict(methods=("a", "a_gtsam", "c"))),
            ],
            smoother_runs=[(1000, SmootherConfig())],
            linsolve=[(64, 192)],
            windows=None,
            repeats=repeats,
            startup_repeats=1,
            linsolve_budget_s=1.0,
            solve_budget_s=10.0,
        )

    @classmethod
    def full(cls, repeats: int = 3) -> SuitePlan:
        cases = []
        for D in (64, 192):
            for T in (128, 512, 2048):
                methods = ["a", "a_gtsam", "a_chain", "b", "c"] + (["d"] if D == 64 else [])
                kw = dict(methods=tuple(methods))
                if D == 192 and T > 128:
                    kw["b_max_iterations"] = 1  # minutes per iteration: extrapolated, and said so
                cases.append((ChainSpec(T=T, D=D), kw))
        cases.insert(1, (ChainSpec(T=256, D=64), dict(methods=("a", "c", "e"), repeats=max(repeats, 5))))
        for T in (128, 512, 2048):
            kw = dict(methods=("a", "a_gtsam", "b", "c"))
            if T > 512:
                kw["b_max_iterations"] = 1
            cases.append((ChainSpec(T=T, D=64, poses=True), kw))
        runs = [
            (2000, SmootherConfig()),
            (2000, SmootherConfig(lag=50)),
            (1000, SmootherConfig(relinearize_threshold=0.01)),
            (2000, SmootherConfig(lag=50, relinearize_threshold=0.01)),
        ]
        return cls(
            solve_cases=cases,
            smoother_runs=runs,
            linsolve=[(512, 64), (512, 192)],
            windows=(8, 512, 64),
            repeats=repeats,
            solve_budget_s=60.0,
        )


def _version(dist: str, module) -> str:
    try:
        return version(dist)
    except Exception:  # noqa: BLE001 - not installed as a distribution
        return getattr(module, "__version__", "?")


def machine_info(command: str = "") -> dict:

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:  # pragma: no cover
        load = None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "gtsam": _version("gtsam", gtsam),
        "numpy": np.__version__,
        "torch_threads": torch.get_num_threads(),
        "load_average_start": load,
        "command": command,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


# ---------------------------------------------------------------------------
# Formatting


def _s(x: float | None) -> str:
    if x is None or not np.isfinite(x):
        return "—"
    if x >= 100:
        return f"{x:.0f} s"
    if x >= 1:
        return f"{x:.2f} s"
    return f"{x * 1e3:.0f} ms" if x >= 0.01 else f"{x * 1e3:.2f} ms"


def _ms(x: float | None) -> str:
    return "—" if x is None or not np.isfinite(x) else f"{x * 1e3:.2f} ms"


def _x(r: float | None) -> str:
    return "—" if r is None or not np.isfinite(r) else (f"{r:.2f}×" if r < 10 else f"{r:.1f}×")


def format_table(result: SuiteResult) -> str:
    """The rows and the targets as one GitHub-flavoured markdown table."""
    head = ["section", "case", "method", "median", "n", "detail", "ratio", "note"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for r in result.rows:
        cells = [r.section, r.case, r.method, r.figure, r.n, r.detail, r.ratio, r.note]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    for t in result.targets:
        state = "MET" if t.met else ("not measured" if t.met is None else "NOT MET")
        cells = ["target", t.name, t.goal, t.measured, "", state, "", t.limit]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# Sections


def solve_rows(case: SolveCase) -> list[Row]:
    rows = []
    a = case.rows.get("a")
    for m, r in case.rows.items():
        if not np.isfinite(r.seconds):
            rows.append(Row("LM solve", r.case, METHOD_LABELS[m], "—", "", "", "", r.note))
            continue
        obj = "—" if r.final_error is None else f"{r.final_error:.8g}"
        detail = f"{r.iterations} it, objective {obj}" + (" (native graph)" if r.objective == "native" else "")
        if np.isfinite(r.cpu_seconds) and not r.extrapolated:
            detail += f"; CPU {_s(r.cpu_seconds)}"
        ratio = ""
        if m != "a" and a is not None:
            ratio = f"{m}/a {_x(case.ratio(m, 'a'))}"
            cr = case.cpu_ratio(m, "a")
            if cr is not None:
                ratio += f" (CPU {_x(cr)})"
            if m == "c":
                ratio += f"; a/c {_x(case.ratio('a', 'c'))}, per it. {_x(case.ratio_per_iteration('a', 'c'))}"
        rows.append(Row("LM solve", r.case, METHOD_LABELS[m], _s(r.seconds), str(len(r.runs)), detail, ratio, r.note))
    return rows


def run_suite(plan: SuitePlan, say: Say | None = None, command: str = "") -> SuiteResult:
    say = say or (lambda _msg: None)
    t_start = time.perf_counter()
    res = SuiteResult(machine=machine_info(command))
    res.data = {
        "solve": [],
        "smoother": [],
        "linsolve": [],
        "windows": None,
        "startup": {},
        "profile": [],
        "choice": [],
    }

    # start-up, each in a fresh interpreter (first, while this process is still small)
    say("start-up: jlaw --help, import + first solve (fresh processes)")
    help_s, heavy = help_seconds(plan.startup_repeats)
    first = first_solve(plan.startup_repeats, torch.get_num_threads())
    res.rows += startup_rows(help_s, heavy, first, plan.startup_repeats)
    res.data["startup"] = {"help_s": help_s, "help_imports_torch_or_gtsam": heavy, **asdict(first)}

    _warm_up()
    cases: dict[str, SolveCase] = {}
    for spec, kw in plan.solve_cases:
        say(f"LM solve: {spec.name} ({', '.join(kw['methods'])})")
        kw = {"repeats": plan.repeats, **kw}
        case = bench_solve(spec, budget_s=plan.solve_budget_s, **kw)
        cases[spec.name] = case
        res.rows.extend(solve_rows(case))
        res.data["solve"].append({"spec": asdict(spec), "rows": {m: asdict(r) for m, r in case.rows.items()}})

    if plan.profile_spec is not None:
        say(f"profile: where (a) spends its CPU time, {plan.profile_spec.name}")
        for solver in ("auto", "gtsam"):
            parts, total, used = lm_profile(plan.profile_spec, plan.repeats, solver)
            res.rows += profile_rows(plan.profile_spec, parts, total, used, plan.repeats)
            res.data["profile"].append(
                {"solver": used, "cpu_s": total, "parts": [asdict(p) for p in parts], "spec": asdict(plan.profile_spec)}
            )

    # iSAM2
    SD = plan.smoother_D
    cb = callback_seconds(ChainSpec(T=8, D=SD))
    res.rows.append(
        Row(
            "iSAM2",
            f"D={SD}",
            "one TransitionFactor linearize by its own callback (what plain GTSAM iSAM2 pays per factor)",
            _ms(cb),
            "20",
            "",
            "",
            "IncrementalSmoother never calls it: learned factors are linearized in batch and swapped",
        )
    )
    smoother_runs = []
    for T, cfg in plan.smoother_runs:
        say(f"iSAM2: {cfg.name}, T={T}")
        run = _fresh_process(run_smoother, ChainSpec(T=T, D=SD), cfg, batch_reference=cfg.lag is None)
        smoother_runs.append(run)
        res.rows += smoother_rows(run, SD)
        res.data["smoother"].append(
            {
                "T": T,
                "config": asdict(cfg),
                "checkpoints": run.checkpoints,
                "cpu_checkpoints": run.cpu_checkpoints,
                "rss_mb": run.rss_mb,
                "step_seconds": run.step_seconds.tolist(),
                "step_cpu": run.step_cpu.tolist(),
                "peak_mb": run.peak_mb,
                "online_error": run.online_error,
                "final_error": run.final_error,
                "finish_seconds": run.finish_seconds,
                "batch_error": run.batch_error,
                "relinearized_per_step": run.relinearized_per_step,
                "swapped_per_step": run.swapped_per_step,
            }
        )

    # linear_solver="auto" on the pipelines' graph shapes (benchmarks/solver_choice.py: the real ones)
    if plan.choice is not None:
        say("solver choice: each solver's LM iteration and auto's pick")
        for kind, graph, values in synthetic_graphs(*plan.choice):
            c = time_choice(kind, graph, values, repeats=plan.repeats)
            res.rows.append(choice_row(c))
            res.data["choice"].append(asdict(c) | {"ratio": c.ratio})

    # dense latent blocks
    for T, D in plan.linsolve:
        say(f"linear solve study: T={T}, D={D}")
        ways = study(T, D, repeats=plan.repeats, budget_s=plan.linsolve_budget_s)
        ref = ways[0].seconds
        for w in ways:
            ratio = "" if w.max_rel_diff is None else f"default/this {_x(ref / w.seconds)}"
            detail = "" if w.max_rel_diff is None else f"max rel. diff {w.max_rel_diff:.1e}"
            if w.cpu_per_wall is not None:
                detail += f", CPU/wall {w.cpu_per_wall:.2f}"
            res.rows.append(Row("linear solve", w.case, w.way, _s(w.seconds), str(w.n), detail, ratio, w.note))
            res.data["linsolve"].append(asdict(w))

    # scale-out
    if plan.windows is not None:
        say("scale-out: windows serial vs processes")
        res.rows.extend(_windows_rows(plan.windows, res))

    res.targets = _targets(cases, plan.theseus_spec, smoother_runs, help_s, first)
    res.seconds = time.perf_counter() - t_start
    try:
        res.machine["load_average_end"] = os.getloadavg()
    except OSError:  # pragma: no cover
        pass
    return res


def choice_row(c) -> Row:
    times = ", ".join(f"{k} {v:.3f} s" for k, v in sorted(c.seconds.items()))
    return Row(
        "solver choice",
        c.kind,
        f"auto picked {c.picked}",
        _x(c.ratio),
        "",
        f"CPU per LM iteration: {times}",
        "pick / fastest",
        c.note,
    )


def startup_rows(help_s: float, heavy: bool, first, repeats: int) -> list[Row]:
    return [
        Row(
            "start-up",
            "fresh process",
            "jlaw --help",
            _s(help_s),
            str(repeats),
            "imports torch or gtsam" if heavy else "imports neither torch nor gtsam",
        ),
        Row(
            "start-up",
            f"fresh process, latent T={FIRST_SOLVE['T']} D={FIRST_SOLVE['D']}",
            "import torch + gtsam + jlaw_gtsam",
            _s(first.import_s),
            str(first.runs),
        ),
        Row(
            "start-up",
            f"fresh process, latent T={FIRST_SOLVE['T']} D={FIRST_SOLVE['D']}",
            "first jl.optimize vs a warm one (same process)",
            _s(first.first_s),
            str(first.runs),
            f"warm {_s(first.warm_s)}: first costs +{_s(first.overhead_s)}; {first.iterations} it",
            "",
            "torch._dynamo imported" if first.dynamo_imported else "torch._dynamo never imported",
        ),
    ]


def profile_rows(spec: ChainSpec, parts, total: float, used: str, repeats: int) -> list[Row]:
    case = f"{spec.name}, linear solver {used}"
    rows = [Row("profile", case, "one warm jl.optimize (CPU time)", _s(total), str(repeats), "100 %")]
    for p in parts:
        rows.append(Row("profile", case, p.name, _s(p.seconds), str(repeats), f"{p.share * 100:.1f} %"))
    return rows


def smoother_rows(run, SD: int) -> list[Row]:
    cfg, T = run.config, run.spec.T
    rows = []
    for c, (med, p95) in run.checkpoints.items():
        cm, cp = run.cpu_checkpoints.get(c, (float("nan"), float("nan")))
        n_in = len(run.step_seconds[slice(max(0, c - max(50, c // 10)), c)])
        rss = run.rss_mb.get(c)
        rows.append(
            Row(
                "iSAM2",
                f"D={SD}, step at T={c}",
                cfg.name,
                _ms(med),
                f"{n_in} steps",
                f"p95 {_ms(p95)}; CPU median {_ms(cm)}, p95 {_ms(cp)}"
                + ("" if rss is None else f"; RSS +{rss:.0f} MB"),
            )
        )
    win = run.window(*TARGET_WINDOW)
    if win is not None:
        cw = run.window(*TARGET_WINDOW, cpu=True)
        rows.append(
            Row(
                "iSAM2",
                f"D={SD}, steps {TARGET_WINDOW[0]}-{TARGET_WINDOW[1]}",
                cfg.name,
                _ms(win[0]),
                f"{TARGET_WINDOW[1] - TARGET_WINDOW[0]} steps",
                f"p95 {_ms(win[1])}; CPU median {_ms(cw[0])}, p95 {_ms(cw[1])}",
                "",
                "the issue's latency target",
            )
        )
    detail = (
        f"total {_s(run.total_seconds)} for {T} steps, latency slope {run.growth_ms_per_1000_steps():+.2f} ms per "
        f"1000 steps, peak RSS +{run.peak_mb:.0f} MB (own process); per step {run.relinearized_per_step:.1f} "
        f"variables relinearized, {run.swapped_per_step:.1f} learned factors swapped"
    )
    note = ""
    if run.final_error is not None and run.batch_error is not None:
        note = (
            f"online objective {run.online_error:.10g}; finish() {run.final_error:.10g} in "
            f"{_s(run.finish_seconds)} vs batch LM {run.batch_error:.10g} "
            f"({(run.final_error - run.batch_error) / run.batch_error:+.1e} rel.)"
        )
    rows.append(Row("iSAM2", f"D={SD}, T={T}", cfg.name, _s(run.total_seconds), "1 run", detail, "", note))
    return rows


def _fresh_process(fn, *args, **kwargs):
    """fn(*args, **kwargs) in a new (spawned) process: its peak-memory figures then start from a clean heap.

    (In this process earlier sections have already grown the heap, so a smoother's allocations would reuse
    freed memory and its RSS increase would read as zero.)
    """

    with ProcessPoolExecutor(
        1,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=init_worker,
        initargs=(torch.get_num_threads(), list(sys.path)),
    ) as pool:
        return pool.submit(functools.partial(fn, *args, **kwargs)).result()


def _warm_up() -> None:
    """First calls pay for lazy imports inside torch.func and GTSAM; keep them out of every timing."""

    p = make_problem(ChainSpec(T=16, D=8))
    g = p.learned_graph()
    optimize(g, p.initial, LMParams(linear_solver="auto"))
    optimize(g, p.initial)
    gtsam.LevenbergMarquardtOptimizer(g, p.initial, gtsam.LevenbergMarquardtParams()).optimize()


def _windows_rows(windows, res: SuiteResult) -> list[Row]:

    n, T, D = windows
    specs = window_specs(n, T, D)
    case = f"{n} windows, latent T={T} D={D}"
    t0 = time.perf_counter()
    serial = map_windows(solve_window, specs, workers=1)
    t_serial = time.perf_counter() - t0
    workers = min(available_cores(), n)
    t0 = time.perf_counter()
    map_windows(worker_pid, range(workers), workers=workers)  # start-up alone: spawn + import torch and GTSAM
    t_start = time.perf_counter() - t0
    t0 = time.perf_counter()
    par = map_windows(solve_window, specs, workers=workers)
    t_par = time.perf_counter() - t0
    same = all(np.array_equal(a["z"], b["z"]) and a["final_error"] == b["final_error"] for a, b in zip(serial, par))
    rows = [
        Row("scale-out", case, "map_windows, workers=1 (serial, in process)", _s(t_serial), "1"),
        Row(
            "scale-out",
            case,
            f"map_windows, {workers} spawned processes",
            _s(t_par),
            "1",
            "results identical to serial" if same else "RESULTS DIFFER from serial",
            f"serial/parallel {_x(t_serial / t_par)}; without start-up {_x(t_serial / max(t_par - t_start, 1e-9))}",
            f"includes {_s(t_start)} to start {workers} processes (spawn, import torch + GTSAM)",
        ),
    ]
    res.data["windows"] = {
        "n": n,
        "T": T,
        "D": D,
        "serial_s": t_serial,
        "parallel_s": t_par,
        "workers": workers,
        "startup_s": t_start,
        "identical": same,
    }
    return rows


def _targets(cases: dict[str, SolveCase], spec256: ChainSpec, runs, help_s: float, first) -> list[Target]:
    out = []
    c512 = cases.get(ChainSpec(T=512, D=64).name)
    if c512 is not None and "c" in c512.rows and "a" in c512.rows:
        a, c = c512.rows["a"], c512.rows["c"]
        ri, r = c512.ratio_per_iteration("a", "c"), c512.ratio("a", "c")
        cr = c512.cpu_ratio("a", "c")
        cri = None if cr is None else cr * c.iterations / a.iterations
        out.append(
            Target(
                "(a)/(c) at T=512, D=64: warm jl.optimize vs the native-GTSAM floor, same iteration count",
                "≤ 1.0",
                f"per iteration {_x(ri)} wall, {_x(cri)} CPU ({a.iterations} vs {c.iterations} iterations); "
                f"per solve {_x(r)} wall, {_x(cr)} CPU",
                ri is not None and ri <= 1.0,
                "see the profile rows: the block-tridiagonal solve and the batched MLP Jacobians (D tangent "
                "directions per factor, which the native floor has no counterpart of)",
            )
        )
    c2048 = cases.get(ChainSpec(T=2048, D=64).name)
    if c2048 is not None and "b" in c2048.rows:
        r = c2048.ratio("b", "a")
        b = c2048.rows["b"]
        out.append(
            Target(
                "(b)/(a) at T=2048, D=64: GTSAM LM over the same CustomFactors, end to end",
                "≥ 10, measured",
                _x(r) + (" (b EXTRAPOLATED)" if b.extrapolated else f" (b measured: {b.iterations} iterations)"),
                r is not None and r >= 10 and not b.extrapolated,
            )
        )
    c256 = cases.get(spec256.name)
    e = None if c256 is None else c256.rows.get("e")
    if e is not None and np.isfinite(e.seconds):
        a = c256.rows["a"]
        r = c256.ratio("e", "a")
        rel = (e.final_error - a.final_error) / abs(a.final_error)
        out.append(
            Target(
                f"(e)/(a) at T={spec256.T}, D={spec256.D}: Theseus 0.2.3 LM vs jl.optimize, same final objective",
                "≥ 10",
                f"{_x(r)} wall, {_x(c256.cpu_ratio('e', 'a'))} CPU; objectives {a.final_error:.10g} (a) vs "
                f"{e.final_error:.10g} (e), {rel:+.1e} rel.",
                r is not None and r >= 10 and abs(rel) <= 1e-6,
            )
        )
    else:
        out.append(
            Target(f"(e)/(a) at T={spec256.T}, D={spec256.D}", "≥ 10", "Theseus not installed here", None, THESEUS_NOTE)
        )
    for name, case in cases.items():
        if "d" in case.rows and "a" in case.rows:
            a, d = case.rows["a"], case.rows["d"]
            met = a.final_error <= d.final_error * (1 + 1e-12) and a.seconds < d.seconds
            out.append(
                Target(
                    f"(a) vs (d) L-BFGS, {name}",
                    "lower or equal objective in less time",
                    f"a {a.final_error:.8g} in {_s(a.seconds)}; d {d.final_error:.8g} in {_s(d.seconds)}"
                    + ("" if d.reached else " (d did not reach a)"),
                    met,
                )
            )
    for run in runs:
        win = run.window(*TARGET_WINDOW)
        if run.config.lag is None and win is not None and run.config.relinearize_threshold == DEFAULT_THRESHOLD:
            cw = run.window(*TARGET_WINDOW, cpu=True)
            rel = None
            if run.final_error is not None and run.batch_error:
                rel = (run.final_error - run.batch_error) / run.batch_error
            out.append(
                Target(
                    f"iSAM2 median step over steps {TARGET_WINDOW[0]}-{TARGET_WINDOW[1]}, D={run.spec.D}, "
                    f"IncrementalSmoother() defaults; finish() at the batch objective",
                    "≤ 10 ms; |finish - batch| ≤ 1e-6 rel.",
                    f"median {_ms(win[0])} (p95 {_ms(win[1])}), CPU median {_ms(cw[0])}; finish "
                    + ("—" if rel is None else f"{rel:+.1e} rel."),
                    win[0] <= 0.010 and rel is not None and abs(rel) <= 1e-6,
                    "" if win[0] <= 0.010 else "wall time under the shared machine's load; see the CPU median",
                )
            )
        if run.config.lag is not None:
            slope = run.growth_ms_per_1000_steps()
            out.append(
                Target(
                    f"fixed-lag {run.config.lag:g} step latency flat in T, D={run.spec.D}, {run.config.name}",
                    "slope ~0",
                    f"{slope:+.2f} ms per 1000 steps; "
                    + ", ".join(f"T={c}: {_ms(m)}" for c, (m, _) in run.checkpoints.items()),
                    abs(slope) <= 1.0,
                )
            )
    out.append(
        Target(
            "jlaw --help (fresh process)",
            "≤ 0.5 s",
            _s(help_s),
            help_s <= 0.5,
        )
    )
    out.append(
        Target(
            f"first jl.optimize in a fresh process over a warm one (T={FIRST_SOLVE['T']}, D={FIRST_SOLVE['D']})",
            "≤ +0.5 s",
            f"+{_s(first.overhead_s)} (first {_s(first.first_s)}, warm {_s(first.warm_s)})",
            first.overhead_s <= 0.5,
        )
    )
    lat = {
        T: cases[ChainSpec(T=T, D=64).name].rows["a"] for T in (128, 512, 2048) if ChainSpec(T=T, D=64).name in cases
    }
    if len(lat) >= 2:
        Ts = sorted(lat)
        per = [lat[T].seconds_per_iteration / T for T in Ts]
        growth = per[-1] / per[0]
        out.append(
            Target(
                "(a) cost linear in T (D=64)",
                "time per iteration per step ~constant",
                ", ".join(f"T={T}: {p * 1e6:.0f} µs" for T, p in zip(Ts, per)) + f" (ratio {growth:.2f})",
                growth <= 1.5,
            )
        )
    return out
