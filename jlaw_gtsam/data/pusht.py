"""PushT recordings with real physics (gym-pusht), a scripted pushing policy, and a revisit finder.

The environment is ``gym_pusht/PushT-v0`` (pymunk physics, 10 Hz control,
PD-controlled agent). Actions are absolute target positions of the agent in
[0, 512]^2; ``relative_actions=True`` records them as stable-worldmodel's
PushT does, ``(target - agent_xy) / 100`` (not clipped; see
`jlaw_gtsam.data.actions`), and the file attribute ``action_convention`` says
which. Each recorded row ``t`` holds the observation before action
``t`` and that action, as in stable-worldmodel:

- ``pixels``  (96 x 96 RGB by default, uint8),
- ``action``  (2,) float32 target xy,
- ``proprio`` agent x, y, vx, vy,
- ``state``   agent x, y, block x, y, block angle in [0, 2 pi), agent vx, vy,

read from the environment's ``info`` (``pos_agent``, ``vel_agent``,
``block_pose``). The block position is the T's body origin (the middle of the
top edge of its bar), the same point the environment's state observation reports.

The scripted policy (``ScriptedPusher``) cycles through waypoint routes:
it pushes the block from one side, orbits it one to two laps (the block
rests meanwhile, so the agent comes back to where it was a lap earlier),
pushes it back the way it came and orbits again, so that both the agent and
the block return near earlier states: revisits that `jlaw_gtsam.data.revisits.find_state_revisits`
finds from the state column. A block too close to a wall for a clean orbit is
first pushed towards the middle.

Pure numpy / gymnasium: nothing here knows of GTSAM.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from jlaw_gtsam.core.errors import JlawError

ENV_ID = "gym_pusht/PushT-v0"
FPS = 10
ARENA = 512.0
OBS_TYPES = ("pixels_agent_pos", "state")
#: the T's farthest point from its centre of gravity, and the agent's radius (gym-pusht geometry)
BLOCK_REACH = 76.5
AGENT_RADIUS = 15.0
_COG_LOCAL = 45.0  # the centre of gravity lies 45 units from the body origin along the stem
_MARGIN = 25.0  # keep targets this far inside the walls


# --------------------------------------------------------------------------- environment


def make_env(obs_type: str = "pixels_agent_pos", image_size: int = 96, max_episode_steps: int = 10_000) -> Any:
    """A ``gym_pusht/PushT-v0`` environment rendering ``image_size`` x ``image_size`` RGB observations."""
    if obs_type not in OBS_TYPES:
        raise JlawError(f"obs_type must be one of {', '.join(OBS_TYPES)}, got {obs_type!r}")
    import gym_pusht  # noqa: F401  (registers the environment)
    import gymnasium as gym

    return gym.make(
        ENV_ID,
        obs_type=obs_type,
        render_mode="rgb_array",
        observation_width=int(image_size),
        observation_height=int(image_size),
        max_episode_steps=int(max_episode_steps),
    )


def state_from_info(info: dict) -> np.ndarray:
    """(7,) agent x, y, block x, y, block angle in [0, 2 pi), agent vx, vy from a gym-pusht ``info``."""
    agent = np.asarray(info["pos_agent"], dtype=np.float64)
    block = np.asarray(info["block_pose"], dtype=np.float64)
    vel = np.asarray(info["vel_agent"], dtype=np.float64)
    return np.array([agent[0], agent[1], block[0], block[1], block[2] % (2 * np.pi), vel[0], vel[1]])


def proprio_from_state(state: np.ndarray) -> np.ndarray:
    """Agent x, y, vx, vy from state rows (..., 7)."""
    state = np.asarray(state)
    return state[..., [0, 1, 5, 6]]


def block_cog(state: np.ndarray) -> np.ndarray:
    """World position of the T's centre of gravity from state rows (..., 7)."""
    state = np.asarray(state)
    theta = state[..., 4]
    return np.stack([state[..., 2] - _COG_LOCAL * np.sin(theta), state[..., 3] + _COG_LOCAL * np.cos(theta)], -1)


# --------------------------------------------------------------------------- scripted policy


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0])


def _line(a: np.ndarray, b: np.ndarray, speed: float) -> list[np.ndarray]:
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / speed)))
    return [a + (b - a) * (k / n) for k in range(1, n + 1)]


