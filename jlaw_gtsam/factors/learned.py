"""Learned factors: torch networks inside a GTSAM factor graph.

Each factor is a ``gtsam.CustomFactor`` whose residual and Jacobians torch
computes, so it drops into any ``NonlinearFactorGraph``, GTSAM optimizer or
``ISAM2``. Behind every factor sits a small record (keys, network, inputs,
noise model). ``jlaw_gtsam.optimize`` finds the records of all factors that
share one network and linearizes them in a single batched torch call; the
per-factor callback is the slow path that GTSAM's own optimizers use.

GTSAM does not check the Jacobians a Python factor hands it (a wrong shape is
garbage or a segfault), so every array is checked here first.

Residual conventions (unwhitened; GTSAM applies the noise model):
  transition  r = z_{t+1} - P(z_t, a_t)
  coupling    r = z_t - h(x_t)           (h of the 4x4 pose matrix)
  proprio     r = z_t - h(s_t)           (h of a recorded measurement, a constant)
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Callable, ClassVar

import gtsam
import numpy as np
import torch

from jlaw_gtsam.errors import JlawError
from jlaw_gtsam.factors.noise import check_noise_model
from jlaw_gtsam.keys import key_name
from jlaw_gtsam.lie import tangent_directions

# ---------------------------------------------------------------------------
# Reading inputs out of a gtsam.Values, with messages a user can act on.


def read_vector(values: gtsam.Values, key: int, dim: int) -> np.ndarray:
    if not values.exists(key):
        raise JlawError(f"no value for variable {key_name(key)} in the Values")
    try:
        v = values.atVector(key)
    except RuntimeError:
        raise JlawError(f"variable {key_name(key)} is not a vector") from None
    if v.shape != (dim,):
        raise JlawError(f"variable {key_name(key)} has dimension {v.shape[0]}, expected {dim}")
    return v


def read_pose_matrix(values: gtsam.Values, key: int) -> np.ndarray:
    if not values.exists(key):
        raise JlawError(f"no value for variable {key_name(key)} in the Values")
    try:
        return values.atPose3(key).matrix()
    except RuntimeError:
        raise JlawError(f"variable {key_name(key)} is not a gtsam.Pose3") from None


# ---------------------------------------------------------------------------
# Batched network evaluation with forward-mode Jacobians.


def _tensors(network):
    if isinstance(network, torch.nn.Module):
        yield from network.parameters()
        yield from network.buffers()


def network_dtype(network) -> torch.dtype:
    """Inputs are cast to the dtype of the network's parameters or buffers (float64 if it has none)."""
    for p in _tensors(network):
        if p.is_floating_point():
            return p.dtype
    return torch.float64


def network_device(network) -> torch.device:
    for p in _tensors(network):
        return p.device
    return torch.device("cpu")


def _call(fn, x, what, shapes):
    """Run a network; turn any failure inside it into a message naming the factor and input shapes."""
    try:
        return fn(x)
    except JlawError:
        raise
    except Exception as exc:  # noqa: BLE001 - the user's network failed on our inputs
        raise JlawError(f"{what} failed on inputs of shape {shapes}: {type(exc).__name__}: {exc}") from None


def _check_output(out, batch: int, dim: int, what: str) -> torch.Tensor:
    if not isinstance(out, torch.Tensor):
        raise JlawError(f"{what} returned {type(out).__name__}, expected a torch.Tensor of shape ({batch}, {dim})")
    if tuple(out.shape) != (batch, dim):
        raise JlawError(f"{what} returned shape {tuple(out.shape)}, expected ({batch}, {dim})")
    return out


def jvp_columns(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, directions: torch.Tensor):
    """fn(x) of shape (B, D) and its derivative along each of k directions, as (B, D, k).

    ``directions`` has shape (k, *x.shape). One batched forward-mode pass per
    direction, vectorised over directions with vmap; falls back to a loop,
    then to reverse mode, for networks that vmap or jvp cannot trace.
    """
    with torch.no_grad():
        out = fn(x)
    if not isinstance(out, torch.Tensor) or out.ndim != 2:
        return out, None  # the caller reports the bad shape
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch's own deprecation notices must not switch paths under -W error
        try:
            cols = torch.func.vmap(lambda v: torch.func.jvp(fn, (x,), (v,))[1])(directions)
        except Exception:  # noqa: BLE001 - not vmap-able; try slower exact paths
            try:
                cols = torch.stack([torch.func.jvp(fn, (x,), (v,))[1] for v in directions])
            except Exception:  # noqa: BLE001 - no forward-mode support
                cols = _reverse_columns(fn, x, directions)
    return out, cols.permute(1, 2, 0)  # (k, B, D) -> (B, D, k)


