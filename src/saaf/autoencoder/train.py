"""Training the feature space: samples from the features and labels stages, the training loop, prototypes.

Samples are the image features of every (track, frame) and the text feature of every (label, track) pair,
with the track id as class: a label shared by k object tracks is a sample of each of them (its conflicting
classes are what the paper relies on to pull ambiguous text towards the origin); background tracks' copies
of object labels are left out (``label_pairs``). A fragment track (labels.json ``part_of``) is its root's
class: its image rows and labels are the root's samples (``saaf.labels.base.part_roots``).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from saaf.autoencoder.losses import metric_loss, norm_loss, reconstruction_loss
from saaf.autoencoder.model import Autoencoder, ModelConfig
from saaf.autoencoder.space import Prototypes
from saaf.errors import SaafError
from saaf.features.stage import read_image_features, read_text_features, text_table
from saaf.hub import check_device
from saaf.io import read_json, read_torch, write_torch
from saaf.labels.base import label_owners, part_roots, read_labels
from saaf.pipeline import Run, check_out_name, check_range, option_name

VARIANTS = ("saaf", "paper", "langsplat")
LABEL_SETS = ("none", "specific", "multiple")

# Per-variant defaults for the options left as None in AutoencoderConfig (and, for "scorer", in the
# calibration stage's CalibrationConfig). "saaf" is the setting chosen by benchmarks/space_bench.py on
# held-out paraphrases; "paper" is the paper's exact method (d = 3, norm test); "langsplat" is the
# reconstruction-only baseline with unit-length codes.
VARIANT_DEFAULTS: dict[str, dict[str, Any]] = {
    "saaf": {
        "code_dim": 8,
        "scorer": "norm",
        "norm_weight": 1.0,
        "metric_weight": 1.0,
        # 200, not 60: at 60 epochs synthetic seed 2 (three balls, two cans) stays undertrained — held-out
        # object mIoU 0.48 and AUROC 0.85 in benchmarks/pipeline_bench.py, 0.81 and 0.95 at 200.
        "epochs": 200,
        "batch_size": 256,
        "shared_in_metric": False,
        "keep": "average",
    },
    "paper": {
        "code_dim": 3,
        "scorer": "norm",
        "norm_weight": 0.0,
        "metric_weight": 1.0,
        "epochs": 500,
        "batch_size": 1024,
        "shared_in_metric": True,
        "keep": "lowest-loss",  # the paper keeps the epoch with the lowest loss
    },
    "langsplat": {
        "code_dim": 3,
        "scorer": "gap",
        "norm_weight": 0.0,
        "metric_weight": 0.0,
        "epochs": 500,
        "batch_size": 1024,
        "shared_in_metric": True,
        "keep": "lowest-loss",  # LangSplat's autoencoder keeps its best-loss checkpoint
    },
}
# Which weights training returns: the average of the last epochs, or the lowest-loss epoch's.
KEEPS = ("average", "lowest-loss")


@dataclass
class AutoencoderConfig:
    """Configuration of the autoencoder stage. ``None`` fields take the variant's default."""

    variant: str = "saaf"  # saaf (measured best) | paper (d=3, norm test) | langsplat (reconstruction only)
    code_dim: int | None = None  # d; saaf 8, paper and langsplat 3
    labels: str = "multiple"  # label set used for training: none | specific | multiple (paper's ablation)
    epochs: int | None = None  # paper and langsplat 500; saaf 200 (pipeline_bench, seed 2)
    lr: float = 0.007  # Adam, the paper's learning rate
    batch_size: int | None = None  # paper 1024; saaf 256 (more steps per epoch, cheaper mining)
    neg_margin: float = 0.5  # M: negative pairs are penalised by relu(s - M)
    recon_weight: float = 1.0  # lambda of L_reconst
    metric_weight: float | None = None  # weight of L_lmc; 0 for langsplat
    norm_weight: float | None = None  # weight of the explicit norm term; saaf 1.0, paper 0
    shared_in_metric: bool | None = None  # shared-label samples in L_lmc: paper True; saaf False (measured)
    keep: str | None = None  # returned weights: average (saaf) | lowest-loss (paper, langsplat)
    norm_shared_max: float = 0.5  # the norm term pulls shared-label codes below this norm
    norm_single_min: float = 2.0  # ... and holds single-instance codes above this one
    exclude_labels: tuple[str, ...] = ()  # label texts kept out of training and calibration
    seed: int = 0  # seeds the initialisation and the batch order
    out_name: str = "autoencoder"  # run sub-folder, e.g. autoencoder_langsplat for a baseline
    checkpoint_every: int = 50  # epochs between resumable checkpoints in the stage's work_dir
    device: str = "cpu"  # torch device of training (cpu, cuda, cuda:1); the saved model is on the CPU

    def __post_init__(self) -> None:
        # Options are checked before the stage touches the run: a NaN or negative value would otherwise
        # train a degenerate space that replaces a good one, and --out-name could name another stage.
        check_out_name(self.out_name, "autoencoder")
        for name, lo, above, hi, integer in (
            ("code_dim", 1, None, 4096, True), ("epochs", 1, None, None, True), ("lr", None, 0, None, False),
            ("batch_size", 2, None, None, True), ("neg_margin", -1, None, 1, False),
            ("recon_weight", 0, None, None, False), ("metric_weight", 0, None, None, False),
            ("norm_weight", 0, None, None, False), ("norm_shared_max", 0, None, None, False),
            ("norm_single_min", 0, None, None, False),
            ("seed", 0, None, None, True), ("checkpoint_every", 1, None, None, True),
        ):  # fmt: skip
            check_range(option_name(name), getattr(self, name), lo, hi, above=above, integer=integer)
        check_device(self.device, "--device")

    def resolved(self) -> AutoencoderConfig:
        """A copy with every variant default filled in, validated."""
        if self.variant not in VARIANTS:
            raise SaafError(
                "--variant", f"unknown variant {self.variant!r}; choose one of {', '.join(VARIANTS)}"
            )
        if self.labels not in LABEL_SETS:
            raise SaafError(
                "--labels", f"unknown label set {self.labels!r}; choose one of {', '.join(LABEL_SETS)}"
            )
        d = VARIANT_DEFAULTS[self.variant]
        out = replace(
            self,
            code_dim=d["code_dim"] if self.code_dim is None else self.code_dim,
            norm_weight=d["norm_weight"] if self.norm_weight is None else self.norm_weight,
            metric_weight=d["metric_weight"] if self.metric_weight is None else self.metric_weight,
            epochs=d["epochs"] if self.epochs is None else self.epochs,
            batch_size=d["batch_size"] if self.batch_size is None else self.batch_size,
            shared_in_metric=d["shared_in_metric"]
            if self.shared_in_metric is None
            else self.shared_in_metric,
            keep=d["keep"] if self.keep is None else self.keep,
            exclude_labels=tuple(self.exclude_labels),
        )
        if out.keep not in KEEPS:
            raise SaafError("--keep", f"unknown choice {out.keep!r}; choose one of {', '.join(KEEPS)}")
        if out.epochs < 1 or out.batch_size < 2:
            raise SaafError("--epochs/--batch-size", "need at least one epoch and batches of two or more")
        if out.code_dim < 1:
            raise SaafError("--code-dim", f"must be >= 1, got {out.code_dim}")
        return out

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["exclude_labels"] = list(self.exclude_labels)
        return d