@dataclass
class ScriptedPusher:
    """Waypoint routes around and against the block; deterministic for a given ``seed``.

    Call ``reset(state)`` at the start of an episode and ``policy(state)`` for
    each action. ``speed``: how far the target moves per step (units);
    ``noise``: Gaussian jitter of each target (units); ``laps``: range of the
    number of orbits per orbit phase; ``push``: range of push lengths.
    """

    seed: int = 0
    speed: tuple[float, float] = (14.0, 20.0)
    noise: float = 1.5
    radius: tuple[float, float] = (105.0, 115.0)
    laps: tuple[float, float] = (1.3, 1.9)
    push: tuple[float, float] = (60.0, 110.0)
    rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self):
        self.rng = np.random.default_rng(self.seed)
        self._queue: list[np.ndarray] = []
        self._phase = 0
        self._last_push: np.ndarray | None = None
        self.phase_log: list[tuple[int, str]] = []
        self._t = 0

    def reset(self, state: np.ndarray) -> None:
        self._queue, self._phase, self._last_push, self._t = [], 0, None, 0
        self.phase_log = []

    def __call__(self, state: np.ndarray) -> np.ndarray:
        state = np.asarray(state, dtype=np.float64)
        while not self._queue:
            self._plan(state)
        target = self._queue.pop(0) + self.rng.normal(0.0, self.noise, 2)
        self._t += 1
        return np.clip(target, 0.0, ARENA).astype(np.float32)

    # routes -----------------------------------------------------------------
    def _fits(self, cog: np.ndarray, radius: float) -> bool:
        """Whether an orbit of ``radius`` around ``cog`` stays clear of the walls."""
        return bool(np.all(cog - radius >= _MARGIN) and np.all(cog + radius <= ARENA - _MARGIN))

    def _plan(self, state: np.ndarray) -> None:
        agent, cog = state[:2], block_cog(state)
        speed = self.rng.uniform(*self.speed)
        radius = self.rng.uniform(*self.radius)
        kind = ("push", "orbit", "push back", "orbit")[self._phase % 4]
        if kind == "orbit" and not self._fits(cog, radius):
            # first bring the block back to where a full orbit fits (it never touches the walls)
            room = np.clip(cog, _MARGIN + radius + 10.0, ARENA - _MARGIN - radius - 10.0) - cog
            self.phase_log.append((self._t, "centre"))
            self._queue += self._push(
                agent, cog, _unit(room), min(float(np.linalg.norm(room)) + 20.0, 200.0), radius, speed
            )
            return
        self._phase += 1
        self.phase_log.append((self._t, kind))
        if kind == "orbit":
            self._queue += self._orbit(
                agent, cog, radius, speed, self.rng.uniform(*self.laps), self.rng.choice([-1.0, 1.0])
            )
            return
        if kind == "push" or self._last_push is None:
            length = self.rng.uniform(*self.push)
            for _ in range(16):  # a direction that leaves room for the next orbit, if there is one
                ang = self.rng.uniform(-np.pi, np.pi)
                d = np.array([np.cos(ang), np.sin(ang)])
                if self._fits(cog + d * length, self.radius[1]):
                    break
            else:
                d = _unit(np.array([ARENA / 2, ARENA / 2]) - cog)
            self._last_push = np.r_[d, length]
        else:  # push back along the last push: the block returns near where it was
            d, length = -self._last_push[:2], self._last_push[2]
            self._last_push = None
        self._queue += self._push(agent, cog, d, length, radius, speed)

    def _circle_point(self, cog: np.ndarray, radius: float, phi: float) -> np.ndarray:
        p = cog + radius * np.array([np.cos(phi), np.sin(phi)])
        return np.clip(p, _MARGIN, ARENA - _MARGIN)

    def _orbit(self, agent, cog, radius, speed, laps, direction) -> list[np.ndarray]:
        phi0 = float(np.arctan2(*(agent - cog)[::-1]))
        route = _line(agent, self._circle_point(cog, radius, phi0), speed)
        n = int(np.ceil(laps * 2 * np.pi * radius / speed))
        dphi = direction * speed / radius
        route += [self._circle_point(cog, radius, phi0 + dphi * k) for k in range(1, n + 1)]
        return route

    def _push(self, agent, cog, d, length, radius, speed) -> list[np.ndarray]:
        phi0 = float(np.arctan2(*(agent - cog)[::-1]))
        phi1 = float(np.arctan2(-d[1], -d[0]))  # behind the block, opposite to d
        delta = (phi1 - phi0 + np.pi) % (2 * np.pi) - np.pi  # the shorter way round
        route = _line(agent, self._circle_point(cog, radius, phi0), speed)
        steps = int(np.ceil(abs(delta) * radius / speed))
        route += [self._circle_point(cog, radius, phi0 + delta * k / max(steps, 1)) for k in range(1, steps + 1)]
        start = route[-1] if route else agent
        end = np.clip(cog + d * (length - 50.0), _MARGIN, ARENA - _MARGIN)  # contact 30-90 before the cog
        route += _line(start, end, speed * 0.6)  # push slowly
        route += _line(end, end - d * 40.0, speed)  # back off
        return route


# --------------------------------------------------------------------------- recording