def _reverse_columns(fn, x, directions):
    xr = x.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        out = fn(xr)
        grads = []
        for d in range(out.shape[1]):
            (g,) = torch.autograd.grad(out[:, d].sum(), xr, retain_graph=d + 1 < out.shape[1])
            grads.append(g)
    g = torch.stack(grads)  # (D, B, *xshape)
    flat_g = g.reshape(g.shape[0], g.shape[1], -1)
    flat_v = directions.reshape(directions.shape[0], directions.shape[1], -1)
    return torch.einsum("dbn,kbn->kbd", flat_g, flat_v)


def _identity_directions(batch: int, dim: int, dtype, device) -> torch.Tensor:
    eye = torch.eye(dim, dtype=dtype, device=device)
    return eye[:, None, :].expand(dim, batch, dim)


def _to_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().to("cpu", torch.float64).numpy()


def predict_latents(network, z: np.ndarray, a: np.ndarray, jacobian: bool, what: str = "predictor"):
    """P(z, a) for a batch, and dP/dz as (B, D, D) when asked."""
    dtype, device = network_dtype(network), network_device(network)
    zt = torch.as_tensor(z, dtype=dtype, device=device)
    at = torch.as_tensor(a, dtype=dtype, device=device)
    batch, dim = zt.shape

    def fn(zz):
        return network(zz, at)

    shapes = f"z {tuple(zt.shape)}, a {tuple(at.shape)}"
    if jacobian:
        out, cols = _call(lambda x: jvp_columns(fn, x, _identity_directions(batch, dim, dtype, device)),
                          zt, what, shapes)
    else:
        with torch.no_grad():
            out, cols = _call(fn, zt, what, shapes), None
    _check_output(out, batch, dim, what)
    return _to_numpy(out), (None if cols is None else _to_numpy(cols))


def decode_poses(network, T: np.ndarray, dim: int, jacobian: bool, what: str = "decoder"):
    """h(T) for (B, 4, 4) pose matrices, and dh/dxi in GTSAM's tangent convention as (B, D, 6)."""
    dtype, device = network_dtype(network), network_device(network)
    Tt = torch.as_tensor(T, dtype=dtype, device=device)
    batch = Tt.shape[0]
    shapes = f"T {tuple(Tt.shape)}"
    if jacobian:
        out, cols = _call(lambda x: jvp_columns(network, x, tangent_directions(x)), Tt, what, shapes)
    else:
        with torch.no_grad():
            out, cols = _call(network, Tt, what, shapes), None
    _check_output(out, batch, dim, what)
    return _to_numpy(out), (None if cols is None else _to_numpy(cols))


def decode_measurements(network, s: np.ndarray, dim: int, what: str = "decoder") -> np.ndarray:
    """h(s) for a batch of recorded measurements (no Jacobian: s is data)."""
    dtype, device = network_dtype(network), network_device(network)
    st = torch.as_tensor(s, dtype=dtype, device=device)
    with torch.no_grad():
        out = _call(network, st, what, f"s {tuple(st.shape)}")
    _check_output(out, st.shape[0], dim, what)
    return _to_numpy(out)


# ---------------------------------------------------------------------------
# Records: what the batch engine needs to know about one learned factor.


@dataclass(eq=False)
class LearnedRecord:
    """Keys, network, constant inputs and noise model of one learned factor."""

    term: ClassVar[str] = "learned"
    noise_model: gtsam.noiseModel.Base
    dim: int

    @property
    def keys(self) -> tuple[int, ...]:  # pragma: no cover - overridden
        raise NotImplementedError

    def group_key(self) -> tuple:
        """Records with the same group key are linearized in one batched call."""
        raise NotImplementedError

    def describe(self) -> str:
        return f"{type(self).__name__}({', '.join(key_name(k) for k in self.keys)})"


@dataclass(eq=False)
class TransitionRecord(LearnedRecord):
    term: ClassVar[str] = "pred"
    network: torch.nn.Module = None
    key_z: int = 0
    key_z_next: int = 0
    action: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def keys(self):
        return (self.key_z, self.key_z_next)

    def group_key(self):
        return ("transition", id(self.network), self.dim, self.action.shape[0])


@dataclass(eq=False)
class CouplingRecord(LearnedRecord):
    """z - h(x); ``key_z`` None means z is the constant ``target`` (the pose block of alternating)."""

    term: ClassVar[str] = "couple"
    network: torch.nn.Module = None
    key_pose: int = 0
    key_z: int | None = None
    target: np.ndarray | None = None

    @property
    def keys(self):
        return (self.key_pose,) if self.key_z is None else (self.key_pose, self.key_z)

    def group_key(self):
        return ("coupling", id(self.network), self.dim, self.key_z is None)


