"""PushT policy families and mixtures, and the recorder's planned mode (families, lengths, shards)."""

from __future__ import annotations

import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.policies import FAMILIES, HELDOUT_LAYOUT, make_policy, parse_mixture, plan_episodes
from jlaw_gtsam.data.pusht import record_pusht
from jlaw_gtsam.data.recording import Recording

STATE = np.array([200.0, 150.0, 256.0, 256.0, 0.3, 0.0, 0.0])


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_every_family_is_deterministic_and_stays_in_the_arena(family):
    runs = []
    for _ in range(2):
        pol = make_policy(family, 7)
        pol.reset(STATE)
        runs.append(np.array([pol(STATE) for _ in range(60)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert runs[0].dtype == np.float32 and runs[0].shape == (60, 2)
    assert runs[0].min() >= 0.0 and runs[0].max() <= 512.0
    assert np.ptp(runs[0], axis=0).max() > 5.0  # it moves


def test_mixture_parsing():
    assert parse_mixture("contact:0.45,wander:0.25,scripted:0.30") == {"contact": 0.45, "wander": 0.25, "scripted": 0.3}
    assert parse_mixture("goal") == {"goal": 1.0}
    for bad, msg in (
        ("nope:1", "unknown family"),
        ("goal:x", "not a number"),
        ("goal:0", "positive"),
        ("", "positive"),
    ):
        with pytest.raises(JlawError, match=msg):
            parse_mixture(bad)
    with pytest.raises(JlawError, match="unknown policy family"):
        make_policy("nope", 0)


def test_plans_are_deterministic_and_follow_the_layout():
    mix = parse_mixture("contact:1,jab:1")
    a = plan_episodes(mix, 40, (20, 30), seed=3)
    b = plan_episodes(mix, 40, (20, 30), seed=3)
    for x, y in zip(a, b):
        assert list(x) == list(y)
    lens, fams, env_seeds, pol_seeds = a
    assert len(lens) == 40 and lens.min() >= 20 and lens.max() <= 30 and set(fams) == {"contact", "jab"}
    held = plan_episodes(mix, 3, (5, 5), seed=3, heldout_layout=True)[0]
    assert len(held) == sum(n for n, _, _ in HELDOUT_LAYOUT)
    assert held[:10].min() >= 150 and held[:10].max() <= 220 and held[10:].min() >= 90 and held[10:].max() <= 130
    with pytest.raises(JlawError, match="LO:HI"):
        plan_episodes(mix, 3, (9, 4), seed=0)


def test_planned_recording_stores_families_and_shards_partition_the_plan(tmp_path):
    kw = dict(episodes=4, steps=10, seed=2, obs_type="state", progress=False, policy="goal:1,spline:1", lengths=(6, 9))
    whole = record_pusht(tmp_path / "all.h5", **kw)
    parts = [record_pusht(tmp_path / f"s{i}.h5", shard=(i, 2), **kw) for i in range(2)]
    assert whole.lengths is not None and whole.total_steps == sum(whole.lengths)
    with Recording.open(tmp_path / "all.h5", require=("state",)) as rec:
        fams = rec.attrs["episode_family"].split(",")
        state = rec.column("state")
        ep_len = list(rec.ep_len)
    assert len(fams) == 4 and set(fams) <= {"goal", "spline"} and ep_len == list(whole.lengths)
    with Recording.open(tmp_path / "s0.h5", require=()) as r0, Recording.open(tmp_path / "s1.h5", require=()) as r1:
        assert list(r0.ep_len) == ep_len[0::2] and list(r1.ep_len) == ep_len[1::2]
        np.testing.assert_array_equal(r0.episode(0, ["state"])["state"], state[: ep_len[0]])
    assert sum(p.total_steps for p in parts) == whole.total_steps
    with pytest.raises(JlawError, match="policy mixture"):
        record_pusht(tmp_path / "x.h5", episodes=1, steps=5, obs_type="state", progress=False, lengths=(3, 4))


def _speeds(path):
    """Agent speed per step and block displacement over 5 steps (the world model's frameskip), real physics."""
    with Recording.open(path, require=("state",)) as rec:
        state, ep = rec.column("state"), rec.column("episode_idx")
    same = ep[1:] == ep[:-1]
    agent = np.linalg.norm(np.diff(state[:, :2], axis=0), axis=1)[same]
    block = np.linalg.norm(state[5:, 2:4] - state[:-5, 2:4], axis=1)[ep[5:] == ep[:-5]]
    return agent, block


def _recorded_speeds(tmp_path, policy, kw):
    """`_speeds` of a fresh state-only recording of ``policy`` (``kw``: record_pusht's other arguments)."""
    record_pusht(tmp_path / f"{policy}.h5", policy=policy, **kw)
    return _speeds(tmp_path / f"{policy}.h5")


def test_strike_pushes_the_block_faster_and_more_often_than_contact(tmp_path):
    kw = dict(episodes=6, seed=4, obs_type="state", progress=False, lengths=(150, 150))
    (agent_c, block_c), (agent_s, block_s) = (_recorded_speeds(tmp_path, p, kw) for p in ("contact", "strike"))
    assert np.percentile(agent_s, 90) > 1.2 * np.percentile(agent_c, 90)
    moving_c, moving_s = block_c > 1.0, block_s > 1.0
    assert moving_s.mean() > 0.3  # it does hit the block
    assert np.percentile(block_s[moving_s], 90) > 1.2 * np.percentile(block_c[moving_c], 90)


def test_lunge_reaches_higher_agent_and_block_speeds_than_strike(tmp_path):
    kw = dict(episodes=8, seed=5, obs_type="state", progress=False, lengths=(150, 150))
    (agent_s, block_s), (agent_l, block_l) = (_recorded_speeds(tmp_path, p, kw) for p in ("strike", "lunge"))
    assert np.percentile(agent_l, 99) > 1.1 * np.percentile(agent_s, 99)
    moving_l = block_l > 1.0
    assert moving_l.mean() > 0.2  # it does hit the block
    assert np.percentile(block_l[moving_l], 99) > np.percentile(block_s[block_s > 1.0], 99)


def test_the_record_help_names_every_family(capsys):
    from jlaw_gtsam.cli import main

    with pytest.raises(SystemExit):
        main(["record", "pusht", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    listed = text.split("(families: ")[1].split(";")[0]
    assert [f.strip() for f in listed.split(",")] == list(FAMILIES)