@dataclass
class Samples:
    """Training samples: ``feats [N, D]``, ``classes [N]`` (track ids), ``is_text [N]``, ``shared [N]``
    (a text shared by several tracks), ``texts`` (None for images), ``frame_idx [N]`` (-1 for texts)."""

    feats: np.ndarray
    classes: np.ndarray
    is_text: np.ndarray
    shared: np.ndarray
    texts: list[str | None]
    frame_idx: np.ndarray
    areas: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass
class Inputs:
    """What the stage reads: image rows, text table and the label file."""

    image: dict[str, np.ndarray]
    text_index: dict[str, np.ndarray]  # text -> feature [D]
    labels: dict[str, Any]
    simulated: bool


def load_inputs(run: Run) -> Inputs:
    """Read ``RUN/features/{image,text}.npz``, ``features.json`` and ``RUN/labels/labels.json``."""
    fdir = run.require("features")
    ldir = run.require("labels")
    image = read_image_features(fdir)
    text = read_text_features(fdir)
    meta = read_json(fdir / "features.json") if (fdir / "features.json").is_file() else {}
    labels = read_labels(ldir)
    return Inputs(image, text_table(text), labels, bool(meta.get("simulated", False)))


def label_pairs(
    labels: dict[str, Any], label_set: str = "multiple", exclude: tuple[str, ...] = ()
) -> list[tuple[str, int, bool]]:
    """(text, track id, shared) for every label of every instance in ``labels.json``, deduplicated.

    ``label_set`` "specific" keeps only level-"specific" labels, "none" keeps none. Sharing is counted
    among the text's owners (``saaf.labels.base.label_owners``): a background track's copy of an object
    track's label is no sample at all, since training it would pull the object's text towards the table
    and calling it shared would make the object's query ambiguous. Track ids are roots
    (``saaf.labels.base.part_roots``): a fragment's labels are its root's, shared with nobody for that.
    """
    if label_set == "none":
        return []
    roots = part_roots(labels)
    owners = {t: set(ids) for t, ids in label_owners(labels).items()}
    background = {int(i["track_id"]) for i in labels["instances"] if i.get("kind") == "background"}
    old_shared = labels.get("shared", {}).items()
    shared_map = {t: {roots.get(int(i), int(i)) for i in ids} - background for t, ids in old_shared}
    skip = set(exclude)
    out, seen = [], set()
    for inst in labels["instances"]:
        tid = roots[int(inst["track_id"])]
        for lab in inst["labels"]:
            t = lab["text"]
            if t in skip or (label_set == "specific" and lab.get("level") != "specific"):
                continue
            if (t, tid) in seen or tid not in owners[t]:
                continue
            seen.add((t, tid))
            shared = len(owners[t] | shared_map.get(t, set())) > 1
            out.append((t, tid, shared))
    return out


