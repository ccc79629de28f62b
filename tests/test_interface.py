"""predictor.interface: every predictor, physics or learned, answers one interface (shapes, dtype,
device, no gradients), with the same outputs as the code it wraps."""

import numpy as np
import pytest
import torch

from predictor.interface import LearnedPredictor, Predictor, mode_scores
from predictor.physics import ConstantVelocity, PhysicsOracle, constant_velocity_yaw, physics_oracle
from predictor.registry import MODELS, build_model

B, T, N, F = 2, 5, 4, 12


def _batch(seed: int = 0) -> dict[str, torch.Tensor]:
    """Every field :class:`training.dataset.PredictionDataset` gives, with its dtype, at tiny sizes."""
    g = torch.Generator().manual_seed(seed)
    hist = torch.randn(B, T, 5, generator=g)
    hist[:, -1, :2] = 0  # the current state lies at the target frame's origin
    hist[:, -1, 2] = torch.tensor([6.0, 2.0])
    cls = torch.tensor([[0, 3, -1, -1], [1, 0, 2, -1]])
    mask = (cls >= 0)[..., None].expand(B, N, T).clone()
    cell = torch.where((cls >= 0)[..., None], torch.randint(0, 28, (B, N, 2), generator=g), -1)
    return {"history": hist, "neighbours": torch.randn(B, N, T, 5, generator=g) * mask[..., None],
            "neighbour_mask": mask, "neighbour_class": cls, "neighbour_cell": cell,
            "future": torch.cumsum(torch.rand(B, F, 2, generator=g), 1),
            "raster": torch.randint(0, 256, (B, 9, 100, 100), dtype=torch.uint8, generator=g),
            "distance": torch.rand(B, 100, 100, generator=g) * 3, "maneuver": torch.tensor([0, 1]),
            "agent_class": torch.tensor([0, 1])}


def _check_answer(p: Predictor, out: dict[str, torch.Tensor]) -> int:
    """The interface's promises; returns K."""
    traj, probs = out["traj"], out["probs"]
    assert traj.ndim == 4 and traj.shape[0] == B and traj.shape[2:] == (F, 2), p.name
    K = traj.shape[1]
    assert probs.shape == (B, K) and mode_scores(out).shape == (B, K)
    for k, v in out.items():
        assert not v.requires_grad, (p.name, k)
        if v.is_floating_point():
            assert v.dtype == torch.float32, (p.name, k)
        assert v.device == p.device, (p.name, k)
    torch.testing.assert_close(probs.sum(1), torch.ones(B))
    return K