def rollout(
    env, policy: Callable[[np.ndarray], np.ndarray], steps: int, seed: int, obs_type: str = "pixels_agent_pos"
) -> dict[str, np.ndarray]:
    """One episode of ``steps`` rows: (o_t, a_t) for t < steps, with real PushT physics."""
    obs, info = env.reset(seed=int(seed))
    if hasattr(policy, "reset"):
        policy.reset(state_from_info(info))
    pixels = [] if obs_type == "pixels_agent_pos" else None
    states = np.empty((steps, 7))
    actions = np.empty((steps, 2), dtype=np.float32)
    for t in range(steps):
        states[t] = state_from_info(info)
        if pixels is not None:
            pixels.append(obs["pixels"])
        actions[t] = policy(states[t])
        obs, _, _, _, info = env.step(actions[t])  # success (terminated) does not stop the recording
    out = {"action": actions, "proprio": proprio_from_state(states), "state": states}
    if pixels is not None:
        out["pixels"] = np.stack(pixels).astype(np.uint8)
    return out


@dataclass
class PushTRecordingInfo:
    """What ``record_pusht`` wrote, and how fast."""

    path: Path
    episodes: int
    steps: int  # steps per episode (the longest episode's, when lengths vary)
    seconds: float
    file_bytes: int
    lengths: tuple[int, ...] | None = None  # every episode's length, when they vary (a policy mixture)

    @property
    def total_steps(self) -> int:
        return int(sum(self.lengths)) if self.lengths is not None else self.episodes * self.steps

    @property
    def steps_per_second(self) -> float:
        return self.total_steps / max(self.seconds, 1e-9)

    @property
    def bytes_per_1000_steps(self) -> float:
        return self.file_bytes * 1000.0 / self.total_steps


def episode_seeds(seed: int, episodes: int) -> np.ndarray:
    """The environment reset seed of each episode (distinct, deterministic from ``seed``)."""
    return np.random.SeedSequence(int(seed)).generate_state(int(episodes), dtype=np.uint32).astype(np.int64)