def root_classes(track_ids: np.ndarray, labels: dict[str, Any]) -> np.ndarray:
    """``track_ids`` mapped to their roots (``saaf.labels.base.part_roots``; ids labels.json lacks stay)."""
    roots = part_roots(labels)
    ids = np.asarray(track_ids, np.int64)
    return np.array([roots.get(int(t), int(t)) for t in ids], np.int64).reshape(ids.shape)


def build_samples(inputs: Inputs, cfg: AutoencoderConfig) -> Samples:
    """Image rows of train views plus the (label, track) text samples of ``cfg.labels``; a fragment's
    rows are its root's class."""
    img = inputs.image
    frame = np.asarray(img["frame_idx"], np.int64)
    # image.npz holds train views only: the features stage encodes the run's split (Scene.split).
    keep = np.ones(len(frame), bool)
    feats = [np.asarray(img["feats"], np.float32)[keep]]
    classes = [root_classes(img["track_ids"], inputs.labels)[keep]]
    n_img = int(keep.sum())
    if n_img == 0:
        raise SaafError("features/image.npz", "no image features of train views to train on")
    texts: list[str | None] = [None] * n_img
    shared = [False] * n_img
    missing = []
    for t, tid, sh in label_pairs(inputs.labels, cfg.labels, cfg.exclude_labels):
        f = inputs.text_index.get(t)
        if f is None:
            missing.append(t)
            continue
        feats.append(f[None].astype(np.float32))
        classes.append(np.array([tid]))
        texts.append(t)
        shared.append(sh)
    if missing:
        raise SaafError(
            "features/text.npz", f"no text feature for {len(missing)} labels, e.g. {missing[0]!r}"
        )
    n = len(texts)
    return Samples(
        feats=np.concatenate(feats, 0),
        classes=np.concatenate(classes, 0),
        is_text=np.arange(n) >= n_img,
        shared=np.asarray(shared, bool),
        texts=texts,
        frame_idx=np.concatenate([frame[keep], -np.ones(n - n_img, np.int64)]),
        areas=np.concatenate([np.asarray(img["areas"], np.int64)[keep], np.zeros(n - n_img, np.int64)]),
    )


