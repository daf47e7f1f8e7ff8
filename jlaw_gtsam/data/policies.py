"""PushT policy families for world-model data: push the block a lot, revisit places, move fast and slow.

Every policy is a callable ``policy(state) -> (2,) float32`` absolute agent target in [0, 512]^2 with
``reset(state)``; it is deterministic for a given ``seed`` (all randomness from one
``numpy.random.Generator``). ``state`` is the 7-vector of `jlaw_gtsam.data.pusht.state_from_info` (agent x, y,
block x, y, block angle, agent vx, vy).

Families (``FAMILIES``):

- ``contact``  ContactPusher: picks a random point on the T's outline, goes round the block to a stand-off
  behind it and pushes through it in a random direction (within 70 deg of the inward normal), at a random
  speed, for a random length; sometimes chains pushes without backing off.
- ``strike``   Striker: ContactPusher's pushes with a longer run-up at 15-45 px a step (fast contacts).
- ``lunge``    Lunger: the same pushes from a long run-up at 20-60 px a step (the agent at top speed on contact).
- ``wander``   Wanderer: an Ornstein-Uhlenbeck target with random fast / slow regimes, mixed with
  random-waypoint legs (half of them aimed at the block): bumps the block, revisits places.
- ``scripted`` the package's ScriptedPusher (push / orbit / push back / orbit) with per-episode speeds.
- ``goal``     GoalPusher: pushes the block towards a random goal pose (translation pushes behind the
  block, rotation pushes off-centre at the bar's ends), new goal when reached.
- ``jab``      Jabber: hovers at a random stand-off, then jabs fast through the block towards a point near
  its centre of gravity, and retreats.
- ``spline``   SplineTeleop: a human-like smooth Catmull-Rom curve through random control points (60 % near
  the block), speed varying per segment.

A mixture (``parse_mixture("contact:0.45,wander:0.25,scripted:0.30")``) draws one family per episode;
``plan_episodes`` fixes every episode's family, length, environment seed and policy seed from one seed
(the world model's training recipe: contact / wander / scripted for training, spline for validation, goal
and jab for testing only; docs/pusht.md "World model").
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.pusht import ScriptedPusher, block_cog

ARENA = 512.0
LO, HI = 12.0, 500.0
AGENT_R = 15.0

# T outline in the block's local frame (body origin; gym-pusht add_tee, scale 30): bar x in [-60, 60],
# y in [0, 30]; stem x in [-15, 15], y in [30, 120]. Edges with their outward normals.
_EDGES = [
    ((-60.0, 0.0), (60.0, 0.0), (0.0, -1.0)),  # top of the bar
    ((60.0, 0.0), (60.0, 30.0), (1.0, 0.0)),  # right end
    ((60.0, 30.0), (15.0, 30.0), (0.0, 1.0)),  # under the bar, right
    ((15.0, 30.0), (15.0, 120.0), (1.0, 0.0)),  # stem right
    ((15.0, 120.0), (-15.0, 120.0), (0.0, 1.0)),  # stem end
    ((-15.0, 120.0), (-15.0, 30.0), (-1.0, 0.0)),  # stem left
    ((-15.0, 30.0), (-60.0, 30.0), (0.0, 1.0)),  # under the bar, left
    ((-60.0, 30.0), (-60.0, 0.0), (-1.0, 0.0)),  # left end
]
_EDGE_LEN = np.array([np.hypot(b[0] - a[0], b[1] - a[1]) for a, b, _ in _EDGES])


def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def outline_point(state: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A uniformly random point on the T's outline and its outward normal, in world coordinates."""
    k = rng.choice(len(_EDGES), p=_EDGE_LEN / _EDGE_LEN.sum())
    a, b, n = (np.asarray(v) for v in _EDGES[k])
    local = a + (b - a) * rng.uniform(0.05, 0.95)
    R = _rot(state[4])
    return state[2:4] + R @ local, R @ n


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0])


def _line(a, b, speed) -> list[np.ndarray]:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / max(speed, 1e-3))))
    return [a + (b - a) * (k / n) for k in range(1, n + 1)]


