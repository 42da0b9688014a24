"""check_fields: a config's numeric bounds declared beside its fields, checked and spelled once."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from saaf.errors import SaafError
from saaf.pipeline import check_fields, option_name


@dataclass
class Toy:
    count: int = field(default=2, metadata={"lo": 1})
    share: float = field(default=0.5, metadata={"lo": -1.0, "hi": 1.0})
    rate: float = field(default=1.0, metadata={"lo": None, "above": 0.0})
    weight: float = 3.0  # only the default bound (lo=0 below)
    flag: bool = True  # not a number: never checked
    cap: int | None = None  # optional: None passes
    name: str = "x"

    def __post_init__(self) -> None:
        check_fields(self, lambda n: option_name(f"toy.{n}"), lo=0.0)


def test_bounds_come_from_each_fields_metadata_and_values_get_one_spelling():
    t = Toy(count=3.0, share=-1, rate=1e-9, weight=0)
    assert (t.count, type(t.count), t.share, type(t.share), t.weight, type(t.weight)) == (
        3,
        int,
        -1.0,
        float,
        0.0,
        float,
    )
    for kwargs, where in (
        ({"count": 0}, "--toy.count: must be >= 1"),
        ({"count": 1.5}, "--toy.count: must be a whole number"),
        ({"share": 1.5}, "--toy.share: must be >= -1 and <= 1"),
        ({"rate": 0.0}, "--toy.rate: must be > 0"),
        ({"weight": -0.1}, "--toy.weight: must be >= 0"),
        ({"weight": float("nan")}, "--toy.weight: must be a finite number"),
        ({"count": "2"}, "--toy.count: must be a number"),
    ):
        with pytest.raises(SaafError, match=where):
            Toy(**kwargs)
    assert Toy(flag=False, cap=None).flag is False


def test_backend_configs_declare_their_bounds():
    from saaf.features.simulated import SimulatedSettings
    from saaf.labels.vlm import HttpConfig, VlmConfig
    from saaf.tracks.sam2 import Sam2Config

    with pytest.raises(SaafError, match="--sam2.points-per-side: must be >= 1"):
        Sam2Config(points_per_side=0)
    with pytest.raises(SaafError, match="--sam2.min-mask-area: must be >= 0 and <= 1"):
        Sam2Config(min_mask_area=2)
    assert Sam2Config(pred_iou_thresh=-1e9, mask_threshold=0).mask_threshold == 0.0  # any finite threshold
    with pytest.raises(SaafError, match="--vlm.tile: must be >= 1"):
        VlmConfig(tile=0)
    with pytest.raises(SaafError, match="--vlm.http.timeout: must be > 0"):
        HttpConfig(timeout=0)
    with pytest.raises(SaafError, match="--simulated full_visibility: must be > 0 and <= 1"):
        SimulatedSettings(full_visibility=0)
