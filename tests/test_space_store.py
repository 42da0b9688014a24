"""What a saved space holds (one TrainedModel record) and how scorers restore from calibration.json."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from saaf.autoencoder.model import Autoencoder, ModelConfig
from saaf.autoencoder.scorers import SCORERS, AmbiguityScorer, make_scorer, register_scorer
from saaf.autoencoder.space import Prototypes, Space, TrainedModel


def _trained() -> TrainedModel:
    torch.manual_seed(0)
    model = Autoencoder(ModelConfig(in_dim=6, code_dim=3, encoder_hidden=(8,), decoder_hidden=(8,)))
    rng = np.random.default_rng(0)
    codes = rng.standard_normal((3, 3))
    protos = Prototypes(np.array([1, 2, 5]), codes, codes + 0.1)
    return TrainedModel(model, "saaf", protos, {"epochs": 3, "code_dim": 3})


def _calibration(trained: TrainedModel) -> dict:
    codes = np.random.default_rng(1).standard_normal((12, 3))
    ambiguous = np.arange(12) % 3 == 0
    states = {}
    for name in SCORERS:
        scorer = make_scorer(name, trained.prototypes.codes, 0.4)
        scorer.calibrate(codes, ambiguous)
        states[name] = scorer.state()
    return json.loads(json.dumps({"scorer": "gap", "tau": {"threshold": 0.4}, "scorers": states}))


def test_a_saved_space_is_its_trained_model_plus_its_calibration(tmp_path):
    trained = _trained()
    space = Space(trained, _calibration(trained))
    space.save(tmp_path / "ae", history={"best_epoch": 2})
    # The file format is the one earlier runs wrote: old space folders load.
    ckpt = torch.load(tmp_path / "ae" / "model.pt", weights_only=False)
    assert set(ckpt) == {"state_dict", "model_config", "variant", "config"}
    assert ckpt["variant"] == "saaf" and ckpt["config"] == {"epochs": 3, "code_dim": 3}
    assert sorted(np.load(tmp_path / "ae" / "prototypes.npz")) == ["codes", "mean_codes", "track_ids"]
    assert json.loads((tmp_path / "ae" / "history.json").read_text()) == {"best_epoch": 2}

    back = Space.load(tmp_path / "ae")
    assert (back.variant, back.config, back.code_dim) == ("saaf", trained.config, 3)
    assert np.array_equal(back.prototypes.track_ids, [1, 2, 5])
    assert np.allclose(back.prototypes.mean_codes, trained.prototypes.mean_codes)
    q = np.random.default_rng(2).standard_normal((5, 6)).astype(np.float32)
    assert np.allclose(back.encode(q), space.encode(q))
    z = space.encode(q)
    for name in SCORERS:  # every calibrated scorer restores to the same scores and threshold
        space.use_scorer(name)
        back.use_scorer(name)
        assert np.allclose(back.ambiguity(z), space.ambiguity(z))
        assert back.threshold == space.threshold
    again = TrainedModel.load(tmp_path / "ae")
    assert again.variant == "saaf" and not again.model.training


def test_a_scorer_with_more_settings_restores_from_its_params_alone():
    """A scorer whose __init__ takes more than (prototypes, threshold) only says so in params(): the base
    class builds it back; one that needs tau takes the space's tau unless it stored its own."""

    @register_scorer
    class Scaled(AmbiguityScorer):
        name = "scaled"
        needs_tau = True

        def __init__(self, prototypes=None, threshold=None, tau=None, scale: float = 1.0) -> None:
            super().__init__(prototypes, threshold)
            self.tau, self.scale = tau, float(scale)

        def params(self) -> dict:
            return {"scale": self.scale}

        def _raw(self, z: np.ndarray) -> np.ndarray:
            return -self.scale * z[:, 0] + (self.tau or 0.0)

    try:
        s = Scaled(None, None, tau=0.25, scale=3.0)
        codes = np.array([[1.0, 0.0], [0.1, 0.0], [2.0, 1.0], [0.0, 1.0]])
        s.calibrate(codes, np.array([False, True, False, True]))
        back = make_scorer("scaled", None, 0.25, state=json.loads(json.dumps(s.state())))
        assert isinstance(back, Scaled) and back.scale == 3.0 and back.tau == 0.25
        assert np.allclose(back.score(codes), s.score(codes))
        with pytest.raises(Exception, match="needs the retrieval threshold tau"):
            make_scorer("scaled", None, None, state=s.state())
        count = make_scorer("count", np.eye(2), 0.9, state={"name": "count", "params": {"tau": 0.1}})
        assert count.tau == 0.1  # its stored tau wins over the space's
    finally:
        SCORERS.pop("scaled", None)