@dataclass(eq=False)
class LatentTargetRecord(LearnedRecord):
    """z - target with a constant target from a network (proprioception coupling)."""

    term: ClassVar[str] = "couple"
    key_z: int = 0
    target: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def keys(self):
        return (self.key_z,)

    def group_key(self):
        return ("latent_target", self.dim)


# ---------------------------------------------------------------------------
# Batched residuals and Jacobians for a list of records of one group.


def evaluate_records(records: list[LearnedRecord], values: gtsam.Values, jacobians: bool):
    """Unwhitened residuals (B, D) and per-key Jacobian stacks [(B, D, n_i)] for one group."""
    first = records[0]
    dim = first.dim
    if isinstance(first, TransitionRecord):
        z = np.stack([read_vector(values, r.key_z, dim) for r in records])
        zn = np.stack([read_vector(values, r.key_z_next, dim) for r in records])
        a = np.stack([r.action for r in records])
        pred, J = predict_latents(first.network, z, a, jacobians, _what(records, "predictor"))
        res = zn - pred
        jac = None if J is None else [-J, _eye_stack(len(records), dim)]
    elif isinstance(first, CouplingRecord):
        T = np.stack([read_pose_matrix(values, r.key_pose) for r in records])
        dec, J = decode_poses(first.network, T, dim, jacobians, _what(records, "decoder"))
        if first.key_z is None:
            z = np.stack([r.target for r in records])
            jac = None if J is None else [-J]
        else:
            z = np.stack([read_vector(values, r.key_z, dim) for r in records])
            jac = None if J is None else [-J, _eye_stack(len(records), dim)]
        res = z - dec
    elif isinstance(first, LatentTargetRecord):
        z = np.stack([read_vector(values, r.key_z, dim) for r in records])
        res = z - np.stack([r.target for r in records])
        jac = [_eye_stack(len(records), dim)] if jacobians else None
    else:  # pragma: no cover
        raise TypeError(type(first))
    _check_finite(res, records, "residual")
    if jac is not None:
        for J in jac:
            _check_finite(J, records, "Jacobian")
    return res, jac


def _what(records, role):
    if len(records) == 1:
        return f"{role} of {records[0].describe()}"
    return f"{role} (batch of {len(records)} factors)"


def _eye_stack(batch, dim):
    return np.broadcast_to(np.eye(dim), (batch, dim, dim))


def _check_finite(arr: np.ndarray, records, what: str):
    if not np.all(np.isfinite(arr)):
        bad = np.unique(np.nonzero(~np.isfinite(arr.reshape(arr.shape[0], -1)))[0])
        names = ", ".join(records[i].describe() for i in bad[:5])
        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise JlawError(f"non-finite {what} (NaN or Inf) in {names}{more}; check the network and its inputs")


# ---------------------------------------------------------------------------
# The factors themselves, and how the batch engine finds their records.

_PROBE = gtsam.Values()  # a sentinel: a callback receiving it reports its record
_probe_slot: list[LearnedRecord] = []


def _make_callback(record: LearnedRecord):
    def callback(this, values, H):
        if values is _PROBE:
            _probe_slot.append(record)
            return np.zeros(record.dim)
        res, jac = evaluate_records([record], values, H is not None)
        if H is not None:
            for i, J in enumerate(jac):
                Ji = np.ascontiguousarray(J[0], dtype=np.float64)
                expected_cols = 6 if _is_pose_slot(record, i) else record.dim
                if Ji.shape != (record.dim, expected_cols):  # never hand GTSAM a wrong shape
                    raise JlawError(f"{record.describe()}: Jacobian {i} has shape {Ji.shape}, "
                                    f"expected ({record.dim}, {expected_cols})")
                H[i] = Ji
        return np.ascontiguousarray(res[0], dtype=np.float64)

    return callback


def _is_pose_slot(record, i):
    return isinstance(record, CouplingRecord) and i == 0


def record_of(factor) -> LearnedRecord | None:
    """The record behind a factor built by this module, or None for any other factor."""
    if not isinstance(factor, gtsam.CustomFactor):
        return None
    _probe_slot.clear()
    try:
        factor.unwhitenedError(_PROBE)
    except Exception:  # noqa: BLE001 - someone else's CustomFactor, evaluated on empty Values
        return None
    finally:
        rec = _probe_slot[0] if _probe_slot else None
        _probe_slot.clear()
    return rec


class _LearnedFactor(gtsam.CustomFactor):
    def __init__(self, record: LearnedRecord):
        check_noise_model(record.noise_model, record.dim, record.describe())
        super().__init__(record.noise_model, list(record.keys), _make_callback(record))
        self.record = record

    def __repr__(self):
        return self.record.describe()


