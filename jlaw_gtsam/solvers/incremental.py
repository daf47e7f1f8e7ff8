"""Online smoothing with iSAM2, one call per time step, from Python: the package's one iSAM2 driver.

`IncrementalSmoother.step` takes the factors and new variables of one time
step (the learned factors of this package work inside iSAM2 like any other),
updates the Bayes tree and returns the estimate (all of it, or only the new
variables). With ``lag`` set it runs GTSAM's ``IncrementalFixedLagSmoother``
instead, which marginalises variables older than ``lag`` steps so each step
costs the same however long the run. `finish` iterates to the batch solution
of everything added so far. Classical pose-graph iSAM2
(`jlaw_gtsam.slam.posegraph.solve_isam2`) and the iSAM2 block solver of
alternating run on it too.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import key_name
from jlaw_gtsam.core.values import subset, value_type

ESTIMATES = ("all", "new", "none")


class IncrementalSmoother:
    """iSAM2 (or its fixed-lag smoother) fed one step at a time; see the module docstring."""

    def __init__(self, relinearize_threshold: float = 0.01, relinearize_skip: int = 1, lag: float | None = None):
        if not relinearize_threshold >= 0 or not np.isfinite(relinearize_threshold):
            raise JlawError(f"relinearize_threshold must be a finite number >= 0, got {relinearize_threshold}")
        if int(relinearize_skip) < 1:
            raise JlawError(f"relinearize_skip must be >= 1, got {relinearize_skip}")
        self._threshold, self._skip = float(relinearize_threshold), int(relinearize_skip)
        self.lag = None if lag is None else float(lag)
        if self.lag is not None and self.lag <= 0:
            raise JlawError(f"lag must be positive, got {lag}")
        self._isam = self._make(self._threshold)
        self._known: set[int] = set()
        self._types: dict[int, str] = {}
        self._graph = gtsam.NonlinearFactorGraph()  # everything accepted so far, to rebuild after a failure
        self._inserted = gtsam.Values()  # every variable's initial value, likewise
        self._estimate = gtsam.Values()  # the last full estimate read back (may lag behind)
        self._stamps: dict[int, float] = {}
        self._dirty = False
        self.steps = 0
        self.step_seconds: list[float] = []

    def _params(self, threshold: float) -> gtsam.ISAM2Params:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(threshold)
        params.relinearizeSkip = self._skip
        return params

    def _make(self, threshold: float):
        params = self._params(threshold)
        return gtsam.ISAM2(params) if self.lag is None else gtsam.IncrementalFixedLagSmoother(self.lag, params)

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

    def step(
        self,
        new_factors: gtsam.NonlinearFactorGraph,
        new_values: gtsam.Values,
        time_stamp: float | None = None,
        *,
        estimate: str = "all",
    ) -> gtsam.Values:
        """Add one step's factors and variables; return the estimate.

        ``estimate``: ``"all"`` (every variable), ``"new"`` (only this step's
        new variables: the cheap choice online) or ``"none"`` (an empty
        Values). Checked before GTSAM sees anything, so a rejected step leaves
        the smoother as it was: every factor key must be known or new, and no
        new variable may already exist. A failure inside GTSAM's update (a
        network returning NaN, say) rolls the smoother back to the accepted steps.
        """
        if estimate not in ESTIMATES:
            raise JlawError(f"estimate must be one of {', '.join(ESTIMATES)}, got {estimate!r}")
        new_keys = self._check_step(new_factors, new_values)
        if self._dirty:
            self._rebuild()
        t0 = time.perf_counter()
        stamp = float(self.steps if time_stamp is None else time_stamp)
        try:
            if self.lag is None:
                self._isam.update(new_factors, new_values)
            else:
                self._isam.update(new_factors, new_values, {k: stamp for k in new_keys})
            out = self._read(new_keys, new_values) if estimate == "new" else None
        except Exception as exc:  # noqa: BLE001 - GTSAM or a learned factor failed mid-update
            # rebuilt from the accepted factors before the next use (not now: the cause, e.g. a network
            # returning NaN, may still be there)
            self._dirty = True
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise JlawError(f"iSAM2 update failed at step {self.steps} and was rolled back: {msg}") from None
        self.step_seconds.append(time.perf_counter() - t0)
        self._graph.push_back(new_factors)
        self._inserted.insert(new_values)
        self._known |= new_keys
        self._stamps.update({k: stamp for k in new_keys})
        if self.lag is not None:  # marginalised variables are no longer available to new factors
            self._known = set(self._isam.calculateEstimate().keys())
            self._graph = gtsam.NonlinearFactorGraph()
            self._graph.push_back(self._isam.getFactors())
        self.steps += 1
        if estimate == "all":
            self._estimate = self._isam.calculateEstimate()
            return self._estimate
        return out if out is not None else gtsam.Values()

    def _read(self, keys, like: gtsam.Values) -> gtsam.Values:
        """The estimates of ``keys`` (typed as in ``like``), one variable at a time."""
        out = gtsam.Values()
        for k in keys:
            kind = self._types.get(k) or self._types.setdefault(k, value_type(like, k))
            out.insert(k, getattr(self._isam, f"calculateEstimate{kind}")(k))
        return out

    def update(self, iterations: int = 1, relinearize_all: bool = False) -> None:
        """Extra iSAM2 updates with no new factors (``relinearize_all`` relinearizes every variable)."""
        if self._dirty:
            self._rebuild()
        for _ in range(int(iterations)):
            if relinearize_all and self.lag is None:
                self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None, None, None, True)
            else:
                self._isam.update()

    def estimate_of(self, key: int, like: gtsam.Values | None = None) -> object:
        """The current estimate of one variable, without reading back the others."""
        if key not in self._known:
            raise JlawError(f"no variable {key_name(key)} in the smoother")
        if self._dirty:
            self._rebuild()
        kind = self._types.get(key) or value_type(like if like is not None else self._inserted, key)
        return getattr(self._isam, f"calculateEstimate{kind}")(key)

    def _rebuild(self) -> None:
        """Restore the state before the failed step: a fresh solver over the accepted factors, started at the
        last estimate read back (and the initial values of the variables added since)."""
        start = gtsam.Values(self._inserted)
        if self.lag is not None:
            start = subset(start, [k for k in self._known if start.exists(k)])
        done = [k for k in self._estimate.keys() if start.exists(k)]
        if done:
            start.update(subset(self._estimate, done))
        self._isam = self._make(self._threshold)
        graph = gtsam.NonlinearFactorGraph()
        for i in range(self._graph.size()):
            if self._graph.at(i) is not None:
                graph.add(self._graph.at(i))
        if graph.size():
            if self.lag is None:
                self._isam.update(graph, start)
            else:
                self._isam.update(graph, start, {k: self._stamps.get(k, 0.0) for k in start.keys()})
        self._estimate = start
        self._dirty = False

    def estimate(self) -> gtsam.Values:
        """The current estimate (after a failed step: the estimate before it)."""
        return gtsam.Values(self._estimate) if self._dirty else self._isam.calculateEstimate()

    def marginal_covariance(self, key: int) -> np.ndarray:
        if self._dirty:
            self._rebuild()
        if key not in self._known:
            raise JlawError(f"no variable {key_name(key)} in the smoother")
        return np.asarray(self._isam.marginalCovariance(key))

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """Every factor the smoother holds (removed slots skipped)."""
        held = self._isam.getFactorsUnsafe() if self.lag is None else self._isam.getFactors()
        out = gtsam.NonlinearFactorGraph()
        for i in range(held.size()):
            if held.at(i) is not None:
                out.add(held.at(i))
        return out

    def finish(self, max_updates: int = 20, tolerance: float = 1e-10) -> gtsam.Values:
        """Iterate to the batch optimum of everything added so far, and return it.

        iSAM2 never relinearizes a variable whose update is below the
        relinearization threshold, so extra ``update()`` calls alone stop short
        of the optimum. Here the factors are re-solved by an iSAM2 with
        threshold 0 until the estimate stops moving; the smoother then restarts
        from that point with its own parameters, so later steps still work.
        (Fixed-lag mode returns its current estimate: marginalised variables
        cannot be revisited.)
        """
        if self.lag is not None:
            return self.estimate()
        if self._dirty:
            self._rebuild()
        factors = self.factors()
        exact = gtsam.ISAM2(self._params(0.0))
        exact.update(factors, self.estimate())
        prev = exact.calculateEstimate()
        for _ in range(int(max_updates)):
            exact.update()
            cur = exact.calculateEstimate()
            change = _max_change(prev, cur)
            prev = cur
            if change <= tolerance:
                break
        self._isam = gtsam.ISAM2(self._params(self._threshold))
        self._isam.update(factors, prev)
        self._estimate = prev
        return prev


def _max_change(a: gtsam.Values, b: gtsam.Values) -> float:
    delta = a.localCoordinates(b)
    return max((float(np.abs(delta.at(k)).max()) for k in b.keys()), default=0.0)
