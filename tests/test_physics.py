import numpy as np
import pytest
import torch

from predictor.physics import (
    MODELS,
    ConstantVelocity,
    PhysicsOracle,
    constant_acceleration_yaw,
    constant_acceleration_yaw_rate,
    constant_velocity_yaw,
    constant_velocity_yaw_rate,
    physics_oracle,
)

DT, F = 0.5, 12
T = DT * np.arange(1, F + 1)


def _hist(v, a=0.0, w=0.0, b=1, th=5):
    """History [b, th, 5] whose current state is (0, 0, v, a, w); past rows are junk (unused)."""
    h = np.full((b, th, 5), 123.0, np.float32)
    h[:, -1] = [0.0, 0.0, v, a, w]
    return h


def _arc(v, w, t):
    """Exact constant-speed, constant-yaw-rate path from (0, 0) heading +y (turning left for w > 0)."""
    return np.stack([v / w * (np.cos(w * t) - 1.0), v / w * np.sin(w * t)], axis=-1)


def _ade(a, b):
    return np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1).mean(-1)


def test_constant_velocity_straight():
    gt = np.stack([np.zeros(F), 8.0 * T], -1)
    out = constant_velocity_yaw(_hist(8.0, a=3.0, w=0.4))  # a and w are ignored
    assert out.shape == (1, F, 2) and out.dtype == np.float32
    np.testing.assert_allclose(out[0], gt, atol=1e-5)
    assert _ade(out[0], gt) < 1e-5


@pytest.mark.parametrize("w", [0.3, -0.25, 1.2, 1e-3, 1e-7])
def test_constant_yaw_rate_reproduces_arc(w):
    out = constant_velocity_yaw_rate(_hist(9.0, a=-2.0, w=w))  # a ignored
    np.testing.assert_allclose(out[0], _arc(9.0, w, T), atol=1e-5)
    # turning left (w > 0) goes toward -x
    assert np.sign(out[0, -1, 0]) == -np.sign(w)


def test_zero_yaw_rate_is_straight_line():
    out = constant_velocity_yaw_rate(_hist(5.0, w=0.0))
    np.testing.assert_allclose(out[0], np.stack([np.zeros(F), 5.0 * T], -1), atol=1e-6)


def test_constant_acceleration_straight():
    v, a = 4.0, 1.5
    out = constant_acceleration_yaw(_hist(v, a=a, w=0.5))  # w ignored
    np.testing.assert_allclose(out[0], np.stack([np.zeros(F), v * T + a * T**2 / 2], -1), rtol=1e-6, atol=1e-6)


def test_deceleration_clamps_at_stop():
    v, a = 6.0, -2.0  # stops at t = 3 s after 9 m
    s = np.where(T < 3.0, v * T + a * T**2 / 2, 9.0)
    for f in (constant_acceleration_yaw, constant_acceleration_yaw_rate):
        out = f(_hist(v, a=a))
        np.testing.assert_allclose(out[0], np.stack([np.zeros(F), s], -1), atol=1e-5)
    # with a yaw rate the target stops too: positions after t_stop are frozen
    out = constant_acceleration_yaw_rate(_hist(v, a=a, w=0.4))[0]
    np.testing.assert_array_equal(out[5:], np.broadcast_to(out[5], out[5:].shape))
    assert not np.allclose(out[4], out[5])
    # a negative current speed is treated as standing still
    np.testing.assert_array_equal(constant_acceleration_yaw(_hist(-3.0, a=-1.0)), np.zeros((1, F, 2)))


def _fine_rollout(v, a, w, t_end, n=200_000):
    """Reference: midpoint integration of speed max(v + a s, 0) and heading pi/2 + w s."""
    h = t_end / n
    s = (np.arange(n) + 0.5) * h
    sp = np.maximum(v + a * s, 0.0)
    th = np.pi / 2 + w * s
    return np.array([np.sum(sp * np.cos(th)) * h, np.sum(sp * np.sin(th)) * h])


@pytest.mark.parametrize("v,a,w", [(5.0, 1.0, 0.3), (10.0, -1.0, -0.5), (2.0, 2.0, 2.0), (7.0, 0.5, 5e-3),
                                   (7.0, 0.5, 2e-2), (3.0, -2.0, 0.7)])