def _around(agent, cog, goal, radius, speed) -> list[np.ndarray]:
    """Route from ``agent`` to ``goal`` that goes round ``cog`` on a circle of ``radius`` (shorter way)."""
    phi0 = np.arctan2(*(agent - cog)[::-1])
    phi1 = np.arctan2(*(goal - cog)[::-1])
    delta = (phi1 - phi0 + np.pi) % (2 * np.pi) - np.pi
    route = []
    if np.linalg.norm(agent - cog) < radius - 5:
        route += _line(agent, cog + radius * np.array([np.cos(phi0), np.sin(phi0)]), speed)
    steps = int(np.ceil(abs(delta) * radius / max(speed, 1e-3)))
    route += [
        cog + radius * np.array([np.cos(phi0 + delta * k / max(steps, 1)), np.sin(phi0 + delta * k / max(steps, 1))])
        for k in range(1, steps + 1)
    ]
    start = route[-1] if route else agent
    route += _line(start, goal, speed)
    return route


class _Queued:
    """Base: a queue of targets, refilled by ``_plan(state)``; Gaussian jitter; clipped to the arena."""

    noise = 1.0

    def __init__(self, seed: int = 0):
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self._queue: list[np.ndarray] = []

    def reset(self, state) -> None:
        self._queue = []

    def _plan(self, state: np.ndarray) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def __call__(self, state) -> np.ndarray:
        state = np.asarray(state, dtype=np.float64)
        guard = 0
        while not self._queue:
            self._plan(state)
            guard += 1
            if guard > 20:
                self._queue.append(state[:2].copy())
        target = self._queue.pop(0) + self.rng.normal(0.0, self.noise, 2)
        return np.clip(target, LO, HI).astype(np.float32)


class ContactPusher(_Queued):
    """Push through a random point of the T's outline in a random inward direction; repeat."""

    def __init__(
        self,
        seed: int = 0,
        approach_speed=(8.0, 30.0),
        push_speed=(3.0, 18.0),
        push_len=(20.0, 140.0),
        max_angle_deg: float = 70.0,
        chain: float = 0.35,
        noise: float = 1.0,
        standoff=(8.0, 40.0),
    ):
        super().__init__(seed)
        self.approach_speed, self.push_speed, self.push_len = approach_speed, push_speed, push_len
        self.standoff = standoff
        self.max_angle, self.chain, self.noise = np.deg2rad(max_angle_deg), chain, noise
        self._chained = False

    def _plan(self, state):
        rng = self.rng
        agent, cog = state[:2], block_cog(state)
        p, n = outline_point(state, rng)
        d = _rot(rng.uniform(-self.max_angle, self.max_angle)) @ (-n)
        stand = p - d * (AGENT_R + rng.uniform(*self.standoff))
        v_app = rng.uniform(*self.approach_speed)
        if self._chained:  # push again from where we are: straight to the new stand-off
            route = _line(agent, stand, v_app)
        else:
            route = _around(agent, cog, stand, rng.uniform(100.0, 125.0), v_app)
        length = rng.uniform(*self.push_len)
        route += _line(stand, p + d * length, rng.uniform(*self.push_speed))
        self._chained = rng.uniform() < self.chain
        if not self._chained:
            end = route[-1]
            route += _line(end, end - d * rng.uniform(20.0, 60.0), v_app)
            if rng.uniform() < 0.3:  # idle a little
                route += [route[-1]] * int(rng.integers(1, 8))
        self._queue += route


class Striker(ContactPusher):
    """ContactPusher's geometry at strike speed: a run-up from further back and fast pushes (15-45 px a step).

    The block then moves fast and often, as it does when a user hits it; ``contact`` alone pushes at
    3-18 px a step, and a world model trained on it misses fast contacts (docs/world_model.md).
    """

    def __init__(self, seed: int = 0, noise: float = 1.0):
        super().__init__(
            seed,
            approach_speed=(10.0, 40.0),
            push_speed=(15.0, 45.0),
            push_len=(30.0, 120.0),
            chain=0.5,
            noise=noise,
            standoff=(20.0, 80.0),
        )


