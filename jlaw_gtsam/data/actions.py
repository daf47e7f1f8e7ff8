"""Action conventions of PushT recordings, their exact conversion, and action statistics.

Two conventions exist for the same PushT control (a PD-controlled agent
driven towards a target point):

- ``absolute`` (gym-pusht, `jlaw record pusht`): the action is the target
  xy itself, in [0, 512]^2;
- ``relative`` (stable-worldmodel's ``swm/PushT-v1``, `jlaw record pusht
  --relative-actions`): the action is the move from the agent,
  ``target = agent_xy + scale * action`` with ``scale`` 100, so actions lie
  in about [-1, 1].

A recording names its convention in the file attributes ``action_convention``
(and ``action_scale`` for relative actions); stable-worldmodel writes no
attributes, so for other files it is inferred from the values
(``recording_convention``). A jlaw checkpoint keeps the convention of its
training recording in its meta; older ones and LeWM checkpoints without it are
judged from their action statistics (``model_convention``). Converting
between the two needs the agent's xy on the same row (``state`` or
``proprio`` columns 0 and 1, as both recorders write them) and is exact up to
float32 rounding (``convert_actions``): both recorders store on each row the
action applied at that row's state.

``fit_action_stats`` is LeWM's action normaliser (a per-dimension z-score of
the raw action column, ddof 0, tiled ``frameskip`` times for the predictor's
concatenated inputs); ``stats_warnings`` tells when actions lie far outside a
model's statistics.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jlaw_gtsam.core.errors import JlawError

ABSOLUTE, RELATIVE, UNKNOWN = "absolute", "relative", "unknown"
CONVENTIONS = (ABSOLUTE, RELATIVE)
#: stable-worldmodel's PushT: ``target = agent.position + action * 100``
SWM_PUSHT_SCALE = 100.0
ARENA = 512.0
#: a model's action statistics are far from a recording's actions when, after z-scoring with them, the median
#: |z| exceeds this, or the spread of z of some dimension is outside ``SPREAD_RANGE`` (training data: about 1)
MEDIAN_Z_LIMIT = 3.0
SPREAD_RANGE = (0.1, 10.0)
MIN_ROWS_FOR_SPREAD = 20


@dataclass(frozen=True)
class ActionConvention:
    """A convention (``absolute`` / ``relative`` / ``unknown``), its scale (relative only) and where it came from."""

    name: str
    scale: float | None = None
    source: str = "attribute"

    def describe(self) -> str:
        if self.name == RELATIVE:
            what = f"relative actions (target = agent xy + {self.scale:g} x action; {self.source})"
        elif self.name == ABSOLUTE:
            what = f"absolute target actions ({self.source})"
        else:
            what = f"actions of an unknown convention ({self.source})"
        return what


def _finite_rows(actions: np.ndarray) -> np.ndarray:
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2:
        raise JlawError(f"actions must be (N, A), got shape {a.shape}")
    return a[np.isfinite(a).all(axis=1)]


def infer_convention(actions) -> ActionConvention:
    """The convention the values suggest: ``relative`` if every finite |a| <= 1, ``absolute`` if they lie in
    [0, 512] (PushT's arena), else ``unknown``."""
    a = _finite_rows(actions)
    if not len(a):
        return ActionConvention(UNKNOWN, None, "no finite actions")
    lo, hi = float(a.min()), float(a.max())
    if max(abs(lo), abs(hi)) <= 1.0:
        return ActionConvention(
            RELATIVE, SWM_PUSHT_SCALE, f"inferred (every |action| <= 1; scale {SWM_PUSHT_SCALE:g} as swm's PushT)"
        )
    if lo >= 0.0 and hi <= ARENA:
        return ActionConvention(ABSOLUTE, None, f"inferred (actions in [{lo:.3g}, {hi:.3g}])")
    return ActionConvention(UNKNOWN, None, f"inferred (actions in [{lo:.3g}, {hi:.3g}])")


def _from_attrs(attrs, where: str) -> ActionConvention | None:
    name = attrs.get("action_convention")
    if name is None:
        return None
    name = str(name)
    if name not in CONVENTIONS:
        raise JlawError(f"{where}: action_convention is {name!r}; known: {', '.join(CONVENTIONS)}")
    scale = None
    if name == RELATIVE:
        scale = attrs.get("action_scale", SWM_PUSHT_SCALE)
        try:
            scale = float(scale)
        except (TypeError, ValueError):
            raise JlawError(f"{where}: action_scale must be a number, got {scale!r}") from None
        if not np.isfinite(scale) or scale <= 0:
            raise JlawError(f"{where}: action_scale must be positive, got {scale}")
    return ActionConvention(name, scale, f"from the {where.split(': ')[-1]}")


def recording_convention(rec) -> ActionConvention:
    """The convention of an open ``Recording``: its ``action_convention`` attribute, else inferred from the values."""
    found = _from_attrs(rec.attrs, "file attribute")
    if found is not None:
        return ActionConvention(found.name, found.scale, "from the file attribute action_convention")
    return infer_convention(rec.column("action"))


def common_convention(conventions) -> ActionConvention:
    """The one convention (name and scale) shared by several recordings; where each was read from may differ."""
    conventions = list(conventions)
    if not conventions:
        raise JlawError("no recordings to take an action convention from")
    if len({(c.name, c.scale) for c in conventions}) > 1:
        names = sorted({c.describe() for c in conventions})
        raise JlawError(f"the recordings use different action conventions: {names}")
    return conventions[0]


def contradiction(rec, convention: ActionConvention) -> str | None:
    """A sentence when a recording's stated convention disagrees with its values, else None."""
    if not convention.source.startswith("from the file"):
        return None
    seen = infer_convention(rec.column("action"))
    if seen.name != UNKNOWN and seen.name != convention.name:
        return f"{rec.path} says action_convention = {convention.name} but its actions look {seen.name} ({seen.source})"
    return None


def model_convention(meta, action_mean, action_std) -> ActionConvention:
    """A model's convention: ``meta["action_convention"]`` (and ``action_scale``) when given, else judged from
    its action statistics (std above 10: absolute; |mean| and std at most 1: relative; none: unknown)."""
    found = _from_attrs(meta or {}, "checkpoint meta")
    if found is not None:
        return found
    if action_mean is None or action_std is None:
        return ActionConvention(UNKNOWN, None, "no action statistics")
    m, s = np.asarray(action_mean, float), np.asarray(action_std, float)
    if np.all(m == 0) and np.all(s == 1):
        return ActionConvention(UNKNOWN, None, "no action statistics (identity)")
    if float(s.mean()) > 10:
        return ActionConvention(ABSOLUTE, None, f"judged from its action statistics: std {s.mean():.3g}")
    if float(np.abs(m).max()) <= 1 and float(s.max()) <= 1:
        return ActionConvention(RELATIVE, SWM_PUSHT_SCALE, f"judged from its action statistics: std {s.mean():.3g}")
    return ActionConvention(UNKNOWN, None, "its action statistics fit neither convention")


def convention_meta(convention: ActionConvention) -> dict:
    """The checkpoint meta keys of a convention: ``action_convention`` (and ``action_scale``); none if unknown."""
    if convention.name == UNKNOWN:
        return {}
    out = {"action_convention": convention.name}
    if convention.name == RELATIVE:
        out["action_scale"] = float(convention.scale)
    return out


def agent_xy(episode: dict, where: str) -> np.ndarray:
    """(T, 2) agent xy of an episode's rows from its ``state`` (or ``proprio``) columns 0 and 1."""
    for name in ("state", "proprio"):
        if name in episode:
            col = np.asarray(episode[name], dtype=np.float64)
            if col.ndim == 2 and col.shape[1] >= 2:
                return col[:, :2]
    raise JlawError(f"{where}: converting actions needs the agent's xy (a state or proprio column)")


def convert_actions(actions, agent, to: ActionConvention | str, scale: float) -> np.ndarray:
    """Actions in the other convention: absolute = agent xy + scale x relative (and back); (T, 2) each."""
    a = np.asarray(actions, dtype=np.float64)
    agent = np.asarray(agent, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or agent.shape != a.shape:
        raise JlawError(f"converting actions needs (T, 2) actions and agent xy, got {a.shape} and {agent.shape}")
    to = to.name if isinstance(to, ActionConvention) else str(to)
    if to == ABSOLUTE:
        return agent + float(scale) * a
    if to == RELATIVE:
        return (a - agent) / float(scale)
    raise JlawError(f"cannot convert actions to {to!r}; known: {', '.join(CONVENTIONS)}")


# --------------------------------------------------------------------------- statistics


def fit_action_stats(actions, frameskip: int) -> tuple[np.ndarray, np.ndarray]:
    """LeWM's action normaliser: per-dimension mean / std (ddof 0) of the finite rows, tiled ``frameskip``
    times; a constant dimension gets std 1e-8 as stable-worldmodel's ZScoreScaler clamps it."""
    a = _finite_rows(actions)
    if not len(a):
        raise JlawError("no finite actions to compute action statistics from")
    mean, std = a.mean(axis=0), np.maximum(a.std(axis=0), 1e-8)
    return np.tile(mean, int(frameskip)), np.tile(std, int(frameskip))


def parse_action_stats(spec) -> str | tuple[np.ndarray, np.ndarray]:
    """``auto``, a JSON file (``{"action_mean": [...], "action_std": [...]}`` or ``mean`` / ``std``), or
    ``M1,M2:S1,S2``; returns "auto" or (mean, std)."""
    spec = str(spec).strip()
    if spec == "auto":
        return "auto"
    path = Path(spec)
    if path.suffix == ".json" or path.is_file():
        if not path.is_file():
            raise JlawError(f"--action-stats: no file {path}")
        try:
            d = json.loads(path.read_text())
        except (ValueError, OSError, UnicodeDecodeError) as exc:
            raise JlawError(f"--action-stats: {path} is not readable JSON: {exc}") from None
        if not isinstance(d, dict):
            raise JlawError(f"--action-stats: {path} must hold a JSON object")
        mean, std = d.get("action_mean", d.get("mean")), d.get("action_std", d.get("std"))
        if mean is None or std is None:
            raise JlawError(f"--action-stats: {path} needs action_mean and action_std (or mean and std)")
    else:
        m, sep, s = spec.partition(":")
        if not sep:
            raise JlawError(f"--action-stats must be auto, FILE.json or M1,M2:S1,S2; got {spec!r}")
        try:
            mean, std = [float(x) for x in m.split(",")], [float(x) for x in s.split(",")]
        except ValueError:
            raise JlawError(f"--action-stats must be auto, FILE.json or M1,M2:S1,S2; got {spec!r}") from None
    try:
        mean, std = np.asarray(mean, dtype=np.float64).reshape(-1), np.asarray(std, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise JlawError("--action-stats: the mean and std must be lists of numbers") from None
    if mean.shape != std.shape or not len(mean):
        raise JlawError(f"--action-stats: {len(mean)} means but {len(std)} standard deviations")
    if not (np.isfinite(mean).all() and np.isfinite(std).all()) or (std <= 0).any():
        raise JlawError("--action-stats: the means must be finite and the standard deviations positive")
    return mean, std


def expand_stats(mean, std, frameskip: int, action_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Statistics of the raw action (tiled ``frameskip`` times) or of the predictor's whole input, as given."""
    mean, std = np.asarray(mean, float).reshape(-1), np.asarray(std, float).reshape(-1)
    if len(mean) == action_dim:
        return mean, std
    if len(mean) * int(frameskip) == action_dim:
        return np.tile(mean, int(frameskip)), np.tile(std, int(frameskip))
    raise JlawError(
        f"--action-stats gives {len(mean)} values; the predictor takes {action_dim} inputs "
        f"({frameskip} steps x {action_dim // max(int(frameskip), 1)}): give {action_dim // max(int(frameskip), 1)} "
        f"or {action_dim}"
    )


def stats_warnings(actions, mean, std) -> str | None:
    """A sentence when actions lie far outside a model's statistics (mean / std of the predictor's input, tiled
    per raw step): median |z| above 3, or a per-dimension spread of z outside [0.1, 10]; else None."""
    a = _finite_rows(actions)
    if not len(a):
        return None
    A = a.shape[1]
    mean, std = np.asarray(mean, float).reshape(-1), np.asarray(std, float).reshape(-1)
    if len(mean) % A:
        return None
    m, s = mean.reshape(-1, A).mean(axis=0), std.reshape(-1, A).mean(axis=0)
    z = (a - m) / s
    med = float(np.median(np.abs(z)))
    spread = z.std(axis=0)
    bad_spread = len(a) >= MIN_ROWS_FOR_SPREAD and bool(((spread < SPREAD_RANGE[0]) | (spread > SPREAD_RANGE[1])).any())
    if med <= MEDIAN_Z_LIMIT and not bad_spread:
        return None
    spread_s = "/".join(f"{v:.3g}" for v in spread)
    return (
        f"z-scored with the checkpoint's action statistics, the actions have median |z| {med:.3g} and spread "
        f"{spread_s} (training data: about 0.7 and 1)"
    )


__all__ = [
    "ABSOLUTE",
    "RELATIVE",
    "UNKNOWN",
    "SWM_PUSHT_SCALE",
    "ActionConvention",
    "infer_convention",
    "recording_convention",
    "common_convention",
    "contradiction",
    "model_convention",
    "convention_meta",
    "agent_xy",
    "convert_actions",
    "fit_action_stats",
    "parse_action_stats",
    "expand_stats",
    "stats_warnings",
]
