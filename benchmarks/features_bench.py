"""Features benchmark: throughput of the clip backend (random ViT-B/16-sized weights: the real compute cost,
meaningless features) and of the simulated backend, plus the simulated encoder's modality-gap cosines and
the offline labeller's label counts on the built-in scene (ground-truth masks as tracks).

Run: .venv/bin/python benchmarks/features_bench.py  ->  benchmarks/results/features_bench.json
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from itertools import combinations
from pathlib import Path

import numpy as np
import torch

from saaf.features import Crop, get_encoder
from saaf.features.clip import save_random_clip
from saaf.features.text_cache import TextEmbedder
from saaf.labels.base import LEVELS, TrackViews
from saaf.labels.offline import OfflineLabeller
from saaf.scene.load import load_scene
from saaf.scene.synth import builtin_scene

OUT = Path(__file__).parent / "results" / "features_bench.json"
VIT_B16 = dict(
    hidden_size=768,
    layers=12,
    heads=12,
    intermediate_size=3072,
    projection_dim=512,
    image_size=224,
    patch_size=16,
    text_hidden_size=512,
    text_layers=12,
)


def gt_crops(scene, frames: list[int]) -> list[tuple[int, Crop]]:
    """(ground-truth id, crop) for every instance with >= 20 pixels in each of ``frames``."""
    out = []
    for f in frames:
        gt = scene.load_instance(f)
        img = (scene.load_image(f) * 255 + 0.5).astype(np.uint8)
        for inst in scene.instances:
            m = gt == inst.id
            if m.sum() >= 20:
                out.append((inst.id, Crop(img, m, f)))
    return out


def gap_figures(scene, enc, crops: list[tuple[int, Crop]]) -> dict:
    """Mean cosines: image vs own description/label, vs other descriptions, view vs view, object vs object."""
    ids = [i for i, _ in crops]
    t0 = time.perf_counter()
    feats = enc.encode_images([c for _, c in crops])
    sec = time.perf_counter() - t0
    by_id = {inst.id: k for k, inst in enumerate(scene.instances)}
    desc = enc.encode_texts([i.description or i.label for i in scene.instances])
    label = enc.encode_texts([i.label for i in scene.instances])
    ids_arr = np.array(ids)
    rows = np.array([by_id[i] for i in ids])
    s_desc = feats @ desc.T
    own = s_desc[np.arange(len(ids)), rows]
    mask_other = np.ones_like(s_desc, bool)
    mask_other[np.arange(len(ids)), rows] = False
    other = s_desc[mask_other]
    own_label = (feats @ label.T)[np.arange(len(ids)), rows]
    same, diff = [], []
    for a, b in combinations(range(len(ids)), 2):
        (same if ids_arr[a] == ids_arr[b] else diff).append(float(feats[a] @ feats[b]))
    objects = {i.id for i in scene.objects}
    obj_rows = [k for k, i in enumerate(ids) if i in objects]
    return {
        "crops": len(ids),
        "image_vs_own_description": round(float(own.mean()), 3),
        "image_vs_own_label": round(float(own_label.mean()), 3),
        "image_vs_other_descriptions": round(float(other.mean()), 3),
        "view_vs_view_same_object": round(float(np.mean(same)), 3),
        "image_vs_image_other_object": round(float(np.mean(diff)), 3),
        "retrieval_top1_description": round(
            float(np.mean(np.argmax(s_desc[obj_rows], axis=1) == rows[obj_rows])), 3
        ),
        "images_per_second": round(len(ids) / sec, 1),
    }


def clip_throughput(crops: list[Crop], threads: int, batch: int = 8, repeats: int = 3) -> dict:
    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as d:
        path = save_random_clip(Path(d) / "vitb16", **VIT_B16)
        enc = get_encoder("clip", model=str(path), batch_size=batch)
        enc.encode_images(crops[:batch])  # warm-up
        t0 = time.perf_counter()
        for _ in range(repeats):
            feats = enc.encode_images(crops[:batch])
        img_s = (time.perf_counter() - t0) / (repeats * batch)
        texts = [f"a photo of object number {k}" for k in range(batch)]
        enc.encode_texts(texts)
        t0 = time.perf_counter()
        for _ in range(repeats):
            enc.encode_texts(texts)
        txt_s = (time.perf_counter() - t0) / (repeats * batch)
    return {
        "threads": threads,
        "batch": batch,
        "dim": int(feats.shape[1]),
        "images_per_second": round(1.0 / img_s, 2),
        "texts_per_second": round(1.0 / txt_s, 1),
    }


def label_counts(scene, frames: list[int]) -> dict:
    lab = OfflineLabeller()
    per, owners = {}, {}
    for inst in scene.instances:
        areas = {f: int((scene.load_instance(f) == inst.id).sum()) for f in frames}
        areas = {f: a for f, a in areas.items() if a >= 20}
        views = TrackViews(inst.id, areas, lambda f, i=inst.id: scene.load_instance(f) == i, None, scene)
        labels = lab.label(views)
        per[inst.label] = {lv: sum(x.level == lv for x in labels) for lv in LEVELS}
        for x in labels:
            owners.setdefault(x.text, set()).add(inst.id)
    totals = [sum(v.values()) for v in per.values()]
    return {
        "per_instance": per,
        "min_total": min(totals),
        "max_total": max(totals),
        "shared_texts": sum(len(v) > 1 for v in owners.values()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT, help=f"results JSON (default {OUT})")
    out = ap.parse_args().out
    scene = load_scene(builtin_scene())
    train = scene.split(8)[0]
    crops = gt_crops(scene, train)
    sim = get_encoder("simulated", scene=scene)
    with tempfile.TemporaryDirectory() as d:  # an empty cache: the real MiniLM cost
        fresh = TextEmbedder(Path(d) / "cache.npz")
        t0 = time.perf_counter()
        fresh.embed(["warm-up"])
        load = time.perf_counter() - t0
        texts = [
            f"{c} {o}"
            for c in ("red", "small", "round", "shiny")
            for o in ("apple", "mug", "duck", "box", "lemon")
        ]
        t0 = time.perf_counter()
        fresh.embed(texts)
        text_rate = len(texts) / (time.perf_counter() - t0)
    result = {
        "machine": f"{platform.processor() or platform.machine()}, torch {torch.__version__}",
        "date": time.strftime("%Y-%m-%d"),
        "scene": "built-in (saaf.scene.synth.builtin_scene), ground-truth masks of the train views",
        "simulated": {
            "note": "SIMULATED image features from ground truth (DESIGN.md §2), real MiniLM text features",
            "options": sim.options(),
            "text_model_first_call_seconds": round(load, 2),
            "texts_per_second_uncached": round(text_rate, 1),
            **gap_figures(scene, sim, crops),
        },
        "offline_labels": label_counts(scene, train),
        "clip_random_vit_b16": [clip_throughput([c for _, c in crops], t) for t in (1, 2)],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