def test_constant_acceleration_yaw_rate_matches_integration(v, a, w):
    out = constant_acceleration_yaw_rate(_hist(v, a=a, w=w))[0]
    for i in (0, 5, 11):
        np.testing.assert_allclose(out[i], _fine_rollout(v, a, w, T[i]), atol=1e-4)
    # with a = 0 it is the arc
    np.testing.assert_allclose(constant_acceleration_yaw_rate(_hist(v, w=w))[0], _arc(v, w, T), atol=1e-5)


def test_batch_and_torch_in_torch_out():
    h = np.concatenate([_hist(8.0), _hist(5.0, a=1.0, w=0.2), _hist(0.0, a=-1.0)])
    for _, f in MODELS:
        out = f(h, 6, 0.25)
        assert out.shape == (3, 6, 2)
        tout = f(torch.from_numpy(h), 6, 0.25)
        assert isinstance(tout, torch.Tensor) and tout.dtype == torch.float32
        np.testing.assert_array_equal(tout.numpy(), out)
    with pytest.raises(ValueError, match="history"):
        constant_velocity_yaw(h[:, :, :4])
    with pytest.raises(ValueError, match="steps"):
        constant_velocity_yaw(h, 0)


def test_constant_velocity_predict_interface():
    model = ConstantVelocity()
    assert model.name == "cv"
    out = model.predict({"history": torch.from_numpy(_hist(8.0, b=2))})
    assert out["traj"].shape == (2, 1, F, 2) and out["traj"].dtype == torch.float32
    assert out["probs"].shape == (2, 1) and out["probs"].dtype == torch.float32
    assert torch.all(out["probs"] == 1)
    np.testing.assert_allclose(out["traj"][0, 0, :, 1].numpy(), 8.0 * T, rtol=1e-6)


def test_oracle_picks_the_right_model():
    v, w, a = 9.0, 0.3, 1.0
    # instance 0 follows an arc, instance 1 accelerates straight, instance 2 an accelerating turn
    h = np.concatenate([_hist(v, a=a, w=w), _hist(v, a=a, w=w), _hist(v, a=a, w=w)])
    fut = np.stack([_arc(v, w, T), np.stack([np.zeros(F), v * T + a * T**2 / 2], -1),
                    constant_acceleration_yaw_rate(h[2:])[0]]).astype(np.float32)
    traj, choice = physics_oracle(h, fut)
    np.testing.assert_array_equal(choice, [1, 2, 3])
    assert np.all(_ade(traj, fut) < 1e-5)

    model = PhysicsOracle()
    assert model.name == "oracle"
    out = model.predict({"history": torch.from_numpy(h), "future": torch.from_numpy(fut)})
    assert out["traj"].shape == (3, 1, F, 2) and out["probs"].shape == (3, 1)
    np.testing.assert_array_equal(out["traj"][:, 0].numpy(), traj)


def test_oracle_equals_min_over_models():
    rng = np.random.default_rng(0)
    b = 64
    h = np.zeros((b, 5, 5), np.float32)
    h[:, -1, 2] = rng.uniform(0, 15, b)
    h[:, -1, 3] = rng.uniform(-3, 3, b)
    h[:, -1, 4] = rng.uniform(-0.5, 0.5, b)
    fut = rng.normal(0, 2, (b, F, 2)).astype(np.float32) + np.stack([np.zeros(F), 6 * T], -1)
    out = PhysicsOracle().predict({"history": torch.from_numpy(h), "future": torch.from_numpy(fut)})
    ade_oracle = _ade(out["traj"][:, 0].numpy(), fut)
    ade_models = np.stack([_ade(f(h), fut) for _, f in MODELS], 1)
    np.testing.assert_allclose(ade_oracle, ade_models.min(1), rtol=1e-5, atol=1e-6)
    assert len(set(physics_oracle(h, fut)[1].tolist())) > 1


def test_oracle_needs_future():
    with pytest.raises(KeyError, match="future"):
        PhysicsOracle().predict({"history": torch.from_numpy(_hist(3.0))})
    with pytest.raises(ValueError, match="future"):
        physics_oracle(_hist(3.0), np.zeros((1, 5, 2)), steps=12)