# Share of the final epochs whose weights are averaged into the returned model (stochastic weight averaging).
AVERAGE_FRACTION = 0.25


def _bn_layers(model: torch.nn.Module) -> list[torch.nn.BatchNorm1d]:
    return [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)]


def _recompute_batchnorm(model: Autoencoder, x: torch.Tensor, batches: int) -> None:
    """Running statistics of every BatchNorm layer re-estimated for the averaged weights: the stored ones
    belong to the last epoch's weights. A plain average over the training batches (in sample order), the
    statistics an eval-mode forward then reads."""
    layers = _bn_layers(model)
    momenta = [m.momentum for m in layers]
    for m in layers:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    model.train()
    with torch.no_grad():
        for idx in torch.arange(len(x), device=x.device).tensor_split(batches):
            if len(idx) >= 2:
                model(x[idx])
    for m, mom in zip(layers, momenta, strict=True):
        m.momentum = mom


def train_model(
    samples: Samples, cfg: AutoencoderConfig, work_dir: Path | None = None, progress: bool | None = None
) -> tuple[Autoencoder, dict[str, Any]]:
    """Train the autoencoder on ``samples``; returns the model ``cfg.keep`` names and the history.

    ``keep="lowest-loss"`` (the paper's and LangSplat's procedure) returns the lowest-loss epoch's weights.
    ``keep="average"`` (saaf's default) averages the weights of the last ``AVERAGE_FRACTION`` of the
    epochs (BatchNorm statistics re-estimated on the samples): the lowest-loss epoch is a knife edge among
    late epochs of near-equal loss (the test space's seed 0 picked epoch 144 on AVX2 kernels and 145 on
    the generic ones) whose codes carry their last batches' noise. Deterministic for a seed, a thread count
    and a device (``cfg.device``: every training tensor lives there; the returned model is on the CPU).
    ``work_dir`` holds a checkpoint every ``cfg.checkpoint_every`` epochs so an interrupted run resumes.
    ``progress=None`` shows the bar on a TTY.
    """
    cfg = cfg.resolved()
    torch.manual_seed(cfg.seed)
    mcfg = ModelConfig(
        in_dim=samples.feats.shape[1], code_dim=cfg.code_dim, normalize_code=cfg.variant == "langsplat"
    )
    dev = torch.device(cfg.device)
    model = Autoencoder(mcfg).to(dev)
    # fused: one kernel updates all 46 parameter tensors (torch's CPU default loops over them in Python,
    # ~12 % of a step's CPU time here); the same Adam, rounded in another order.
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, fused=True)
    # The batch order comes from a CPU generator on every device, so a seed gives the same batches.
    gen = torch.Generator().manual_seed(cfg.seed)
    x = torch.from_numpy(samples.feats).to(dev)
    y = torch.from_numpy(samples.classes).to(dev)
    shared = torch.from_numpy(samples.shared).to(dev)
    lmc = metric_loss(cfg.neg_margin)
    n = len(x)
    n_batches = max(1, round(n / cfg.batch_size))
    average_from = cfg.epochs - max(1, round(cfg.epochs * AVERAGE_FRACTION))
    history: list[dict[str, float]] = []
    average: list[torch.Tensor] | None = None  # running mean of the parameters since average_from
    best: dict[str, Any] = {"loss": float("inf"), "epoch": -1, "state": None}  # keep="lowest-loss"
    start = 0
    ckpt_path = None if work_dir is None else Path(work_dir) / "train.pt"
    if ckpt_path is not None and ckpt_path.is_file():
        ck = read_torch(ckpt_path)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        gen.set_state(ck["gen"])
        history, start = ck["history"], ck["epoch"]
        average = None if ck.get("average") is None else [t.to(dev) for t in ck["average"]]
        best = ck.get("best", best)
    t0 = time.perf_counter()
    bar = tqdm(
        range(start, cfg.epochs),
        desc=f"autoencoder ({cfg.variant}, d={cfg.code_dim})",
        initial=start,
        total=cfg.epochs,
        disable=None if progress is None else not progress,
    )
    for epoch in bar:
        model.train()
        perm = torch.randperm(n, generator=gen).to(dev)
        sums = {"loss": 0.0, "lmc": 0.0, "reconst": 0.0, "norm": 0.0}
        batches = 0
        # n / batch_size batches (rounded) of near-equal size: a left-over of a few samples joins the
        # others instead of costing a step of its own (1031 samples: 4 steps of 257-258, not 4 + 1 of 7).
        for idx in perm.tensor_split(n_batches):
            if len(idx) < 2:  # BatchNorm needs two samples
                continue
            xb = x[idx]
            z, rec = model(xb)
            l_rec = reconstruction_loss(xb, rec)
            if cfg.metric_weight > 0 and cfg.shared_in_metric:
                l_m = lmc(z, y[idx])
            elif cfg.metric_weight > 0:
                single = ~shared[idx]
                l_m = lmc(z[single], y[idx][single])
            else:
                l_m = z.new_zeros(())
            l_n = (
                norm_loss(z, shared[idx], cfg.norm_shared_max, cfg.norm_single_min)
                if cfg.norm_weight > 0
                else z.new_zeros(())
            )
            loss = cfg.metric_weight * l_m + cfg.recon_weight * l_rec + cfg.norm_weight * l_n
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for k, v in (("loss", loss), ("lmc", l_m), ("reconst", l_rec), ("norm", l_n)):
                sums[k] += float(v.detach())
            batches += 1
        row = {k: v / max(batches, 1) for k, v in sums.items()}
        history.append(row)
        if cfg.keep == "lowest-loss" and row["loss"] < best["loss"]:
            state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            best = {"loss": row["loss"], "epoch": epoch, "state": state}
        if cfg.keep == "average" and epoch >= average_from:
            params = [p.detach() for p in model.parameters()]
            if average is None:
                average = [p.clone() for p in params]
            else:
                k = epoch - average_from + 1
                for a, p in zip(average, params, strict=True):
                    a.add_(p - a, alpha=1.0 / (k + 1))
        bar.set_postfix(
            loss=f"{row['loss']:.3f}",
            lmc=f"{row['lmc']:.3f}",
            rec=f"{row['reconst']:.3f}",
            norm=f"{row['norm']:.3f}",
        )
        if ckpt_path is not None and (epoch + 1) % cfg.checkpoint_every == 0 and epoch + 1 < cfg.epochs:
            write_torch(
                ckpt_path,
                {
                    "model": model.state_dict(),
                    "opt": opt.state_dict(),
                    "gen": gen.get_state(),
                    "history": history,
                    "epoch": epoch + 1,
                    "average": average,
                    "best": best,
                },
            )
    bar.close()
    if best["state"] is not None:
        model.load_state_dict(best["state"])
    if average is not None:
        with torch.no_grad():
            for p, a in zip(model.parameters(), average, strict=True):
                p.copy_(a)
        _recompute_batchnorm(model, x, n_batches)
    model = model.cpu().eval()  # saved, calibrated and queried on the CPU
    return model, {
        "epochs": history,
        **(
            {"averaged_epochs": [average_from, cfg.epochs]}
            if cfg.keep == "average"
            else {"best_epoch": best["epoch"], "best_loss": best["loss"]}
        ),
        "seconds": time.perf_counter() - t0,
        "samples": {"total": n, "text": int(samples.is_text.sum()), "shared": int(samples.shared.sum())},
    }


def compute_prototypes(model: Autoencoder, samples: Samples) -> Prototypes:
    """Per track: the code of its best-frame (largest-area) image feature, and its mean image code."""
    img = ~samples.is_text
    with torch.no_grad():
        z = model.encode(torch.from_numpy(samples.feats[img])).numpy()
    cls, areas = samples.classes[img], samples.areas[img]
    ids = np.unique(cls)
    best = np.stack([z[cls == t][np.argmax(areas[cls == t])] for t in ids])
    mean = np.stack([z[cls == t].mean(0) for t in ids])
    return Prototypes(ids.astype(np.int32), best.astype(np.float32), mean.astype(np.float32))
