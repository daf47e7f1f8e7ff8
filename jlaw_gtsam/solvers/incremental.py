"""Online smoothing with iSAM2, one call per time step, from Python: the package's one iSAM2 driver.

`IncrementalSmoother.step` takes the factors and new variables of one time
step, updates the Bayes tree and returns the estimate of what is new or
changed (or everything, or nothing). With ``lag`` set it runs GTSAM's
``IncrementalFixedLagSmoother``, which marginalises variables older than
``lag`` steps so each step costs the same however long the run. `finish`
solves everything added so far to the batch optimum. Classical pose-graph
iSAM2 (`jlaw_gtsam.slam.posegraph.solve_isam2`) and the iSAM2 block solver of
alternating run on it too.

**Learned factors are linearized in batch, not called back.** Inside GTSAM's
iSAM2 a Python factor is one callback per (re)linearization, each with a copy
of the whole Values (~1.7 ms per factor at D=64). Here iSAM2 never sees a
learned factor as a callback: each is handed over as a
``gtsam.LinearContainerFactor`` holding its whitened ``JacobianFactor`` and its
linearization point, and *replaced* (removed and added again, by factor index)
exactly when iSAM2's own rule would relinearize it:

1. before an update, iSAM2's delta for the variables of learned factors is read
   (``getDelta()`` runs the same lazy back-substitution the update runs first)
   and iSAM2's rule applied: a variable is relinearized when
   ``max |delta_j| >= threshold`` (``CheckRelinearizationFull``; on updates where
   the update count is a multiple of ``relinearize_skip``; never for the
   variables a fixed-lag smoother has fixed);
2. iSAM2 will move those variables to ``theta_j (+) delta_j``; the smoother
   keeps its own copy of theta for the variables of learned factors, so the new
   linearization point of every affected learned factor is known without
   copying any Values;
3. every affected learned factor and this step's new ones are evaluated in one
   batched torch call per network (`jlaw_gtsam.linear.linearizer.linearize_records`:
   traced forward-mode Jacobians, robust reweighting, whitening) and wrapped as
   LinearContainerFactors at exactly that point;
4. one ``update(native factors + new containers, new values, remove = the old
   containers)``. iSAM2 linearizes each new container at its own linearization
   point, so the linear system equals the one iSAM2 would build by calling the
   factors back (tests compare the two).

Native GTSAM factors and a user's own ``CustomFactor``s go to iSAM2 as they are.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import key_name
from jlaw_gtsam.core.values import value_type
from jlaw_gtsam.factors.base import LearnedRecord, record_of
from jlaw_gtsam.factors.graph import Graph
from jlaw_gtsam.linear.linearizer import linearize_records
from jlaw_gtsam.solvers.lm import LMParams, optimize

ESTIMATES = ("changed", "new", "all", "none")

#: GTSAM's own default (``ISAM2Params``). At D=64 on the benchmark chain it relinearizes ~1 latent a step
#: (0.01: ~10, each re-eliminating a stretch of the Bayes tree); `finish` reaches the batch optimum either way.
DEFAULT_RELINEARIZE_THRESHOLD = 0.1


@dataclass(eq=False)
class _Slot:
    """One learned factor inside iSAM2: its record, the factor as given, and the container standing in for it."""

    record: LearnedRecord
    factor: object
    container: object = None
    index: int = -1  # the container's factor index inside iSAM2


def _read_value(values: gtsam.Values, key: int):
    """(value, type name) of one variable; vectors (the usual case) first and without exceptions."""
    try:
        return np.asarray(values.atVector(key)), "Vector"
    except RuntimeError:
        kind = value_type(values, key)
        return getattr(values, f"at{kind}")(key), kind


def _dim(value) -> int:
    if isinstance(value, np.ndarray):
        return int(value.size)
    return int(np.size(value.localCoordinates(value)))


def _retract(value, d: np.ndarray):
    if isinstance(value, np.ndarray):
        return value + d  # GTSAM's vector retract is exactly this
    return value.retract(d)


class IncrementalSmoother:
    """iSAM2 (or its fixed-lag smoother) fed one step at a time; see the module docstring."""

    def __init__(
        self,
        relinearize_threshold: float = DEFAULT_RELINEARIZE_THRESHOLD,
        relinearize_skip: int = 1,
        lag: float | None = None,
    ):
        if not relinearize_threshold >= 0 or not np.isfinite(relinearize_threshold):
            raise JlawError(f"relinearize_threshold must be a finite number >= 0, got {relinearize_threshold}")
        if int(relinearize_skip) < 1:
            raise JlawError(f"relinearize_skip must be >= 1, got {relinearize_skip}")
        self._threshold, self._skip = float(relinearize_threshold), int(relinearize_skip)
        self.lag = None if lag is None else float(lag)
        if self.lag is not None and self.lag <= 0:
            raise JlawError(f"lag must be positive, got {lag}")
        self._reset_state()
        self._inserted = gtsam.Values()  # every variable's initial value (to rebuild after a failure)
        self._returned: dict[int, object] = {}  # the latest estimate read back of each variable
        self._types: dict[int, str] = {}
        self._stamps: dict[int, float] = {}
        self._known: set[int] = set()
        self._dirty = False
        self.steps = 0
        self.step_seconds: list[float] = []
        #: per update: how many variables of learned factors were relinearized, how many learned factors swapped
        self.relinearized: list[int] = []
        self.swapped: list[int] = []

    # ------------------------------------------------------------------------------------------ state
    def _reset_state(self) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self._threshold)
        params.relinearizeSkip = self._skip
        params.findUnusedFactorSlots = True  # swapped containers free their slots: the factor table stays bounded
        if self.lag is None:
            self._isam = gtsam.ISAM2(params)
        else:
            self._isam = gtsam.IncrementalFixedLagSmoother(self.lag, params)
        self._count = 0  # iSAM2's own update count (relinearize_skip counts these)
        self._slots: dict[int, _Slot] = {}  # factor index -> learned slot
        self._natives: dict[int, object] = {}  # factor index -> native factor as given
        self._marginals: list = []  # fixed-lag: the marginal factors GTSAM holds (for a rebuild)
        self._by_key: dict[int, set[int]] = defaultdict(set)  # variable -> ids of the learned slots on it
        self._slot_by_id: dict[int, _Slot] = {}
        self._theta: dict[int, object] = {}  # iSAM2's linearization point of every variable of a learned factor
        self._dims: dict[int, int] = {}
        self._learned_keys: list[int] | None = None  # the keys of _theta, sorted (rebuilt when they change)
        self._layout_dims = np.zeros(0, dtype=np.int64)
        self._common_dim: int | None = None

    def _isam2(self):
        return self._isam if self.lag is None else self._isam.getISAM2()

    # ------------------------------------------------------------------------------------------ checks
    def _check_step(self, new_factors, new_values) -> set[int]:
        if not isinstance(new_factors, gtsam.NonlinearFactorGraph) or not isinstance(new_values, gtsam.Values):
            raise JlawError("step() takes a gtsam.NonlinearFactorGraph and a gtsam.Values")
        new_keys = set(new_values.keys())
        dup = new_keys & self._known
        if dup:
            raise JlawError(f"variables already in the smoother: {', '.join(key_name(k) for k in sorted(dup)[:8])}")
        available = self._known | new_keys
        used: set[int] = set()
        for i in range(new_factors.size()):
            f = new_factors.at(i)
            if f is None:
                continue
            used.update(f.keys())
            missing = [k for k in f.keys() if k not in available]
            if missing:
                raise JlawError(
                    f"factor {i} of this step uses unknown variables {', '.join(key_name(k) for k in missing)}"
                )
        unused = new_keys - used
        if unused:
            raise JlawError(
                f"new variables without any factor in this step (they would be unconstrained): "
                f"{', '.join(key_name(k) for k in sorted(unused)[:8])}"
            )
        return new_keys

    # ------------------------------------------------------------------------------------------ the engine
    def _mirror(self, key: int, value) -> None:
        """Start mirroring iSAM2's linearization point of ``key`` (a variable a learned factor uses)."""
        d = _dim(value)
        self._theta[key], self._dims[key] = value, d
        keys = self._learned_keys
        if keys is not None and (not keys or key > keys[-1]):
            keys.append(key)  # the usual case: a new variable sorts last
            self._layout_dims = np.append(self._layout_dims, d)
            self._common_dim = d if len(keys) == 1 or self._common_dim == d else None
        else:
            self._learned_keys = None

    def _layout(self) -> tuple[list[int], np.ndarray, int | None]:
        """The mirrored keys in sorted order (the order of iSAM2's delta vector), their dims, the common dim."""
        if self._learned_keys is None:
            keys = sorted(self._theta)
            dims = np.array([self._dims[k] for k in keys], dtype=np.int64)
            common = int(dims[0]) if dims.size and np.all(dims == dims[0]) else None
            self._learned_keys, self._layout_dims, self._common_dim = keys, dims, common
        return self._learned_keys, self._layout_dims, self._common_dim

    def _relinearized(self, count: int, force: bool) -> dict[int, np.ndarray]:
        """The variables of learned factors iSAM2 will relinearize in an update with this count, and their deltas."""
        if not self._theta or not (force or count % self._skip == 0):
            return {}
        keys, dims, common = self._layout()
        delta = self._isam.getDelta()  # also runs iSAM2's pending back-substitution (the update would, first)
        if delta.size() == len(keys):  # every variable is mirrored: the whole vector, in sorted-key order
            flat = np.asarray(delta.vector()).ravel()
        else:
            flat = np.asarray(delta.vector(keys)).ravel()
        threshold = 0.0 if force else self._threshold
        out: dict[int, np.ndarray] = {}
        if common is not None:
            M = flat.reshape(len(keys), common)
            for i in np.nonzero(np.abs(M).max(axis=1) >= threshold)[0] if common else []:
                out[keys[i]] = M[i].copy()
        else:
            off = 0
            for k, d in zip(keys, dims):
                seg = flat[off : off + d]
                off += d
                if d and np.abs(seg).max() >= threshold:
                    out[k] = seg.copy()
        if self.lag is not None and out:
            for k in self._isam2().getFixedVariables():
                out.pop(k, None)
        return out

    def _point(self, keys, override: dict, new_values: gtsam.Values) -> gtsam.Values:
        """iSAM2's linearization point after this update, for ``keys``."""
        lp = gtsam.Values()
        for k in keys:
            if k in override:
                lp.insert(k, override[k])
            elif k in self._theta:
                lp.insert(k, self._theta[k])
            else:
                lp.insert(k, _read_value(new_values, k)[0])
        return lp

    def _update(self, natives: list, new_slots: list[_Slot], new_values: gtsam.Values, stamp: float, force: bool):
        """One iSAM2 update with learned factors batched; returns iSAM2's result. Raises before touching iSAM2
        when a learned factor fails to evaluate; leaves the smoother dirty when iSAM2 itself fails."""
        count = self._count + 1
        force = force and self.lag is None  # the fixed-lag smoother has no forced relinearization
        # older variables that a learned factor joins for the first time (they had only native factors): mirror
        # their linearization point now (one copy of iSAM2's), so that this update's check covers them too
        fresh = {k for s in new_slots for k in s.record.keys if k not in self._theta and not new_values.exists(k)}
        if fresh:
            held = self._isam.getLinearizationPoint()
            for k in fresh:
                self._mirror(k, _read_value(held, k)[0])
        relin = self._relinearized(count, force)
        theta_new = {k: _retract(self._theta[k], d) for k, d in relin.items()}
        affected_ids: set[int] = set()
        for k in relin:
            affected_ids |= self._by_key[k]
        affected = [self._slot_by_id[i] for i in affected_ids]
        # fresh linearizations of swapped and new learned factors, at iSAM2's next linearization point
        todo = affected + new_slots
        point_keys = {k for s in todo for k in s.record.keys}
        lp = self._point(point_keys, theta_new, new_values)
        linear = linearize_records([s.record for s in todo], lp) if todo else []
        containers = [gtsam.LinearContainerFactor(f, lp) for f in linear]
        graph = gtsam.NonlinearFactorGraph()
        for f in natives:
            graph.add(f)
        for c in containers:
            graph.add(c)
        remove = [s.index for s in affected]
        new_keys = list(new_values.keys())
        try:
            if self.lag is None:
                if force:
                    up = gtsam.ISAM2UpdateParams()
                    up.removeFactorIndices = remove
                    up.force_relinearize = True
                    up.forceFullSolve = True  # relinearizes every variable (threshold 0), as predicted above
                    result = self._isam.update(graph, new_values, up)
                else:
                    result = self._isam.update(graph, new_values, remove)
            else:
                self._isam.update(graph, new_values, {k: stamp for k in new_keys}, remove)
                result = self._isam.getISAM2Result()
        except Exception:
            self._dirty = True
            raise
        self._count = count
        # bookkeeping: factor indices, the mirror of theta
        idx = [int(i) for i in result.getNewFactorsIndices()]
        for f, i in zip(natives, idx):
            self._natives[i] = f
        for s in affected:
            self._slots.pop(s.index, None)
        for s, c, i in zip(todo, containers, idx[len(natives) :]):
            s.container, s.index = c, i
            self._slots[i] = s
        for s in new_slots:
            self._slot_by_id[id(s)] = s
            for k in s.record.keys:
                self._by_key[k].add(id(s))
                if k not in self._theta:
                    self._mirror(k, _read_value(lp, k)[0])
        self._theta.update(theta_new)
        self.relinearized.append(len(relin))
        self.swapped.append(len(affected))
        if self.lag is not None:
            self._after_marginalization()
        return result

    def _after_marginalization(self) -> None:
        """Fixed lag: forget what GTSAM marginalized, and remember the marginal factors it now holds."""
        live = set(self._isam.timestamps().keys())
        gone = [k for k in self._known if k not in live]
        if not gone:
            return
        gone_set = set(gone)
        for k in gone:
            for sid in self._by_key.pop(k, ()):
                s = self._slot_by_id.pop(sid, None)
                if s is None:
                    continue
                self._slots.pop(s.index, None)
                for kk in s.record.keys:
                    if kk != k:
                        self._by_key[kk].discard(sid)
            self._theta.pop(k, None)
            self._dims.pop(k, None)
        self._learned_keys = None
        self._natives = {i: f for i, f in self._natives.items() if not gone_set.intersection(f.keys())}
        held = self._isam.getFactors()
        ours = set(self._slots) | set(self._natives)
        self._marginals = [held.at(i) for i in range(held.size()) if held.at(i) is not None and i not in ours]
        self._known -= gone_set
        for k in gone:
            self._returned.pop(k, None)

    # ------------------------------------------------------------------------------------------ public API
    def step(
        self,
        new_factors: gtsam.NonlinearFactorGraph,
        new_values: gtsam.Values,
        time_stamp: float | None = None,
        *,
        estimate: str = "changed",
    ) -> gtsam.Values:
        """Add one step's factors and variables; return the estimate.

        ``estimate``: ``"changed"`` (default: this step's new variables and every variable iSAM2 marked in
        this update, i.e. touched by a new or removed factor or relinearized), ``"new"`` (only the new
        variables), ``"all"`` (every variable: a copy of the whole estimate, O(size) per step) or
        ``"none"``. Checked before GTSAM sees anything, so a rejected step leaves the smoother as it was:
        every factor key must be known or new, and no new variable may already exist. A failure while
        evaluating a learned factor, or inside GTSAM's update, leaves the smoother at the accepted steps.
        """
        if estimate not in ESTIMATES:
            raise JlawError(f"estimate must be one of {', '.join(ESTIMATES)}, got {estimate!r}")
        new_keys = self._check_step(new_factors, new_values)
        if self._dirty:
            self._rebuild()
        t0 = time.perf_counter()
        stamp = float(self.steps if time_stamp is None else time_stamp)
        natives, new_slots = [], []
        for i in range(new_factors.size()):
            f = new_factors.at(i)
            if f is None:
                continue
            rec = record_of(f)
            if rec is None:
                natives.append(f)
            else:
                new_slots.append(_Slot(rec, f))
        for k in new_keys:
            if k not in self._types:
                self._types[k] = _read_value(new_values, k)[1]
        try:
            result = self._update(natives, new_slots, new_values, stamp, force=False)
            out = self._read(self._estimate_keys(estimate, new_keys, result))
        except Exception as exc:  # noqa: BLE001 - a learned factor or GTSAM failed
            # a failure before iSAM2's update leaves it untouched; one inside it is rebuilt from the accepted
            # factors before the next use (not now: the cause, e.g. a network returning NaN, may still be there)
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise JlawError(f"iSAM2 update failed at step {self.steps} and was rolled back: {msg}") from None
        self.step_seconds.append(time.perf_counter() - t0)
        self._inserted.insert(new_values)
        self._known |= new_keys
        if self.lag is not None:
            self._known &= set(self._isam.timestamps().keys())
        self._stamps.update({k: stamp for k in new_keys})
        self.steps += 1
        if estimate == "all":
            return self._isam.calculateEstimate()
        return out

    def _estimate_keys(self, estimate: str, new_keys: set[int], result) -> list[int]:
        if estimate in ("none", "all"):
            return []
        keys = set(new_keys)
        if estimate == "changed":
            keys.update(int(k) for k in result.getMarkedKeys())
        if self.lag is not None:
            live = self._isam.timestamps()
            keys = {k for k in keys if k in live}
        return sorted(keys)

    def _read(self, keys) -> gtsam.Values:
        """The estimates of ``keys``, one variable at a time (no copy of the whole estimate)."""
        out = gtsam.Values()
        for k in keys:
            v = getattr(self._isam, f"calculateEstimate{self._types[k]}")(k)
            out.insert(k, v)
            self._returned[k] = v
        return out

    def update(self, iterations: int = 1, relinearize_all: bool = False) -> None:
        """Extra iSAM2 updates with no new factors (``relinearize_all`` relinearizes every variable)."""
        if self._dirty:
            self._rebuild()
        for _ in range(int(iterations)):
            try:
                self._update([], [], gtsam.Values(), float(self.steps), force=bool(relinearize_all))
            except Exception as exc:  # noqa: BLE001
                msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise JlawError(f"iSAM2 update failed and was rolled back: {msg}") from None

    def estimate_of(self, key: int, like: gtsam.Values | None = None) -> object:
        """The current estimate of one variable, without reading back the others."""
        if key not in self._known:
            raise JlawError(f"no variable {key_name(key)} in the smoother")
        if self._dirty:
            self._rebuild()
        return getattr(self._isam, f"calculateEstimate{self._types[key]}")(key)

    def _start_values(self) -> gtsam.Values:
        """Where a rebuilt solver starts: iSAM2's linearization point for variables of learned factors, the
        latest estimate read back (or the initial value) for the others."""
        start = gtsam.Values()
        for k in self._known:
            if k in self._theta:
                start.insert(k, self._theta[k])
            elif k in self._returned:
                start.insert(k, self._returned[k])
            else:
                start.insert(k, getattr(self._inserted, f"at{self._types[k]}")(k))
        return start

    def _rebuild(self) -> None:
        """Restore the state of the accepted steps after a failed update: a fresh solver over the factors it
        held (learned factors as their containers, fixed-lag marginals included), started at their
        linearization points."""
        held = [self._natives[i] for i in sorted(self._natives)]
        slots = [self._slots[i] for i in sorted(self._slots)]
        marginals = list(self._marginals)
        theta, dims, by_key, slot_by_id = dict(self._theta), dict(self._dims), self._by_key, self._slot_by_id
        start = self._start_values()
        self._reset_state()
        self._theta, self._dims, self._by_key, self._slot_by_id = theta, dims, by_key, slot_by_id
        graph = gtsam.NonlinearFactorGraph()
        for f in held:
            graph.add(f)
        for s in slots:
            graph.add(s.container)
        for f in marginals:
            graph.add(f)
        if graph.size():
            if self.lag is None:
                result = self._isam.update(graph, start)
            else:
                self._isam.update(graph, start, {k: self._stamps.get(k, 0.0) for k in start.keys()})
                result = self._isam.getISAM2Result()
            self._count = 1
            idx = [int(i) for i in result.getNewFactorsIndices()]
            for f, i in zip(held, idx):
                self._natives[i] = f
            for s, i in zip(slots, idx[len(held) : len(held) + len(slots)]):
                s.index = i
                self._slots[i] = s
            self._marginals = marginals
        self._dirty = False

    def estimate(self) -> gtsam.Values:
        """The current estimate of every variable (after a failed step: the estimate before it)."""
        if self._dirty:
            self._rebuild()
        return self._isam.calculateEstimate()

    def marginal_covariance(self, key: int) -> np.ndarray:
        if self._dirty:
            self._rebuild()
        if key not in self._known:
            raise JlawError(f"no variable {key_name(key)} in the smoother")
        return np.asarray(self._isam.marginalCovariance(key))

    def factors(self) -> Graph:
        """The factors the smoother holds, as they were given (learned factors as factors, not their
        linearizations; in fixed-lag mode without the factors of marginalised variables and without GTSAM's
        marginals)."""
        if self._dirty:
            self._rebuild()
        out = Graph()
        for i in sorted(self._natives):
            out.add(self._natives[i])
        for i in sorted(self._slots):
            out.add(self._slots[i].factor)
        return out

    def finish(self, max_updates: int = 20, tolerance: float = 1e-10) -> gtsam.Values:
        """Solve everything added so far to the batch optimum and return it.

        iSAM2 never relinearizes a variable whose update is below the
        relinearization threshold, so its online estimate stops short of the
        optimum. Here the held factors are solved by batch Levenberg-Marquardt
        (`jlaw_gtsam.optimize`, at most ``max_updates`` iterations, relative
        decrease ``tolerance``) from the current estimate, and the smoother
        restarts at that point with every factor linearized there, so later
        steps still work. (Fixed-lag mode returns its current estimate:
        marginalised variables cannot be revisited.)
        """
        if self.lag is not None:
            return self.estimate()
        if self._dirty:
            self._rebuild()
        graph = self.factors()
        if not graph.size():
            return gtsam.Values()
        params = LMParams(
            max_iterations=int(max_updates),
            relative_tolerance=float(tolerance),
            absolute_tolerance=float(tolerance),
            linear_solver="auto",
        )
        values, _ = optimize(graph, self._isam.calculateEstimate(), params, check=False, allow_unused=True)
        natives = [self._natives[i] for i in sorted(self._natives)]
        slots = [self._slots[i] for i in sorted(self._slots)]
        self._reset_state()
        for s in slots:
            self._slot_by_id[id(s)] = s
            for k in s.record.keys:
                self._by_key[k].add(id(s))
                if k not in self._theta:
                    self._theta[k] = _read_value(values, k)[0]
                    self._dims[k] = _dim(self._theta[k])
        linear = linearize_records([s.record for s in slots], values) if slots else []
        graph = gtsam.NonlinearFactorGraph()
        for f in natives:
            graph.add(f)
        containers = [gtsam.LinearContainerFactor(f, values) for f in linear]
        for c in containers:
            graph.add(c)
        result = self._isam.update(graph, values)
        self._count = 1
        idx = [int(i) for i in result.getNewFactorsIndices()]
        for f, i in zip(natives, idx):
            self._natives[i] = f
        for s, c, i in zip(slots, containers, idx[len(natives) :]):
            s.container, s.index = c, i
            self._slots[i] = s
        for k in values.keys():
            self._returned[k] = getattr(values, f"at{self._types[k]}")(k)
        return values