class Lunger(ContactPusher):
    """ContactPusher's geometry with a long run-up (55-175 px behind the contact) and the fastest pushes (20-60 px
    a step): the agent reaches its top speed before it hits, so the block leaves faster than ``strike`` (whose
    short run-up lets the agent lag its target) makes it; the top of the speed range the physics allows, so
    that a fast contact of a new policy lies inside the training data rather than beyond it.
    """

    def __init__(self, seed: int = 0, noise: float = 1.0):
        super().__init__(
            seed,
            approach_speed=(10.0, 40.0),
            push_speed=(20.0, 60.0),
            push_len=(30.0, 120.0),
            chain=0.3,
            noise=noise,
            standoff=(40.0, 160.0),
        )


class Wanderer(_Queued):
    """OU-process target (fast and slow regimes) mixed with random-waypoint legs, half aimed at the block."""

    def __init__(self, seed: int = 0, noise: float = 0.5):
        super().__init__(seed)
        self.noise = noise
        self._pos = None
        self._vel = np.zeros(2)

    def reset(self, state) -> None:
        super().reset(state)
        self._pos, self._vel = None, np.zeros(2)

    def _plan(self, state):
        rng = self.rng
        if self._pos is None:
            self._pos = state[:2].copy()
        if rng.uniform() < 0.5:  # OU regime
            n = int(rng.integers(15, 60))
            sigma = rng.choice([2.0, 5.0, 10.0])
            theta = rng.uniform(0.05, 0.3)
            vmax = rng.choice([6.0, 15.0, 30.0])
            for _ in range(n):
                self._vel = self._vel * (1 - theta) + rng.normal(0.0, sigma, 2)
                sp = np.linalg.norm(self._vel)
                if sp > vmax:
                    self._vel *= vmax / sp
                nxt = self._pos + self._vel
                for i in range(2):  # bounce off the walls
                    if nxt[i] < LO or nxt[i] > HI:
                        self._vel[i] *= -1
                        nxt[i] = np.clip(nxt[i], LO, HI)
                self._pos = nxt
                self._queue.append(self._pos.copy())
        else:  # waypoint leg
            if rng.uniform() < 0.5:
                goal = block_cog(state) + rng.normal(0.0, 40.0, 2)
                goal = goal + _unit(goal - self._pos) * rng.uniform(0.0, 60.0)  # overshoot through the block
            else:
                goal = rng.uniform(LO + 20, HI - 20, 2)
            speed = rng.uniform(3.0, 35.0)
            leg = _line(self._pos, np.clip(goal, LO, HI), speed)
            self._queue += leg
            self._vel = (leg[-1] - self._pos) / max(len(leg), 1)
            self._pos = leg[-1].copy()
            if rng.uniform() < 0.3:
                self._queue += [self._pos.copy()] * int(rng.integers(1, 10))