def _check_key(key, what):
    if isinstance(key, bool) or not isinstance(key, (int, np.integer)):
        raise JlawError(f"{what} must be an integer gtsam key (e.g. Z(3)), got {key!r}")
    return int(key)


def _check_vector(v, what, dim=None) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise JlawError(f"{what} must be a numeric vector") from None
    if arr.ndim != 1:
        raise JlawError(f"{what} must be 1-D, got shape {arr.shape}")
    if dim is not None and arr.shape[0] != dim:
        raise JlawError(f"{what} has length {arr.shape[0]}, expected {dim}")
    if not np.all(np.isfinite(arr)):
        raise JlawError(f"{what} contains NaN or Inf")
    return arr


def _check_module(network, what):
    if not isinstance(network, torch.nn.Module) and not callable(network):
        raise JlawError(f"{what} must be a torch.nn.Module (or callable), got {type(network).__name__}")
    if isinstance(network, torch.nn.Module) and network.training:
        network.eval()  # frozen at inference: dropout / batch-norm must not make factors random or coupled
    return network


class TransitionFactor(_LearnedFactor):
    """Action-conditioned prediction: ``z_{t+1} - P(z_t, a_t)``.

    ``predictor(z, a)`` takes z of shape (B, D) and a of shape (B, A) and
    returns (B, D); D is the noise model's dimension.
    """

    def __init__(self, predictor, key_z, key_z_next, action, noise_model):
        check_noise_model(noise_model, None, "TransitionFactor")
        super().__init__(TransitionRecord(
            noise_model=noise_model, dim=int(noise_model.dim()),
            network=_check_module(predictor, "predictor"),
            key_z=_check_key(key_z, "key_z"), key_z_next=_check_key(key_z_next, "key_z_next"),
            action=_check_vector(action, "action")))


class CouplingFactor(_LearnedFactor):
    """Pose-to-latent coupling: ``z_t - h(x_t)``.

    ``decoder(T)`` takes (B, 4, 4) homogeneous pose matrices (in the decoder's
    parameter dtype; float64 recommended) and returns (B, D). The pose Jacobian
    is taken in GTSAM's tangent convention, so it is exact for GTSAM's solvers.
    Pass ``target`` instead of ``key_z`` to couple the pose to a fixed latent.
    """

    def __init__(self, decoder, key_pose, key_z, noise_model, target=None):
        check_noise_model(noise_model, None, "CouplingFactor")
        dim = int(noise_model.dim())
        if (key_z is None) == (target is None):
            raise JlawError("CouplingFactor needs exactly one of key_z and target")
        super().__init__(CouplingRecord(
            noise_model=noise_model, dim=dim, network=_check_module(decoder, "decoder"),
            key_pose=_check_key(key_pose, "key_pose"),
            key_z=None if key_z is None else _check_key(key_z, "key_z"),
            target=None if target is None else _check_vector(target, "target", dim)))


class ProprioCouplingFactor(_LearnedFactor):
    """Measurement coupling for a recorded measurement s_t: ``z_t - h(s_t)``.

    ``h(s_t)`` is evaluated once at construction (s_t is data, not a variable).
    Use `proprio_coupling_factors` to evaluate a whole sequence in one batch.
    """

    def __init__(self, decoder, key_z, measurement, noise_model, *, target=None):
        check_noise_model(noise_model, None, "ProprioCouplingFactor")
        dim = int(noise_model.dim())
        if target is None:
            s = _check_vector(measurement, "measurement")
            target = decode_measurements(_check_module(decoder, "decoder"), s[None], dim)[0]
        super().__init__(LatentTargetRecord(
            noise_model=noise_model, dim=dim, key_z=_check_key(key_z, "key_z"),
            target=_check_vector(target, "decoded target", dim)))


def proprio_coupling_factors(decoder, keys, measurements, noise_model) -> list[ProprioCouplingFactor]:
    """One `ProprioCouplingFactor` per row of ``measurements`` (T, S), decoded in one batch."""
    S = np.asarray(measurements, dtype=np.float64)
    if S.ndim != 2 or S.shape[0] != len(keys):
        raise JlawError(f"measurements must have shape ({len(keys)}, S), got {S.shape}")
    if not np.all(np.isfinite(S)):
        rows = np.nonzero(~np.isfinite(S).all(axis=1))[0]
        raise JlawError(f"measurements contain NaN or Inf at rows {rows[:5].tolist()}")
    check_noise_model(noise_model, None, "ProprioCouplingFactor")
    targets = decode_measurements(_check_module(decoder, "decoder"), S, int(noise_model.dim()))
    _check_finite(targets, [LatentTargetRecord(noise_model, noise_model.dim(), k) for k in keys], "decoded target")
    return [ProprioCouplingFactor(decoder, k, None, noise_model, target=t) for k, t in zip(keys, targets)]
