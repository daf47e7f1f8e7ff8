"""`evaluate_world_model` against a hand computation on a toy linear world model (numpy loops, own ridge)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.eval.world_model import ALPHAS, evaluate_world_model, format_table

E, L, K, D = 6, 30, 2, 5  # episodes, steps per episode, frameskip, latent size
STEPS = (1, 3)


class ToyStep(nn.Module):
    """P(z, a) = A z + B a (float32, like a loaded checkpoint)."""

    def __init__(self, A, B):
        super().__init__()
        self.A = nn.Parameter(torch.tensor(A, dtype=torch.float32))
        self.B = nn.Parameter(torch.tensor(B, dtype=torch.float32))

    def forward(self, z, a):
        return z @ self.A.T + a @ self.B.T


class ToyModel:
    """encode(pixels) = pixels @ W (the 'pixels' are feature rows); transition() = ToyStep."""

    def __init__(self, W, step, frameskip):
        self.W, self.step, self.frameskip = W, step, frameskip
        self.action_dim = step.B.shape[1]

    def encode(self, pixels, batch_size=256):
        return np.asarray(pixels, dtype=np.float64) @ self.W

    def transition(self):
        return self.step


class ToyDecoder(nn.Module):
    def __init__(self, H):
        super().__init__()
        self.H = nn.Parameter(torch.tensor(H, dtype=torch.float32))

    def forward(self, s):
        return s @ self.H.T


def toy(seed=0):
    rng = np.random.default_rng(seed)
    N = E * L
    state = np.zeros((N, 7))
    action = rng.uniform(-1, 1, (N, 2)).astype(np.float32)
    for e in range(E):
        agent, block, ang = rng.uniform(100, 400, 2), rng.uniform(150, 350, 2), rng.uniform(-3, 3)
        for t in range(L):
            i = e * L + t
            state[i, :5] = [*agent, *block, ang]
            agent = agent + 20 * action[i]
            if rng.uniform() < 0.5:  # the block is pushed about half of the time
                block = block + rng.normal(0, 8, 2)
                ang += rng.normal(0, 0.1)
            state[i, 5:] = 20 * action[i]
    feats = np.c_[state[:, :4] / 100.0, np.cos(state[:, 4]), rng.normal(0, 0.1, N)]  # (N, 6) "pixels"
    W = rng.normal(0, 1, (6, D))
    A = np.eye(D) + rng.normal(0, 0.05, (D, D))
    B = rng.normal(0, 0.1, (D, 2 * K))
    model = ToyModel(W, ToyStep(A, B), K)
    decoder = ToyDecoder(rng.normal(0, 0.01, (D, 4)))
    rec = {
        "pixels": feats,
        "action": action,
        "state": state,
        "proprio": state[:, [0, 1, 5, 6]],
        "ep_len": np.full(E, L),
        "name": "toy",
    }
    return model, decoder, rec


# ---------------------------------------------------------------------------- the hand computation


def hand_ridge(X, Y, alpha):
    mu, sd = X.mean(0), X.std(0) + 1e-8
    Xs = (X - mu) / sd
    ym = Y.mean(0)
    n, p = Xs.shape
    aug_X = np.vstack([Xs, math.sqrt(alpha * n) * np.eye(p)])
    aug_Y = np.vstack([Y - ym, np.zeros((p, Y.shape[1]))])
    W = np.linalg.lstsq(aug_X, aug_Y, rcond=None)[0]
    return lambda Z: ((Z - mu) / sd) @ W + ym


def hand_r2(P, Y):
    return np.mean(
        [1 - ((P[:, j] - Y[:, j]) ** 2).sum() / ((Y[:, j] - Y[:, j].mean()) ** 2).sum() for j in range(Y.shape[1])]
    )


def hand_probe(X, Y, ep):
    groups = sorted(set(ep.tolist()))
    f0 = np.isin(ep, groups[0::2])
    f1 = np.isin(ep, groups[1::2])
    best, best_a = None, None
    for a in ALPHAS:
        s = (
            hand_r2(hand_ridge(X[~f0], Y[~f0], a)(X[f0]), Y[f0]) + hand_r2(hand_ridge(X[~f1], Y[~f1], a)(X[f1]), Y[f1])
        ) / 2
        if best is None or s > best:
            best, best_a = s, a
    return hand_ridge(X, Y, best_a)


def hand_metrics(model, decoder, rec):
    Z = rec["pixels"] @ model.W
    A, B = model.step.A.detach().double().numpy(), model.step.B.detach().double().numpy()
    act, state = rec["action"].astype(np.float64), rec["state"]
    out = {}

    def P(z, t):  # one model step from raw step t
        return A @ z + B @ act[t : t + K].reshape(-1)

    ep = np.repeat(np.arange(E), L)
    fit, score = ep < E // 2, ep >= E // 2
    probes = {}
    for key, Y in {"agent_xy": state[:, :2], "block_xy": state[:, 2:4]}.items():
        probes[key] = hand_probe(Z[fit], Y[fit], ep[fit])
        out[f"probe_r2_{key}"] = hand_r2(probes[key](Z[score]), Y[score])
    num, den = 0.0, 0.0
    for e in range(E):
        for t in range(L - K):
            i = e * L + t
            num += ((P(Z[i], i) - Z[i + K]) ** 2).sum()
            den += ((Z[i] - Z[i + K]) ** 2).sum()
    out["one_step_ratio"] = num / den
    for n in STEPS:
        num = den = 0.0
        model_err, hold_err = [], []
        for e in range(E):
            for t in range(L - K):
                if n * K > L - 1 - t:
                    continue
                i = e * L + t
                z = Z[i]
                for j in range(n):
                    z = P(z, i + j * K)
                end = i + n * K
                num += ((z - Z[end]) ** 2).sum()
                den += ((Z[i] - Z[end]) ** 2).sum()
                b0, b1 = state[i, 2:4], state[end, 2:4]
                if e >= E // 2 and np.linalg.norm(b1 - b0) > 10.0:
                    model_err.append(np.linalg.norm(probes["block_xy"](z[None])[0] - b1))
                    hold_err.append(np.linalg.norm(b0 - b1))
        out[f"rollout_ratio_{n}"] = num / den
        out[f"block_after_{n}"] = np.mean(model_err) / np.mean(hold_err)
        out[f"block_moved_windows_{n}"] = len(model_err)
    H = decoder.H.detach().double().numpy()
    h = rec["proprio"] @ H.T
    out["decoder_r2"] = 1 - ((h - Z) ** 2).sum() / ((Z - Z.mean(0)) ** 2).sum()
    return out


# ---------------------------------------------------------------------------- tests


def test_metrics_match_the_hand_computation():
    model, decoder, rec = toy()
    got = evaluate_world_model(model, rec, steps=STEPS, decoder=decoder)
    want = hand_metrics(model, decoder, rec)
    assert got["frameskip"] == K and got["episodes"] == E and got["latent_dim"] == D
    for key, value in want.items():
        assert key in got, key
        if isinstance(value, int):
            assert got[key] == value, key
        else:
            assert got[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key
    assert want["block_moved_windows_3"] >= 5  # the block rows are really exercised
    assert "latent_parts" not in got  # the toy encoder has no parts


def test_rollout_error_split_by_latent_part_matches_the_hand_computation():
    model, decoder, rec = toy(2)
    parts = [(0, 2), (2, 5)]
    got = evaluate_world_model(model, rec, steps=STEPS, parts=parts)
    Z = rec["pixels"] @ model.W
    A, B = model.step.A.detach().double().numpy(), model.step.B.detach().double().numpy()
    act = rec["action"].astype(np.float64)
    n = STEPS[-1]
    num, den = np.zeros(D), np.zeros(D)
    for e in range(E):
        for t in range(L - K):
            if n * K > L - 1 - t:
                continue
            i = e * L + t
            z = Z[i]
            for j in range(n):
                z = A @ z + B @ act[i + j * K : i + j * K + K].reshape(-1)
            num += (z - Z[i + n * K]) ** 2
            den += (Z[i] - Z[i + n * K]) ** 2
    share = [num[a:b].sum() / den.sum() for a, b in parts]
    hold = [den[a:b].sum() / den.sum() for a, b in parts]
    assert got["latent_parts"] == parts
    assert got[f"rollout_part_share_{n}"] == pytest.approx(share, rel=1e-6)
    assert got[f"rollout_part_hold_share_{n}"] == pytest.approx(hold, rel=1e-6)
    assert sum(got[f"rollout_part_share_{n}"]) == pytest.approx(got[f"rollout_ratio_{n}"], rel=1e-9)
    with pytest.raises(JlawError, match="latent parts"):
        evaluate_world_model(model, rec, steps=STEPS, parts=[(0, 9)])
    # a perfect predictor scores 0, the identity scores 1
    text = format_table([got])
    assert "one-step / identity" in text and "<= 0.1" in text and "toy" in text


def test_identity_predictor_scores_one_and_the_model_is_untouched():
    model, decoder, rec = toy(1)
    model.step.A.data = torch.eye(D)
    model.step.B.data.zero_()
    model.step.train()
    got = evaluate_world_model(model, rec, steps=STEPS, decoder=decoder)
    assert got["one_step_ratio"] == pytest.approx(1.0) and got["rollout_ratio_3"] == pytest.approx(1.0)
    # the caller's networks keep their dtype and mode (the evaluation runs on float64 copies)
    assert model.step.A.dtype == torch.float32 and model.step.training and decoder.H.dtype == torch.float32


def test_clear_errors_for_bad_input():
    model, _, rec = toy()
    with pytest.raises(JlawError, match="no state column"):
        evaluate_world_model(model, {**rec, "state": None}, require_state=True)
    ratios = evaluate_world_model(model, {k: v for k, v in rec.items() if k != "state"}, steps=STEPS)
    assert "one_step_ratio" in ratios and "probe_r2_agent_xy" not in ratios
    with pytest.raises(JlawError, match="actions have 3 dims"):
        evaluate_world_model(model, {**rec, "action": np.zeros((E * L, 3))})
    short = {**rec, "ep_len": np.full(E * L // 2, 2)}
    with pytest.raises(JlawError, match="too short"):
        evaluate_world_model(model, short)
    with pytest.raises(JlawError, match="at least 2 episodes"):
        evaluate_world_model(model, {**rec, "ep_len": np.array([E * L])}, require_state=True)
    with pytest.raises(JlawError, match="no pixels"):
        evaluate_world_model(model, {k: v for k, v in rec.items() if k != "pixels"})