class VariedScripted:
    """The package's ScriptedPusher with speed, radius and push length drawn per episode."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed + 7919)
        lo = rng.uniform(6.0, 18.0)
        self.inner = ScriptedPusher(
            seed=seed,
            speed=(lo, lo + rng.uniform(3.0, 15.0)),
            noise=rng.uniform(0.5, 3.0),
            radius=(95.0, 120.0),
            laps=(0.5, 1.5),
            push=(40.0, 140.0),
        )

    def reset(self, state) -> None:
        self.inner.reset(state)

    def __call__(self, state):
        return self.inner(state)


class GoalPusher(_Queued):
    """Push the block towards a random goal pose: translate by pushing behind it, rotate off-centre."""

    def __init__(self, seed: int = 0, speed=(6.0, 22.0), noise: float = 1.5):
        super().__init__(seed)
        self.speed, self.noise = speed, noise
        self._goal = None

    def reset(self, state) -> None:
        super().reset(state)
        self._goal = None

    def _new_goal(self):
        self._goal = np.array([*self.rng.uniform(140.0, 372.0, 2), self.rng.uniform(-np.pi, np.pi)])

    def _plan(self, state):
        rng = self.rng
        if self._goal is None:
            self._new_goal()
        agent, cog = state[:2], block_cog(state)
        gcog = block_cog(np.r_[0, 0, self._goal[:2], self._goal[2], 0, 0])  # goal given as body pose
        e = gcog - cog
        dth = (self._goal[2] - state[4] + np.pi) % (2 * np.pi) - np.pi
        speed = rng.uniform(*self.speed)
        if np.linalg.norm(e) > 18.0:
            d = _unit(e)
            stand = cog - d * rng.uniform(85.0, 100.0)
            route = _around(agent, cog, stand, 115.0, speed)
            route += _line(stand, stand + d * min(np.linalg.norm(e) + 20.0, 90.0), speed * 0.5)
            route += _line(route[-1], route[-1] - d * 25.0, speed)
        elif abs(dth) > 0.25:
            # push one end of the bar sideways: the torque turns the block by sign(dth)
            R = _rot(state[4])
            side = rng.choice([-1.0, 1.0])
            end_local = np.array([55.0 * side, 15.0])
            tangent_local = np.array([0.0, 1.0]) * np.sign(dth) * side  # +y at +x end turns ccw
            p = state[2:4] + R @ end_local
            t = R @ tangent_local
            stand = p - t * (AGENT_R + 25.0)
            route = _around(agent, cog, stand, 115.0, speed)
            route += _line(stand, stand + t * rng.uniform(30.0, 60.0), speed * 0.4)
            route += _line(route[-1], route[-1] - t * 25.0, speed)
        else:
            self._new_goal()
            route = [agent.copy()] * int(rng.integers(2, 6))
        self._queue += route


class Jabber(_Queued):
    """Hover at a random stand-off round the block, then jab fast through it, and retreat."""

    def __init__(self, seed: int = 0, noise: float = 2.0):
        super().__init__(seed)
        self.noise = noise

    def _plan(self, state):
        rng = self.rng
        agent, cog = state[:2], block_cog(state)
        phi = rng.uniform(-np.pi, np.pi)
        stand = np.clip(cog + rng.uniform(90.0, 160.0) * np.array([np.cos(phi), np.sin(phi)]), LO, HI)
        route = _line(agent, stand, rng.uniform(10.0, 40.0))
        route += [stand.copy()] * int(rng.integers(0, 6))
        aim = cog + rng.normal(0.0, 30.0, 2)
        d = _unit(aim - stand)
        route += _line(stand, aim + d * rng.uniform(0.0, 50.0), rng.uniform(15.0, 45.0))
        route += _line(route[-1], route[-1] - d * rng.uniform(30.0, 80.0), rng.uniform(10.0, 30.0))
        self._queue += route


class SplineTeleop(_Queued):
    """A smooth Catmull-Rom curve through random control points (60 % near the block), varying speed."""

    def __init__(self, seed: int = 0, noise: float = 0.8):
        super().__init__(seed)
        self.noise = noise
        self._pts: list[np.ndarray] = []

    def reset(self, state) -> None:
        super().reset(state)
        self._pts = [np.asarray(state[:2], float).copy()] * 2

    def _plan(self, state):
        rng = self.rng
        if len(self._pts) < 2:
            self._pts = [state[:2].copy()] * 2
        while len(self._pts) < 4:
            if rng.uniform() < 0.6:
                p = block_cog(state) + rng.normal(0.0, 60.0, 2)
            else:
                p = rng.uniform(LO + 30, HI - 30, 2)
            self._pts.append(np.clip(p, LO, HI))
        p0, p1, p2, p3 = self._pts[:4]
        speed = rng.uniform(2.0, 25.0)
        n = max(2, int(np.ceil(np.linalg.norm(p2 - p1) / speed)))
        for k in range(1, n + 1):
            t = k / n
            q = 0.5 * (
                (2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3
            )
            self._queue.append(np.clip(q, LO, HI))
        self._pts.pop(0)


FAMILIES = {
    "contact": ContactPusher,
    "strike": Striker,
    "lunge": Lunger,
    "wander": Wanderer,
    "scripted": VariedScripted,
    "goal": GoalPusher,
    "jab": Jabber,
    "spline": SplineTeleop,
}


def make_policy(family: str, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """A fresh policy of ``family`` for one episode, deterministic from ``seed``."""
    if family not in FAMILIES:
        raise JlawError(f"unknown policy family {family!r}; known: {', '.join(FAMILIES)}")
    return FAMILIES[family](seed=int(seed))


#: the training mixture of the world-model recipe
TRAIN_MIXTURE = "contact:0.45,wander:0.25,scripted:0.30"
#: the held-out layout: 10 episodes of 150-220 steps and 40 of 90-130 (issue 9's test recordings)
HELDOUT_LAYOUT = ((10, 150, 220), (40, 90, 130))


def parse_mixture(spec: str) -> dict[str, float]:
    """``"contact:0.45,wander:0.25,scripted:0.30"`` (or one family name, weight 1) -> {family: weight}."""
    mix: dict[str, float] = {}
    for part in str(spec).split(","):
        part = part.strip()
        if not part:
            continue
        name, _, weight = part.partition(":")
        name = name.strip()
        if name not in FAMILIES:
            raise JlawError(f"policy mixture {spec!r}: unknown family {name!r}; known: {', '.join(FAMILIES)}")
        try:
            w = float(weight) if weight.strip() else 1.0
        except ValueError:
            raise JlawError(f"policy mixture {spec!r}: weight {weight!r} of {name!r} is not a number") from None
        if not np.isfinite(w) or w < 0:
            raise JlawError(f"policy mixture {spec!r}: weight of {name!r} must be finite and >= 0, got {w}")
        mix[name] = mix.get(name, 0.0) + w
    if not mix or sum(mix.values()) <= 0:
        raise JlawError(f"policy mixture {spec!r} has no family with a positive weight")
    return mix


def format_mixture(mix: dict[str, float]) -> str:
    return ",".join(f"{k}:{v:g}" for k, v in mix.items())


def plan_episodes(
    mix: dict[str, float],
    episodes: int,
    lengths: tuple[int, int],
    seed: int,
    heldout_layout: bool = False,
) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
    """(lengths, families, environment seeds, policy seeds) of every episode, all from ``seed``.

    Lengths uniform in ``lengths`` (inclusive), or the held-out layout (``HELDOUT_LAYOUT``, ignoring
    ``episodes`` and ``lengths``); each episode's family drawn from ``mix`` by weight.
    """
    rng = np.random.default_rng(int(seed))
    names = list(mix)
    p = np.array([mix[n] for n in names], float)
    p /= p.sum()
    if heldout_layout:
        lens = np.concatenate([rng.integers(lo, hi + 1, n) for n, lo, hi in HELDOUT_LAYOUT])
    else:
        lo, hi = int(lengths[0]), int(lengths[1])
        if lo < 2 or hi < lo:
            raise JlawError(f"episode lengths must be LO:HI with 2 <= LO <= HI, got {lo}:{hi}")
        lens = rng.integers(lo, hi + 1, int(episodes))
    fams = [names[i] for i in rng.choice(len(names), size=len(lens), p=p)]
    env_seeds = rng.integers(0, 2**31 - 1, len(lens))
    pol_seeds = rng.integers(0, 2**31 - 1, len(lens))
    return lens, fams, env_seeds, pol_seeds


__all__ = [
    "FAMILIES",
    "TRAIN_MIXTURE",
    "HELDOUT_LAYOUT",
    "make_policy",
    "parse_mixture",
    "format_mixture",
    "plan_episodes",
    "ContactPusher",
    "Striker",
    "Lunger",
    "Wanderer",
    "VariedScripted",
    "GoalPusher",
    "Jabber",
    "SplineTeleop",
    "outline_point",
]