def _model(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    m = build_model(name)
    if hasattr(m, "fit_to_data"):
        m.fit_to_data(np.random.default_rng(0).normal(size=(200, F, 2)).cumsum(1))
    return m


@pytest.mark.parametrize("name", sorted(MODELS))
def test_every_registered_model_answers_the_interface_as_its_forward_did(name):
    m = _model(name)
    m.train()
    p = LearnedPredictor(m, name=name, raster={"meters_per_pixel": 0.5})
    assert isinstance(p, Predictor) and p.name == name and p.raster == {"meters_per_pixel": 0.5}
    assert p.needs_raster is getattr(m, "needs_raster", True)  # a model says so when it reads no raster
    assert LearnedPredictor(m).name == m.name  # the default label (variants of one class share it)
    assert p.device == torch.device("cpu")
    batch = _batch()
    out = p.predict(batch)
    _check_answer(p, out)
    assert m.training  # the mode it found is restored
    m.eval()
    with torch.no_grad():
        ref = m(batch)
    assert out.keys() == ref.keys()  # every output passes through (MHA-JAM: Gaussians, attention)
    for k in ref:
        torch.testing.assert_close(out[k], ref[k].float(), rtol=0, atol=0, msg=k)
    # ranking: the logits where the model has them (what evaluation and validation did before)
    assert mode_scores(out) is out.get("logits", out["probs"])


def test_physics_baselines_answer_the_interface_as_their_functions_do():
    batch = _batch()
    cv, oracle = ConstantVelocity(), PhysicsOracle()
    for p in (cv, oracle):
        assert isinstance(p, Predictor) and not p.needs_raster and p.raster is None
        assert p.to("cpu") is p and p.device == torch.device("cpu")
        assert _check_answer(p, p.predict(batch)) == 1
    torch.testing.assert_close(cv.predict(batch)["traj"][:, 0], constant_velocity_yaw(batch["history"]),
                               rtol=0, atol=0)
    torch.testing.assert_close(oracle.predict(batch)["traj"][:, 0],
                               physics_oracle(batch["history"], batch["future"])[0], rtol=0, atol=0)
    # numpy inputs work as before; the answer is a tensor on the predictor's device
    out = cv.predict({"history": batch["history"].numpy()})
    assert isinstance(out["traj"], torch.Tensor) and out["traj"].device == cv.device
    assert "logits" not in out and mode_scores(out) is out["probs"]


def test_learned_predictor_refuses_what_is_no_predictor():
    with pytest.raises(TypeError, match="needs a torch nn.Module, got ConstantVelocity"):
        LearnedPredictor(ConstantVelocity())

    class NoProbs(torch.nn.Module):
        def forward(self, batch):
            return {"traj": torch.zeros(B, 3, F, 2)}

    with pytest.raises(KeyError, match="noprobs: the model's forward returned no 'probs'"):
        LearnedPredictor(NoProbs()).predict(_batch())

    class Flat(torch.nn.Module):
        name = "flat"

        def forward(self, batch):
            return {"traj": torch.zeros(B, 3 * F * 2), "probs": torch.ones(B, 3) / 3}

    with pytest.raises(ValueError, match=r"flat: traj \(2, 72\) and probs \(2, 3\) are not"):
        LearnedPredictor(Flat()).predict(_batch())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_predictors_answer_on_their_device():
    batch = _batch()  # on the CPU: predict moves what it reads
    for p in (ConstantVelocity().to("cuda"), LearnedPredictor(_model("mtp"), device="cuda")):
        out = p.predict(batch)
        assert out["traj"].device == out["probs"].device == p.device and p.device.type == "cuda"


@pytest.mark.parametrize("name", sorted(MODELS))
def test_predict_top_is_the_full_prediction_ranked(name):
    """predict_top(m) = the m best-ranked modes of predict(), most probable first; MHA-JAM decodes
    only those m (forward(top=m)) and must give the same numbers."""
    from predictor.interface import top_modes

    p = LearnedPredictor(_model(name).eval())
    batch = _batch()
    full = p.predict(batch)
    K = full["traj"].shape[1]
    for m in (1, 3, K + 2):
        got = p.predict_top(batch, m)
        want = top_modes(full, m)
        assert got["traj"].shape == (B, min(m, K), F, 2)
        for k in want:
            torch.testing.assert_close(got[k], want[k], rtol=1e-5, atol=1e-5, msg=f"{name} {k} m={m}")
        assert (got["probs"][:, :-1] >= got["probs"][:, 1:]).all()
    with pytest.raises(ValueError, match="m >= 1"):
        p.predict_top(batch, 0)


def test_physics_predictors_answer_predict_top():
    cv = ConstantVelocity()
    out = cv.predict_top(_batch(), 3)
    torch.testing.assert_close(out["traj"], cv.predict(_batch())["traj"][:, :1])


@pytest.mark.parametrize("name", ["mha-jam", "mtp"])
def test_frozen_copy_folds_batchnorm_and_answers_as_the_model(name):
    from predictor.backbone import fold_batchnorm

    m = _model(name)
    for mod in m.modules():  # non-trivial running statistics, so folding has something to fold
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
    m.train()
    p = LearnedPredictor(m)
    fr = p.frozen()
    assert not any(isinstance(x, torch.nn.BatchNorm2d) for x in fr.model.modules())
    assert any(isinstance(x, torch.nn.BatchNorm2d) for x in m.modules()) and m.training  # the original untouched
    batch = _batch()
    want, got = p.predict(batch), fr.predict(batch)
    for k in ("traj", "probs"):
        torch.testing.assert_close(got[k], want[k], rtol=1e-4, atol=1e-4, msg=k)
    with pytest.raises(ValueError, match="training mode"):
        fold_batchnorm(_model(name).train())
