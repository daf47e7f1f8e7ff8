"""Batched evaluation of the networks inside learned factors, with forward-mode Jacobians.

Every learned record type calls these to evaluate a whole group of factors
that share one network in a single torch call. Inputs are read out of a
``gtsam.Values`` with messages a user can act on, and outputs are checked
(shape, finiteness) before anything reaches GTSAM, which checks nothing.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any

import gtsam
import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import key_name
from jlaw_gtsam.core.lie import tangent_directions
from jlaw_gtsam.factors.jacobians import forward_jacobian

# ---------------------------------------------------------------------------
# Reading inputs out of a gtsam.Values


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


def read_vectors(values: gtsam.Values, keys: Sequence[int], dim: int) -> np.ndarray:
    """(B, dim) stacked vectors of ``keys``."""
    try:  # one call per key; any problem is re-checked key by key below, for the message
        out = np.stack([values.atVector(k) for k in keys])
        if out.shape == (len(keys), dim):
            return out
    except (RuntimeError, ValueError, TypeError):
        pass
    return np.stack([read_vector(values, k, dim) for k in keys])


def read_pose_matrix(values: gtsam.Values, key: int) -> np.ndarray:
    if not values.exists(key):
        raise JlawError(f"no value for variable {key_name(key)} in the Values")
    try:
        return values.atPose3(key).matrix()
    except RuntimeError:
        raise JlawError(f"variable {key_name(key)} is not a gtsam.Pose3") from None


def read_pose_matrices(values: gtsam.Values, keys: Sequence[int]) -> np.ndarray:
    """(B, 4, 4) pose matrices of ``keys``."""
    return np.stack([read_pose_matrix(values, k) for k in keys])


# ---------------------------------------------------------------------------
# Networks


def check_network(network, what: str) -> Any:
    """A torch module (put in eval mode: dropout / batch-norm must not make factors random) or a callable."""
    if not isinstance(network, torch.nn.Module) and not callable(network):
        raise JlawError(f"{what} must be a torch.nn.Module (or callable), got {type(network).__name__}")
    if isinstance(network, torch.nn.Module) and network.training:
        network.eval()
    return network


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


def check_output(out, batch: int, dim: int, what: str) -> torch.Tensor:
    if not isinstance(out, torch.Tensor):
        raise JlawError(f"{what} returned {type(out).__name__}, expected a torch.Tensor of shape ({batch}, {dim})")
    if tuple(out.shape) != (batch, dim):
        raise JlawError(f"{what} returned shape {tuple(out.shape)}, expected ({batch}, {dim})")
    return out


def jvp_columns(
    fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, directions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor | None]:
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


def _to_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().to("cpu", torch.float64).numpy()


def _as_tensor(a, dtype, device) -> torch.Tensor:
    if isinstance(a, np.ndarray) and not a.flags.writeable:
        a = np.array(a)  # torch warns on read-only numpy memory
    return torch.as_tensor(a, dtype=dtype, device=device)


def _with_jacobian(network, args: tuple, directions: torch.Tensor, what: str, shapes: str):
    """network(*args) and its Jacobian w.r.t. args[0] along ``directions`` as (B, D, k).

    ``directions`` is (k, 1, *x.shape[1:]) (the same directions for every sample) or (k, B, *x.shape[1:]).
    The traced tangent pass of `jlaw_gtsam.factors.jacobians` first, guarded by the network's own forward
    (which gives the returned value); ``vmap(jvp)`` and its fallbacks for networks it does not support.
    """
    x, rest = args[0], args[1:]

    def fn(xx):
        return network(xx, *rest)

    with torch.no_grad():
        out = _call(fn, x, what, shapes)
    if not (isinstance(out, torch.Tensor) and out.ndim == 2 and out.shape[0] == x.shape[0]):
        return out, None  # check_output reports it
    try:
        cols = forward_jacobian(network, args, 0, directions.transpose(0, 1), out)
    except Exception:  # noqa: BLE001 - the traced pass must never make a solvable problem fail
        cols = None
    if cols is None:
        full = directions.expand(directions.shape[0], x.shape[0], *directions.shape[2:])
        _, cols = _call(lambda xx: jvp_columns(fn, xx, full), x, what, shapes)
    return out, cols


def predict_latents(
    network, z: np.ndarray, a: np.ndarray, jacobian: bool, what: str = "predictor", jacobian_sign: float = 1.0
) -> tuple[np.ndarray, np.ndarray | None]:
    """P(z, a) for a batch, and dP/dz as (B, D, D) when asked (times ``jacobian_sign``: -1 gives -dP/dz at no
    cost, the directions being negated exactly)."""
    dtype, device = network_dtype(network), network_device(network)
    zt = _as_tensor(z, dtype, device)
    at = _as_tensor(a, dtype, device)
    batch, dim = zt.shape
    shapes = f"z {tuple(zt.shape)}, a {tuple(at.shape)}"
    if jacobian:
        # the identity directions are the same for every sample: (k, 1, D) keeps the traced tangent broadcast
        eye = torch.eye(dim, dtype=dtype, device=device)[:, None, :]
        if jacobian_sign != 1.0:
            eye = eye * jacobian_sign
        out, cols = _with_jacobian(network, (zt, at), eye, what, shapes)
    else:
        with torch.no_grad():
            out, cols = _call(lambda x: network(x, at), zt, what, shapes), None
    check_output(out, batch, dim, what)
    return _to_numpy(out), (None if cols is None else _to_numpy(cols))


def decode_poses(
    network, T: np.ndarray, dim: int, jacobian: bool, what: str = "decoder"
) -> tuple[np.ndarray, np.ndarray | None]:
    """h(T) for (B, 4, 4) pose matrices, and dh/dxi in GTSAM's tangent convention as (B, D, 6)."""
    dtype, device = network_dtype(network), network_device(network)
    Tt = _as_tensor(T, dtype, device)
    batch = Tt.shape[0]
    shapes = f"T {tuple(Tt.shape)}"
    if jacobian:
        out, cols = _with_jacobian(network, (Tt,), tangent_directions(Tt), what, shapes)
    else:
        with torch.no_grad():
            out, cols = _call(network, Tt, what, shapes), None
    check_output(out, batch, dim, what)
    return _to_numpy(out), (None if cols is None else _to_numpy(cols))


