import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import se3_exp
from jlaw_gtsam.eval.metrics import ate_rmse, endpoint_error, latent_rmse, umeyama_alignment


def _traj(n=30, seed=0):
    rng = np.random.default_rng(seed)
    T = [np.eye(4)]
    for _ in range(n - 1):
        T.append(T[-1] @ se3_exp(rng.normal(0, 0.2, 6)))
    return np.stack(T)


def test_ate_is_zero_for_a_rigidly_moved_copy_and_alignment_recovers_the_motion():
    ref = _traj()
    G = se3_exp(np.array([0.3, -0.2, 1.1, 2.0, -1.0, 0.5]))
    est = np.einsum("ij,njk->nik", np.linalg.inv(G), ref)
    assert ate_rmse(est, ref) == pytest.approx(0.0, abs=1e-10)
    R, t, s = umeyama_alignment(est[:, :3, 3], ref[:, :3, 3])
    np.testing.assert_allclose(R, G[:3, :3], atol=1e-10)
    np.testing.assert_allclose(t, G[:3, 3], atol=1e-10)
    # without alignment the same trajectories are far apart
    assert ate_rmse(est, ref, align=False) > 0.5


def test_ate_with_scale_recovers_a_scaled_copy():
    ref = _traj(seed=1)
    est = ref.copy()
    est[:, :3, 3] = 0.5 * ref[:, :3, 3] + 1.0
    assert ate_rmse(est, ref, with_scale=True) == pytest.approx(0.0, abs=1e-9)
    assert ate_rmse(est, ref) > 1e-2


def test_ate_of_noisy_positions_matches_hand_rmse():
    ref = _traj(seed=2)
    rng = np.random.default_rng(3)
    noise = rng.normal(0, 0.01, (len(ref), 3))
    noise -= noise.mean(0)
    est = ref.copy()
    est[:, :3, 3] += noise
    # alignment can only reduce the error below the raw RMSE
    raw = float(np.sqrt(np.mean(np.sum(noise**2, axis=1))))
    assert ate_rmse(est, ref) <= raw + 1e-12
    assert ate_rmse(est, ref) > 0.5 * raw


def test_latent_metrics_by_hand_and_shape_errors():
    a = np.zeros((4, 2))
    b = np.ones((4, 2))
    b[-1] = [3.0, 4.0]
    assert latent_rmse(a, b) == pytest.approx(np.sqrt((6 * 1 + 9 + 16) / 8))
    assert endpoint_error(a, b) == pytest.approx(5.0)
    assert latent_rmse(a, b, mask=[True, False, False, False]) == pytest.approx(1.0)
    with pytest.raises(JlawError, match="shape"):
        latent_rmse(a, b[:3])