def record_pusht(
    path: str | os.PathLike,
    episodes: int = 10,
    steps: int = 300,
    seed: int = 0,
    *,
    image_size: int = 96,
    obs_type: str = "pixels_agent_pos",
    compression: str | None = "gzip",
    progress: bool | Callable[[int], None] = True,
    policy_factory: Callable[[int], Callable] | None = None,
    relative_actions: bool = False,
    policy: str | None = None,
    lengths: tuple[int, int] | None = None,
    heldout_layout: bool = False,
    shard: tuple[int, int] = (0, 1),
) -> PushTRecordingInfo:
    """Record ``episodes`` PushT episodes of ``steps`` steps each into ``path`` (HDF5, written atomically).

    ``seed`` fixes the initial states (environment reset seeds) and the
    policy's randomness. ``obs_type="state"`` records no pixels (about 7x
    faster). ``progress``: True for progress on stderr (a bar on a terminal,
    a line every few seconds in a log), False for none, or a callable
    receiving the number of steps just recorded. ``policy_factory``:
    episode seed -> policy (default ``ScriptedPusher``). ``compression``: as
    ``write_recording`` (gzip: about 0.6 MB per 1000 steps of 96 x 96 frames).
    ``relative_actions``: store ``(target - agent_xy) / 100`` (stable-worldmodel's PushT convention) instead
    of the absolute target; the environment is driven by the same targets either way.

    ``policy``: a mixture of the families of `jlaw_gtsam.data.policies` (``"contact:0.45,wander:0.25,
    scripted:0.30"``, or one name); every episode's family, length (uniform in ``lengths``, inclusive; default
    ``steps`` for all), environment seed and policy seed are then drawn from ``seed`` by
    `jlaw_gtsam.data.policies.plan_episodes` (``heldout_layout``: 10 episodes of 150-220 steps and 40 of
    90-130). ``shard=(i, n)`` records every n-th planned episode from the i-th (so n processes can record one
    plan). The families are stored in the attribute ``episode_family`` (comma-separated).
    """
    for name, value, low in (("episodes", episodes, 1), ("steps", steps, 2), ("image_size", image_size, 8)):
        if int(value) != value or value < low:
            raise JlawError(f"{name} must be an integer >= {low}, got {value}")
    if image_size > 1024:
        raise JlawError(f"image_size must be at most 1024, got {image_size}")
    if obs_type not in OBS_TYPES:
        raise JlawError(f"obs_type must be one of {', '.join(OBS_TYPES)}, got {obs_type!r}")
    from jlaw_gtsam.data.actions import ABSOLUTE, RELATIVE, SWM_PUSHT_SCALE
    from jlaw_gtsam.data.recording import RecordingWriter

    planned = policy is not None
    if not planned and (lengths is not None or heldout_layout or tuple(shard) != (0, 1)):
        raise JlawError("episode lengths, the held-out layout and shards need a policy mixture (policy=...)")
    if planned and policy_factory is not None:
        raise JlawError("give a policy mixture or a policy_factory, not both")
    i_shard, n_shard = (int(v) for v in shard)
    if n_shard < 1 or not 0 <= i_shard < n_shard:
        raise JlawError(f"shard must be (i, n) with 0 <= i < n, got {tuple(shard)}")
    families: list[str] | None = None
    if planned:
        from jlaw_gtsam.data.policies import format_mixture, make_policy, parse_mixture, plan_episodes

        mix = parse_mixture(policy)
        lens, fams, env_seeds, pol_seeds = plan_episodes(
            mix, episodes, lengths or (steps, steps), seed, heldout_layout=heldout_layout
        )
        keep = np.arange(len(lens))[i_shard::n_shard]
        if not len(keep):
            raise JlawError(f"shard {i_shard}/{n_shard} of {len(lens)} planned episodes holds none")
        ep_steps = [int(lens[i]) for i in keep]
        seeds = env_seeds[keep].astype(np.int64)
        families = [fams[i] for i in keep]
        policy_seeds = pol_seeds[keep].astype(np.int64)
        factories = [lambda _s, f=families[k], ps=int(policy_seeds[k]): make_policy(f, ps) for k in range(len(keep))]
    else:
        make_one = policy_factory or (lambda s: ScriptedPusher(seed=s))
        seeds = episode_seeds(seed, episodes)
        ep_steps = [int(steps)] * int(episodes)
        factories = [make_one] * int(episodes)
    env = make_env(obs_type, image_size, max_episode_steps=max(ep_steps) + 1)
    attrs = {
        "source": ENV_ID,
        "env_package": f"gym-pusht {_version('gym-pusht')}",
        "fps": FPS,
        "frameskip": 1,
        "seed": int(seed),
        "obs_type": obs_type,
        "image_size": int(image_size) if obs_type != "state" else 0,
        "policy": (
            f"mixture {format_mixture(mix)}"
            if planned
            else "jlaw ScriptedPusher (push / orbit / push back / orbit)"
            if policy_factory is None
            else "custom"
        ),
        "action_space": (
            f"agent target xy relative to the agent, (target - agent_xy) / {SWM_PUSHT_SCALE:g}, PD control"
            if relative_actions
            else "absolute agent target xy in [0, 512]^2, PD control"
        ),
        "action_convention": RELATIVE if relative_actions else ABSOLUTE,
        **({"action_scale": SWM_PUSHT_SCALE} if relative_actions else {}),
        "state_fields": "agent_x agent_y block_x block_y block_angle agent_vx agent_vy",
        "proprio_fields": "agent_x agent_y agent_vx agent_vy",
        "episode_seeds": seeds,
        "created_by": f"jlaw_gtsam {_version('jlaw_gtsam')}",
    }
    if families is not None:
        attrs.update(episode_family=",".join(families), policy_seeds=policy_seeds, shard=f"{i_shard}/{n_shard}")
    require = ("action", "proprio", "state") + (("pixels",) if obs_type != "state" else ())
    bar = None
    if progress is True:
        from jlaw_gtsam.core.progress import progress_bar

        bar = progress_bar(total=sum(ep_steps), unit="step", desc=f"PushT -> {Path(path).name}", leave=True)
    t0 = time.perf_counter()
    try:
        with RecordingWriter(path, compression=compression, attrs=attrs, require=require) as writer:
            for e, n_steps in enumerate(ep_steps):
                ep_policy = factories[e](int(seeds[e]))
                ep = rollout(env, _Counted(ep_policy, bar, progress), n_steps, int(seeds[e]), obs_type)
                if relative_actions:  # the targets the environment was driven with, relative to the agent
                    ep["action"] = ((ep["action"] - ep["state"][:, :2]) / SWM_PUSHT_SCALE).astype(np.float32)
                writer.add_episode(ep)
    finally:
        if bar is not None:
            bar.close()
        env.close()
    seconds = time.perf_counter() - t0
    return PushTRecordingInfo(
        Path(path),
        len(ep_steps),
        max(ep_steps),
        seconds,
        Path(path).stat().st_size,
        tuple(ep_steps) if planned else None,
    )


def _version(package: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return "unknown"


class _Counted:
    """A policy wrapper that reports every step to the progress bar or callback."""

    def __init__(self, policy, bar, progress):
        self.policy, self.bar, self.progress = policy, bar, progress

    def reset(self, state):
        if hasattr(self.policy, "reset"):
            self.policy.reset(state)

    def __call__(self, state):
        action = self.policy(state)
        if self.bar is not None:
            self.bar.update(1)
        elif callable(self.progress):
            self.progress(1)
        return action
