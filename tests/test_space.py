"""Feature space: loss and miner wiring on hand-made embeddings, scorers, calibration, and training on
synthetic clustered embeddings (three look-alike pairs of instances with specific and shared labels)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from saaf.autoencoder import (
    AutoencoderConfig,
    Space,
    auroc,
    calibrate_threshold,
    make_scorer,
    run_autoencoder,
)
from saaf.autoencoder.losses import metric_loss, norm_loss, reconstruction_loss
from saaf.autoencoder.model import Autoencoder, ModelConfig
from saaf.autoencoder.scorers import CombinedScorer, CountScorer, GapScorer, NormScorer
from saaf.autoencoder.train import Inputs, build_samples, label_pairs
from saaf.calibration import CalibrationConfig, fit_space, run_calibration
from saaf.io import write_json, write_npz
from saaf.pipeline import Run

D = 48


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


class Synth:
    """Three groups of two instances: group direction g_k, instance direction e_i = g_k + 0.9 u_i.

    Images: e_i plus a shared modality-gap offset and noise; specific labels: e_i plus noise; shared labels:
    g_k plus noise, given to both instances of the group. ``held_out`` gives new wordings of both kinds.
    """

    def __init__(self, seed: int = 0, views: int = 12, n_spec: int = 6, n_shared: int = 4) -> None:
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.groups = _unit(rng.normal(size=(3, D)))
        self.inst = _unit(np.repeat(self.groups, 2, 0) + 0.9 * _unit(rng.normal(size=(6, D))))
        self.ids = np.arange(1, 7)
        gap = _unit(rng.normal(size=D))
        feats, tids, frames, areas = [], [], [], []
        for i, tid in enumerate(self.ids):
            for v in range(views):
                feats.append(_unit(self.inst[i] + 0.8 * gap + 0.25 * _unit(rng.normal(size=D))))
                tids.append(tid)
                frames.append(v * 8 + 1 + (v % 7))  # never a held-out view (index % 8 == 0)
                areas.append(1000 + 10 * v)
        self.image = {
            "feats": np.stack(feats),
            "track_ids": np.array(tids, np.int32),
            "frame_idx": np.array(frames, np.int32),
            "areas": np.array(areas, np.int32),
        }
        texts, tfeats, instances = [], [], {int(t): [] for t in self.ids}
        shared: dict[str, list[int]] = {}
        for i, tid in enumerate(self.ids):
            for k in range(n_spec):
                t = f"thing {tid} wording {k}"
                texts.append(t)
                tfeats.append(_unit(self.inst[i] + 0.35 * _unit(rng.normal(size=D))))
                instances[int(tid)].append({"text": t, "level": "specific"})
        for g in range(3):
            members = [int(self.ids[2 * g]), int(self.ids[2 * g + 1])]
            for k in range(n_shared):
                t = f"group {g} wording {k}"
                texts.append(t)
                tfeats.append(_unit(self.groups[g] + 0.35 * _unit(rng.normal(size=D))))
                shared[t] = members
                for m in members:
                    instances[m].append({"text": t, "level": "category"})
        self.text = {"texts": np.array(texts), "feats": np.stack(tfeats)}
        self.labels = {
            "backend": "synthetic-test",
            "simulated": True,
            "instances": [{"track_id": t, "labels": labs} for t, labs in instances.items()],
            "shared": shared,
        }

    def inputs(self) -> Inputs:
        table = {str(t): f for t, f in zip(self.text["texts"], self.text["feats"], strict=True)}
        return Inputs(self.image, table, self.labels, True)

    def held_out(self, n: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """New wordings: ``feats [M, D]``, ``ambiguous [M]``, ``target id [M]`` (-1 when ambiguous)."""
        rng = np.random.default_rng(123)
        feats, amb, ids = [], [], []
        for i, tid in enumerate(self.ids):
            for _ in range(n):
                feats.append(_unit(self.inst[i] + 0.35 * _unit(rng.normal(size=D))))
                amb.append(False)
                ids.append(tid)
        for g in range(3):
            for _ in range(n):
                feats.append(_unit(self.groups[g] + 0.35 * _unit(rng.normal(size=D))))
                amb.append(True)
                ids.append(-1)
        return np.stack(feats), np.array(amb), np.array(ids)


def make_run(tmp_path, synth: Synth) -> Run:
    scene = tmp_path / "scene"
    scene.mkdir()
    run = Run.create(tmp_path / "run", scene)

    def features(out, work):
        write_npz(out / "image.npz", **synth.image)
        write_npz(out / "text.npz", **synth.text)
        write_json(out / "features.json", {"encoder": "synthetic-test", "dim": D, "simulated": True})

    def labels(out, work):
        write_json(out / "labels.json", synth.labels)

    run.run_stage("features", {}, [], features)
    run.run_stage("labels", {}, [], labels)
    return run


# ---- loss and miner on hand-made embeddings -----------------------------------------------------------


def _at_cos(c: float) -> torch.Tensor:
    """Two 2-D unit codes with cosine ``c``."""
    return torch.tensor([[1.0, 0.0], [c, float(np.sqrt(1 - c * c))]])


def test_negative_pair_above_margin_is_penalised_below_is_not():
    lmc = metric_loss(neg_margin=0.5)
    classes = torch.tensor([0, 1])
    assert float(lmc(_at_cos(0.8), classes)) == pytest.approx(0.3, abs=1e-5)  # relu(0.8 - 0.5)
    assert float(lmc(_at_cos(0.2), classes)) == pytest.approx(0.0, abs=1e-7)
    assert float(lmc(_at_cos(-0.9), classes)) == pytest.approx(0.0, abs=1e-7)


def test_positive_pair_term_is_one_minus_cosine_and_ignores_scale():
    lmc = metric_loss(neg_margin=0.5)
    classes = torch.tensor([3, 3])
    assert float(lmc(_at_cos(0.6), classes)) == pytest.approx(0.4, abs=1e-5)
    assert float(lmc(5.0 * _at_cos(0.6), classes)) == pytest.approx(0.4, abs=1e-5)
    z = (3.0 * _at_cos(0.6)).requires_grad_()
    lmc(z, classes).backward()
    radial = (z.grad * z.detach()).sum(1)  # the cosine loss has no gradient along |z| (DESIGN.md §7)
    assert torch.allclose(radial, torch.zeros(2), atol=1e-6)


def test_miner_keeps_violating_pairs_only():
    lmc = metric_loss(neg_margin=0.5)
    ang = torch.tensor([0.0, 0.3, 1.2, 2.5])  # cos(0.3)=0.955, cos(0.9)=0.62, cos(1.2)=0.36
    z = torch.stack([torch.cos(ang), torch.sin(ang)], 1)
    classes = torch.tensor([0, 0, 1, 2])
    a1, p, a2, n = lmc.miner(z, classes)
    pos = {(int(a), int(b)) for a, b in zip(a1, p, strict=True)}
    neg = {(int(a), int(b)) for a, b in zip(a2, n, strict=True)}
    assert pos == {(0, 1), (1, 0)}  # cosine 0.955 < 1: kept
    assert neg == {(1, 2), (2, 1)}  # only cos(0.9) = 0.62 exceeds M = 0.5
    expected = (1 - np.cos(0.3)) + (np.cos(0.9) - 0.5)
    assert float(lmc(z, classes)) == pytest.approx(expected, abs=1e-5)


def test_norm_and_reconstruction_terms():
    z = torch.tensor([[0.3, 0.0], [1.0, 0.0], [3.0, 0.0], [1.5, 0.0]])
    shared = torch.tensor([True, True, False, False])
    # shared: relu(0.3-0.5)=0, relu(1-0.5)=0.5; single: relu(2-3)=0, relu(2-1.5)=0.5
    assert float(norm_loss(z, shared)) == pytest.approx(1.0 / 4, abs=1e-6)
    f = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    assert float(reconstruction_loss(f, f)) == pytest.approx(0.0, abs=1e-6)
    assert float(reconstruction_loss(f, -f)) == pytest.approx(2.0 + 2.0, abs=1e-5)


def test_model_shapes_and_langsplat_codes_are_unit_length():
    torch.manual_seed(0)
    m = Autoencoder(ModelConfig(in_dim=D, code_dim=3)).eval()
    x = torch.randn(5, D)
    z, rec = m(x)
    assert z.shape == (5, 3) and rec.shape == (5, D)
    assert m.encoder[-1].out_features == 3 and isinstance(m.encoder[1], torch.nn.BatchNorm1d)
    dims = [layer.out_features for layer in m.decoder if isinstance(layer, torch.nn.Linear)]
    assert dims == [16, 32, 64, 128, 256, 256, D]
    ml = Autoencoder(ModelConfig(in_dim=D, code_dim=3, normalize_code=True)).eval()
    assert torch.allclose(ml.encode(x).norm(dim=1), torch.ones(5), atol=1e-5)


# ---- calibration and scorers ---------------------------------------------------------------------------


@pytest.mark.numeric
def test_calibrate_threshold_on_separable_and_overlapping_scores():
    rng = np.random.default_rng(0)
    neg, pos = rng.normal(0.0, 1.0, 300), rng.normal(3.0, 1.0, 100)
    s = np.concatenate([neg, pos])
    y = np.r_[np.zeros(300, bool), np.ones(100, bool)]
    thr = calibrate_threshold(s, y)
    assert 1.0 < thr.threshold < 2.0  # equal spreads: the balanced cut is near the midpoint 1.5
    pred = s > thr.threshold
    bacc = 0.5 * (pred[y].mean() + (~pred[~y]).mean())
    assert thr.value == pytest.approx(bacc)
    brute = np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg])
    assert thr.auroc == pytest.approx(brute)
    sep = calibrate_threshold(np.r_[0.1, 0.2, 0.9, 1.0], np.r_[False, False, True, True])
    assert sep.threshold == pytest.approx(0.55) and sep.value == 1.0 and sep.auroc == 1.0
    acc = calibrate_threshold(s, y, criterion="accuracy")
    assert acc.threshold > thr.threshold  # plain accuracy favours the larger (negative) group
    assert auroc(-s, y) == pytest.approx(1 - brute)


@pytest.mark.numeric
def test_scorers_on_hand_made_codes():
    protos = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    codes = np.array([[2.0, 0.0, 0.0], [0.2, 0.2, 0.0], [1.0, 0.9, 0.0], [0.0, 0.0, 3.0]])
    amb = np.array([False, True, True, False])
    norm = NormScorer()
    assert np.allclose(norm.score(codes), -np.linalg.norm(codes, axis=1))
    gap = GapScorer(protos)
    g = gap.score(codes)
    assert g[0] == pytest.approx(-1.0) and g[1] == pytest.approx(0.0)
    assert g[2] > g[0] and g[2] > g[3]
    count = CountScorer(protos, tau=0.5)
    assert count.score(codes).tolist() == [1.0, 2.0, 2.0, 1.0]
    for s in (norm, gap, count, CombinedScorer(protos)):
        thr = s.calibrate(codes, amb)
        assert thr.auroc == 1.0 and thr.value == 1.0
        assert s.is_ambiguous(codes).tolist() == amb.tolist()
        restored = make_scorer(s.name, protos, 0.5, state=json.loads(json.dumps(s.state())))
        assert np.allclose(restored.score(codes), s.score(codes))
        assert restored.threshold.threshold == s.threshold.threshold
    norm.set_threshold(-0.1)  # hand override: only codes shorter than 0.1 are ambiguous now
    assert not norm.is_ambiguous(codes).any()
    assert NormScorer(threshold=norm.threshold).mu == pytest.approx(0.1)


# ---- samples and training on synthetic clustered embeddings ----------------------------------------------


def test_shared_label_is_a_sample_of_each_instance_and_label_sets():
    syn = Synth(views=3, n_spec=2, n_shared=1)
    pairs = label_pairs(syn.labels)
    g0 = [p for p in pairs if p[0] == "group 0 wording 0"]
    assert sorted(tid for _, tid, _ in g0) == [1, 2] and all(sh for *_, sh in g0)
    s = build_samples(syn.inputs(), AutoencoderConfig(labels="multiple").resolved())
    assert int((~s.is_text).sum()) == 18 and int(s.is_text.sum()) == 6 * 2 + 3 * 2
    assert int(s.shared.sum()) == 6
    spec = build_samples(syn.inputs(), AutoencoderConfig(labels="specific").resolved())
    assert int(spec.is_text.sum()) == 12 and not spec.shared.any()
    none = build_samples(syn.inputs(), AutoencoderConfig(labels="none").resolved())
    assert int(none.is_text.sum()) == 0
    ex = build_samples(syn.inputs(), AutoencoderConfig(exclude_labels=("group 0 wording 0",)).resolved())
    assert "group 0 wording 0" not in ex.texts


@pytest.mark.numeric
def test_training_is_deterministic_for_a_seed():
    syn = Synth(views=4, n_spec=2, n_shared=1)
    cfg = AutoencoderConfig(epochs=15, seed=3)
    a, _ = fit_space(syn.inputs(), cfg, progress=False)
    b, _ = fit_space(syn.inputs(), cfg, progress=False)
    c, _ = fit_space(syn.inputs(), AutoencoderConfig(epochs=15, seed=4), progress=False)
    x = syn.image["feats"]
    assert np.array_equal(a.encode(x), b.encode(x))
    assert not np.allclose(a.encode(x), c.encode(x))


@pytest.fixture(scope="module")
def trained():
    syn = Synth(seed=0)
    space, history = fit_space(
        syn.inputs(), AutoencoderConfig(epochs=150, code_dim=8, seed=0), progress=False
    )
    return syn, space, history


SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def trained_seeds(trained):
    """The space of ``trained`` (seed 0) and of two more training seeds on the same samples."""
    syn, space, _ = trained
    more = [
        fit_space(syn.inputs(), AutoencoderConfig(epochs=150, code_dim=8, seed=s), progress=False)[0]
        for s in SEEDS[1:]
    ]
    return syn, [space, *more]


@pytest.mark.numeric
def test_image_codes_cluster_by_instance(trained):
    syn, space, history = trained
    z = space.encode(syn.image["feats"])
    zn = z / np.linalg.norm(z, axis=1, keepdims=True)
    cos = zn @ zn.T
    same = syn.image["track_ids"][:, None] == syn.image["track_ids"][None, :]
    off = ~np.eye(len(z), dtype=bool)
    assert cos[same & off].mean() >= 0.9
    assert cos[~same].mean() <= 0.3
    losses = [e["loss"] for e in history["epochs"]]
    assert history["averaged_epochs"] == [112, 150]  # the last quarter's weights, averaged
    assert losses[-1] < 0.5 * losses[0]


@pytest.mark.numeric
def test_held_out_wordings_ambiguity_and_retrieval(trained_seeds):
    """Per seed for the norm and combined scorers and retrieval; over seeds for the gap scorer, whose
    held-out AUROC is a coin toss per seed on these samples (0.69-1.0 over 12 trainings, on either CPU
    kernel) while its median is not."""
    syn, spaces = trained_seeds
    feats, amb, ids = syn.held_out()
    gap_auroc, gap_accuracy = [], []
    for seed, space in zip(SEEDS, spaces, strict=True):
        q = space.encode(feats)
        for name in ("norm", "gap", "combined"):
            s = space.scorer_named(name)
            a, acc = auroc(s.score(q), amb), (s.is_ambiguous(q) == amb).mean()
            if name == "gap":
                gap_auroc.append(a)
                gap_accuracy.append(acc)
                assert a >= 0.65, (seed, a)  # never near chance
            else:
                assert a >= 0.9 and acc >= 0.85, (seed, name, a, acc)
        sim = space.similarity(q[~amb])
        top1 = space.prototypes.track_ids[np.argmax(sim, 1)]
        assert (top1 == ids[~amb]).mean() >= 0.9, seed
        assert -1.0 < space.tau < 1.0
    assert np.median(gap_auroc) >= 0.9 and np.median(gap_accuracy) >= 0.85, (gap_auroc, gap_accuracy)


@pytest.mark.numeric
def test_norm_term_shrinks_shared_label_codes():
    syn = Synth(seed=1, views=6, n_spec=3, n_shared=2)
    inp = syn.inputs()
    norms = {}
    for w in (0.0, 2.0):
        space, _ = fit_space(
            inp, AutoencoderConfig(epochs=80, code_dim=3, norm_weight=w, seed=0), progress=False
        )
        cal = space.calibration["labels"]
        n, a = np.array(cal["norms"]), np.array(cal["ambiguous"])
        norms[w] = (np.median(n[a]), np.median(n[~a]))
    assert norms[2.0][0] < 0.8 and norms[2.0][1] > 1.6
    assert norms[2.0][0] / norms[2.0][1] < norms[0.0][0] / norms[0.0][1]


# ---- the stage, the artifacts and the CLI ---------------------------------------------------------------


def test_run_autoencoder_writes_artifacts_skips_and_reloads(tmp_path):
    syn = Synth(seed=2, views=6, n_spec=3, n_shared=2)
    run = make_run(tmp_path, syn)
    cfg = AutoencoderConfig(epochs=20, seed=0)
    res = run_autoencoder(run, cfg)
    assert not res.skipped and not run_calibration(run).skipped
    d = tmp_path / "run" / "autoencoder"
    for f in ("model.pt", "history.json", "prototypes.npz"):
        assert (d / f).is_file(), f
    cal = json.loads((tmp_path / "run" / "calibration" / "calibration.json").read_text())
    assert cal["scorer"] == "norm" and set(cal["scorers"]) == {"norm", "gap", "count", "combined"}
    assert len(cal["tau"]["curve"]["thresholds"]) > 2 and cal["scorers"]["norm"]["threshold"]["threshold"] < 0
    assert not {"threshold", "mu", "train_label_fit"} & set(cal)  # each value once: in scorers[name]
    assert run_autoencoder(run, cfg).skipped and run_calibration(run).skipped
    sp = Space.load(d)
    assert sp.code_dim == 8 and sp.variant == "saaf" and sp.prototypes.codes.shape == (6, 8)
    x = syn.image["feats"][:5]
    zt = sp.encode(torch.from_numpy(x))
    assert isinstance(zt, torch.Tensor) and np.allclose(zt.numpy(), sp.encode(x), atol=1e-6)
    assert sp.decode(sp.encode(x)).shape == (5, D)
    assert sp.ambiguity(sp.encode(x)).shape == (5,)
    manual = run_calibration(run, CalibrationConfig(threshold=123.0))
    assert not manual.skipped and not Space.load(d).scorer.is_ambiguous(sp.encode(x)).any()

    base = run_autoencoder(
        run, AutoencoderConfig(variant="langsplat", epochs=20, out_name="autoencoder_langsplat")
    )
    assert run_calibration(run, CalibrationConfig(autoencoder="autoencoder_langsplat")).dir.name == (
        "calibration_langsplat"
    )
    ls = Space.load(base.dir)
    z = ls.encode(x)
    assert ls.variant == "langsplat" and z.shape == (5, 3)
    assert np.allclose(np.linalg.norm(z, axis=1), 1.0, atol=1e-5)
    assert ls.scorer.name == "gap" and "norm" not in ls.calibration["scorers"]


def test_cli_autoencoder_and_space_plots(tmp_path):
    from typer.testing import CliRunner

    from saaf.app.cli import app

    syn = Synth(seed=3, views=4, n_spec=2, n_shared=1)
    make_run(tmp_path, syn)
    runner = CliRunner()
    r = runner.invoke(app, ["autoencoder", str(tmp_path / "run"), "--variant", "paper", "--epochs", "10"])
    assert r.exit_code == 0, r.output
    assert "paper d=3" in r.output
    r = runner.invoke(app, ["calibration", str(tmp_path / "run")])
    assert r.exit_code == 0 and "scorer norm" in r.output, r.output
    assert Space.load(tmp_path / "run" / "autoencoder").code_dim == 3
    r = runner.invoke(app, ["space", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    for f in ("ambiguity.png", "codes.png"):
        png = tmp_path / "run" / "autoencoder" / "plots" / f
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    r = runner.invoke(app, ["autoencoder", str(tmp_path / "run"), "--variant", "nope"])
    assert r.exit_code != 0 and "unknown variant" in str(r.exception)


def test_shared_labels_can_be_kept_out_of_the_metric_loss(monkeypatch):
    """The metric loss sees every sample but the shared-label ones when they are kept out (it used to
    check only that the two settings train different codes, which any change to training passes)."""
    import saaf.autoencoder.train as train

    seen: list[torch.Tensor] = []
    real = train.metric_loss

    def spy(*args, **kwargs):
        lmc = real(*args, **kwargs)

        def call(codes, classes):
            seen.append(codes.detach().clone())
            return lmc(codes, classes)

        return call

    monkeypatch.setattr(train, "metric_loss", spy)
    syn = Synth(seed=4, views=4, n_spec=2, n_shared=2)
    samples = build_samples(syn.inputs(), AutoencoderConfig().resolved())
    n, n_shared = len(samples.feats), int(samples.shared.sum())
    rows = {}
    for shared_in in (True, False):
        seen.clear()
        cfg = AutoencoderConfig(epochs=3, seed=0, code_dim=8, batch_size=16, shared_in_metric=shared_in)
        train.train_model(samples, cfg, progress=False)
        rows[shared_in] = sum(len(c) for c in seen)
    assert n_shared == 12 and rows[True] == 3 * n and rows[False] == 3 * (n - n_shared)
    monkeypatch.setattr(train, "metric_loss", real)
    cfg = AutoencoderConfig(epochs=8, seed=0, code_dim=8, shared_in_metric=True)
    a, _ = fit_space(syn.inputs(), cfg, progress=False)
    b, _ = fit_space(
        syn.inputs(), AutoencoderConfig(epochs=8, seed=0, code_dim=8, shared_in_metric=False), progress=False
    )
    assert b.config["shared_in_metric"] is False and a.config["shared_in_metric"] is True
    assert AutoencoderConfig().resolved().shared_in_metric is False
    assert AutoencoderConfig(variant="paper").resolved().shared_in_metric is True


def _with_mislabelled_surface(syn: Synth, kind: str | None) -> Inputs:
    """``syn`` plus a surface track 7 (its own image direction) labelled "surface k" and, by a labeller's
    error, with every specific label of instance 1; ``kind`` is what labels.json says track 7 is."""
    rng = np.random.default_rng(9)
    bg = _unit(rng.normal(size=D))
    n = 12
    image = {
        "feats": np.concatenate([syn.image["feats"], _unit(bg + 0.25 * _unit(rng.normal(size=(n, D))))]),
        "track_ids": np.concatenate([syn.image["track_ids"], np.full(n, 7, np.int32)]),
        "frame_idx": np.concatenate([syn.image["frame_idx"], np.arange(n, dtype=np.int32) * 8 + 3]),
        "areas": np.concatenate([syn.image["areas"], np.full(n, 5000, np.int32)]),
    }
    table = {str(t): f for t, f in zip(syn.text["texts"], syn.text["feats"], strict=True)}
    surface = [{"text": f"surface {k}", "level": "supercategory"} for k in range(3)]
    for k in range(3):
        table[f"surface {k}"] = _unit(bg + 0.35 * _unit(rng.normal(size=D)))
    wrong = [lab for lab in syn.labels["instances"][0]["labels"] if lab["level"] == "specific"]
    inst7 = {"track_id": 7, "labels": surface + wrong} | ({"kind": kind} if kind else {})
    labels = dict(syn.labels, instances=[*syn.labels["instances"], inst7])
    return Inputs(image, table, labels, True)


@pytest.mark.numeric
def test_a_wrong_label_on_a_background_track_does_not_make_a_specific_query_ambiguous():
    syn = Synth(seed=5, views=8, n_spec=4, n_shared=2)
    wrong = [f"thing 1 wording {k}" for k in range(4)]
    feats, amb, ids = syn.held_out()
    held = feats[ids == 1]  # new wordings of instance 1, the mislabelled one
    cfg = AutoencoderConfig(epochs=100, code_dim=8, seed=0)
    flagged = {}
    for kind in ("background", None):
        inp = _with_mislabelled_surface(syn, kind)
        pairs = label_pairs(inp.labels)
        owners = {tid for t, tid, _ in pairs if t in wrong}
        space, _ = fit_space(inp, cfg, progress=False)
        table = np.stack([inp.text_index[t] for t in wrong])
        s = space.scorer
        flagged[kind] = (s.is_ambiguous(space.encode(table)), s.is_ambiguous(space.encode(held)))
        if kind == "background":
            # The surface's copies are no samples and no evidence of sharing: instance 1's texts stay its.
            assert owners == {1} and not any(sh for t, _, sh in pairs if t in wrong)
            top1 = space.prototypes.track_ids[np.argmax(space.similarity(space.encode(held)), 1)]
            assert (top1 == 1).all()
        else:  # the same labels read as an object's: shared by two tracks, so trained as ambiguous
            assert owners == {1, 7} and all(sh for t, _, sh in pairs if t in wrong)
    assert not flagged["background"][0].any() and flagged["background"][1].mean() <= 0.25
    assert flagged[None][0].all()  # without the track's kind the same error flips the query


def test_scorer_registry_one_class_one_line():
    from saaf.autoencoder.scorers import SCORERS, AmbiguityScorer, get_scorer, register_scorer
    from saaf.errors import SaafError

    assert list(SCORERS) == ["norm", "gap", "count", "combined"]
    assert get_scorer("gap") is GapScorer and SCORERS["norm"].uses_norm and SCORERS["count"].needs_tau
    with pytest.raises(SaafError, match="unknown scorer 'nope'; choose one of norm, gap, count, combined"):
        get_scorer("nope")

    @register_scorer
    class FirstCoordinate(AmbiguityScorer):  # a new scorer: one class + one registration line
        name = "first"

        def _raw(self, z: np.ndarray) -> np.ndarray:
            return -z[:, 0]

    try:
        codes = np.array([[2.0, 0.0], [0.1, 1.0], [3.0, 1.0], [0.2, 0.0]])
        amb = np.array([False, True, False, True])
        s = make_scorer("first")
        assert s.calibrate(codes, amb).value == 1.0
        restored = make_scorer("ignored", state=json.loads(json.dumps(s.state())))
        assert isinstance(restored, FirstCoordinate) and restored.is_ambiguous(codes).tolist() == amb.tolist()
        with pytest.raises(ValueError, match="registered already"):
            register_scorer(type("Other", (AmbiguityScorer,), {"name": "first"}))
    finally:
        SCORERS.pop("first", None)


@pytest.mark.numeric
def test_decide_scores_once_with_the_active_scorer_threshold_and_tau(trained):
    import copy

    from saaf.calibration.decision import Decision
    from saaf.errors import SaafError

    syn, space, _ = trained
    feats, amb, _ = syn.held_out()
    q = space.encode(feats)
    d = Decision.of(space, "scorer").decide(space.ambiguity(q))  # the paper's rule: the scorer alone
    assert (d.scorer, d.threshold, d.tau) == (space.scorer.name, space.threshold, space.tau)
    assert np.array_equal(d.score, space.scorer.score(q))
    assert np.array_equal(d.ambiguous, d.score > d.threshold)
    assert (d.ambiguous == amb).mean() >= 0.85 and len(d) == len(q)
    one = Decision.of(space, "scorer").decide(space.ambiguity(q[0]))  # a single code [d]
    assert len(one) == 1 and one.at(0) == json.loads(json.dumps(d.at(0)))
    assert set(d.at(0)) == {"scorer", "threshold", "tau", "score", "ambiguous"}
    other = copy.copy(space)
    other._scorers = {}
    other.use_scorer("gap", threshold=-0.5)  # a hand-set threshold is the decision's threshold
    g = Decision.of(other, "scorer").decide(other.ambiguity(q))
    assert (g.scorer, g.threshold) == ("gap", -0.5) and np.array_equal(g.ambiguous, g.score > -0.5)
    with pytest.raises(SaafError, match="no retrieval threshold tau"):  # named, not a KeyError
        Decision.of(Space(space.trained, {**space.calibration, "tau": {}}), "scorer")


def test_fit_with_only_a_new_threshold_reruns_only_the_calibration(small_run, tmp_path):
    """``saaf fit --autoencoder.threshold X`` on a fitted run: the calibration stage reruns (seconds), the
    autoencoder is not retrained, the field is skipped, and queries read the new threshold."""
    import shutil
    from dataclasses import replace

    from saaf.app.fit import fit
    from saaf.app.presets import preset_config
    from saaf.query import QueryConfig

    run_dir = tmp_path / "run"
    shutil.copytree(small_run, run_dir)
    scene = Run.open(run_dir).scene_root
    before = {
        s: (run_dir / s / f).read_bytes() for s, f in (("autoencoder", "model.pt"), ("field", "language.pt"))
    }

    def answer(decision: str):
        # "scorer": the space's own verdict, the threshold this test moves
        lf = QueryConfig(decision=decision).setup(run_dir)
        return lf.query("apple")

    old, old_fused = answer("scorer"), answer("fused")
    cfg = preset_config("offline", fast_mode=True)
    cfg = replace(cfg, calibration=replace(cfg.calibration, threshold=old.score + 1.0))
    results = {r.name: r for r in fit(scene, run_dir, config=cfg)}
    assert all(results[s].skipped for s in ("splat", "tracks", "labels", "features", "autoencoder", "field"))
    assert not results["calibration"].skipped
    assert {
        s: (run_dir / s / f).read_bytes() for s, f in (("autoencoder", "model.pt"), ("field", "language.pt"))
    } == before
    new, new_fused = answer("scorer"), answer("fused")
    assert new.threshold == old.score + 1.0 and new.score == old.score and not new.ambiguous
    # the fused decision measures the scorer from its (now higher) cut: the query reads as less ambiguous
    assert new_fused.score < old_fused.score


def test_a_calibration_without_its_scorer_is_one_error_naming_the_file(tmp_path, monkeypatch):
    """A calibration.json that reads but lacks 'scorer' (hand-edited, or another tool's) is a SaafError
    naming the file, not a KeyError deep in Space."""
    from saaf.autoencoder import space as space_module
    from saaf.errors import SaafError
    from saaf.io import write_json

    monkeypatch.setattr(space_module.TrainedModel, "load", classmethod(lambda cls, path: None))
    write_json(tmp_path / "calibration.json", {"tau": {"threshold": 0.5}})
    with pytest.raises(SaafError, match="holds no 'scorer'") as e:
        space_module.Space.load(tmp_path / "autoencoder", calibration=tmp_path)
    assert "calibration.json" in str(e.value)