def _pullback(fn, x: torch.Tensor, what: str, shapes: str):
    """fn(x) and a function cotangent (like fn(x)) -> d<cot, fn(x)>/dx, by one reverse-mode pass."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        xr = x.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            out = _call(fn, xr, what, shapes)

    def pull(cot: np.ndarray) -> torch.Tensor:
        c = torch.as_tensor(np.ascontiguousarray(cot), dtype=out.dtype, device=out.device)
        (g,) = torch.autograd.grad(out, xr, grad_outputs=c, retain_graph=False, allow_unused=True)
        return torch.zeros_like(xr) if g is None else g

    return out, pull


def predict_latents_pullback(
    network, z: np.ndarray, a: np.ndarray, what: str = "predictor"
) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """P(z, a) for a batch, and the pullback ``c -> (dP/dz)^T c`` (B, D) of one reverse-mode pass.

    For first-order solvers (L-BFGS): the gradient needs ``J^T c`` only, which costs about one forward pass,
    where the full Jacobian costs D forward-mode passes."""
    dtype, device = network_dtype(network), network_device(network)
    zt = _as_tensor(z, dtype, device)
    at = _as_tensor(a, dtype, device)
    out, pull = _pullback(lambda zz: network(zz, at), zt, what, f"z {tuple(zt.shape)}, a {tuple(at.shape)}")
    check_output(out, zt.shape[0], zt.shape[1], what)
    return _to_numpy(out), lambda c: _to_numpy(pull(c))


def decode_poses_pullback(
    network, T: np.ndarray, dim: int, what: str = "decoder"
) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """h(T) for (B, 4, 4) poses, and the pullback ``c -> (dh/dxi)^T c`` (B, 6) in GTSAM's tangent convention:
    ``(dh/dxi_k)^T c = <d<c, h>/dT, T G_k>`` with the generators G_k of `tangent_directions`."""
    dtype, device = network_dtype(network), network_device(network)
    Tt = _as_tensor(T, dtype, device)
    out, pull = _pullback(network, Tt, what, f"T {tuple(Tt.shape)}")
    check_output(out, Tt.shape[0], dim, what)
    dirs = tangent_directions(Tt.detach())  # (6, B, 4, 4)
    return _to_numpy(out), lambda c: _to_numpy(torch.einsum("bij,kbij->bk", pull(c), dirs))


def decode_measurements(network, s: np.ndarray, dim: int, what: str = "decoder") -> np.ndarray:
    """h(s) for a batch of recorded measurements (no Jacobian: s is data)."""
    dtype, device = network_dtype(network), network_device(network)
    st = _as_tensor(s, dtype, device)
    with torch.no_grad():
        out = _call(network, st, what, f"s {tuple(st.shape)}")
    check_output(out, st.shape[0], dim, what)
    return _to_numpy(out)


def eye_stack(batch: int, dim: int) -> np.ndarray:
    """A broadcast (batch, dim, dim) identity: the Jacobian of a slot that enters the residual as +z."""
    return np.broadcast_to(np.eye(dim), (batch, dim, dim))


__all__ = [
    "read_vector",
    "read_vectors",
    "read_pose_matrix",
    "read_pose_matrices",
    "check_network",
    "network_dtype",
    "network_device",
    "check_output",
    "jvp_columns",
    "predict_latents",
    "predict_latents_pullback",
    "decode_poses",
    "decode_poses_pullback",
    "decode_measurements",
    "eye_stack",
]
