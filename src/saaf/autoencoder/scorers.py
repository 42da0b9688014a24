"""Ambiguity scorers behind one interface: ``score(codes) -> [N]``, higher = more ambiguous.

- ``norm``: the paper's test, ``|z| < mu`` (score ``-|z|``).
- ``gap``: how decisively the code points at one instance: the gap between its best and second-best cosine
  to the per-instance prototype codes (score ``-(c_1 - c_2)``). The cosine loss shapes directions, not norms,
  so this reads what the loss actually trains (docs/DESIGN.md §5).
- ``count``: how many prototypes the code points at with cosine above the retrieval threshold tau.
- ``combined``: the sum of the norm and gap scores, each standardised on the calibration samples.

Every scorer carries a calibrated :class:`~saaf.autoencoder.calibrate.Threshold`; ``is_ambiguous`` is
``score > threshold``. ``set_threshold`` overrides it by hand.

Scorers live in one registry: a new scorer is one :class:`AmbiguityScorer` subclass with a ``name`` and the
``@register_scorer`` line above it; ``SCORERS`` (name -> class, in registration order), ``get_scorer(name)``
and ``make_scorer`` build it by name, and ``--scorer`` accepts it.
"""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np

from saaf.arrays import l2_normalise
from saaf.autoencoder.calibrate import Threshold, calibrate_threshold
from saaf.errors import SaafError

# name -> scorer class, in registration order (the order calibration.json lists them in).
SCORERS: dict[str, type[AmbiguityScorer]] = {}


def _np(codes: Any) -> np.ndarray:
    """Codes ``[N, d]`` as float64 numpy, whatever they came as (numpy or torch)."""
    if hasattr(codes, "detach"):
        codes = codes.detach().cpu().numpy()
    a = np.asarray(codes, np.float64)
    return a[None] if a.ndim == 1 else a


def prototype_cosines(codes: Any, prototypes: np.ndarray) -> np.ndarray:
    """Cosine of each code ``[N, d]`` to each prototype ``[T, d]`` -> ``[N, T]``."""
    z = _np(codes)
    p = np.asarray(prototypes, np.float64)
    zn, pn = l2_normalise(z, dtype=np.float64), l2_normalise(p, dtype=np.float64)
    return zn @ pn.T


class AmbiguityScorer:
    """Base class: subclasses define ``_raw`` (higher = more ambiguous) and may fit statistics.

    Class attributes a subclass sets: ``name`` (its registry key, the ``--scorer`` value), ``uses_norm``
    (True when the score reads the code's length, so it means nothing on langsplat's unit-length codes) and
    ``needs_tau`` (True when it takes the retrieval threshold tau, as ``__init__``'s ``tau``). A scorer whose
    ``__init__`` takes more than ``(prototypes, threshold)`` returns those keyword arguments from
    ``params()``; ``from_params`` passes them back, so no subclass writes its own restore.
    """

    name: ClassVar[str] = ""
    uses_norm: ClassVar[bool] = False
    needs_tau: ClassVar[bool] = False

    def __init__(self, prototypes: np.ndarray | None = None, threshold: Threshold | None = None) -> None:
        self.prototypes = None if prototypes is None else np.asarray(prototypes, np.float64)
        self.threshold = threshold

    def _raw(self, z: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _fit(self, z: np.ndarray) -> None:
        """Fit score statistics on the calibration codes (only the combined scorer has any)."""

    def params(self) -> dict[str, Any]:
        """The keyword arguments of ``__init__`` besides prototypes and threshold that restore this scorer
        (calibration.json ``scorers[name].params``)."""
        return {}

    @classmethod
    def from_params(
        cls,
        prototypes: np.ndarray | None,
        tau: float | None,
        threshold: Threshold | None,
        params: dict[str, Any],
    ) -> AmbiguityScorer:
        """Build this scorer from the space's reference codes, a threshold and the stored ``params`` (what
        ``params()`` returned); one that ``needs_tau`` takes the space's ``tau`` where none was stored."""
        kwargs = dict(params)
        if cls.needs_tau:
            kwargs.setdefault("tau", tau)
            if kwargs["tau"] is None:
                raise SaafError(f"scorer '{cls.name}'", "needs the retrieval threshold tau")
        return cls(prototypes, threshold=threshold, **kwargs)

    def score(self, codes: Any) -> np.ndarray:
        """Ambiguity score ``[N]`` of codes ``[N, d]``; higher = more ambiguous."""
        return self._raw(_np(codes))

    def is_ambiguous(self, codes: Any) -> np.ndarray:
        """``[N] bool``: score above the calibrated (or hand-set) threshold."""
        if self.threshold is None:
            raise SaafError(f"scorer '{self.name}'", "not calibrated; call calibrate() or set_threshold()")
        return self.score(codes) > self.threshold.threshold

    def calibrate(self, codes: Any, ambiguous: np.ndarray, criterion: str = "balanced_accuracy") -> Threshold:
        """Fit statistics and the threshold on calibration codes ``[N, d]`` with ``ambiguous [N] bool``."""
        z = _np(codes)
        self._fit(z)
        self.threshold = calibrate_threshold(self.score(z), np.asarray(ambiguous, bool), criterion)
        return self.threshold

    def set_threshold(self, value: float) -> None:
        """Override the threshold by hand (on this scorer's score scale)."""
        self.threshold = Threshold(float(value), "manual", float("nan"), float("nan"), 0, 0)

    def state(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "params": self.params(),
            "threshold": None if self.threshold is None else self.threshold.to_dict(),
        }


_S = TypeVar("_S", bound=type[AmbiguityScorer])


def register_scorer(cls: _S) -> _S:
    """Class decorator: add an :class:`AmbiguityScorer` subclass to ``SCORERS`` under its ``name``."""
    if not cls.name:
        raise ValueError(f"{cls.__name__} needs a class attribute 'name' to be registered")
    if cls.name in SCORERS and SCORERS[cls.name] is not cls:
        raise ValueError(f"a scorer named {cls.name!r} is registered already ({SCORERS[cls.name].__name__})")
    SCORERS[cls.name] = cls
    return cls


def get_scorer(name: str) -> type[AmbiguityScorer]:
    """The registered scorer class called ``name``; a :class:`SaafError` listing the choices otherwise."""
    try:
        return SCORERS[name]
    except (KeyError, TypeError):
        raise SaafError("--scorer", f"unknown scorer {name!r}; choose one of {', '.join(SCORERS)}") from None


@register_scorer
class NormScorer(AmbiguityScorer):
    """The paper's test: a short code is ambiguous. Score ``-|z|``, so the threshold is ``-mu``."""

    name = "norm"
    uses_norm = True

    def _raw(self, z: np.ndarray) -> np.ndarray:
        return -np.linalg.norm(z, axis=1)

    @property
    def mu(self) -> float | None:
        return None if self.threshold is None else -self.threshold.threshold


@register_scorer
class GapScorer(AmbiguityScorer):
    """Score ``-(c_1 - c_2)``: best minus second-best cosine to the instance prototypes, negated."""

    name = "gap"

    def _raw(self, z: np.ndarray) -> np.ndarray:
        if self.prototypes is None or len(self.prototypes) < 2:
            raise SaafError("prototypes", "the gap scorer needs at least two instance prototypes")
        c = np.sort(prototype_cosines(z, self.prototypes), axis=1)
        return -(c[:, -1] - c[:, -2])


@register_scorer
class CountScorer(AmbiguityScorer):
    """Score = number of prototypes with cosine above ``tau`` (the retrieval threshold)."""

    name = "count"
    needs_tau = True

    def __init__(self, prototypes: np.ndarray, tau: float, threshold: Threshold | None = None) -> None:
        super().__init__(prototypes, threshold)
        self.tau = float(tau)

    def params(self) -> dict[str, Any]:
        return {"tau": self.tau}

    def _raw(self, z: np.ndarray) -> np.ndarray:
        return (prototype_cosines(z, self.prototypes) > self.tau).sum(axis=1).astype(np.float64)


@register_scorer
class CombinedScorer(AmbiguityScorer):
    """Standardised norm score + standardised gap score (mean and spread from the calibration codes)."""

    name = "combined"
    uses_norm = True

    def __init__(
        self,
        prototypes: np.ndarray,
        threshold: Threshold | None = None,
        stats: dict[str, float] | None = None,
    ) -> None:
        super().__init__(prototypes, threshold)
        self.norm = NormScorer()
        self.gap = GapScorer(prototypes)
        self.stats = stats or {"norm_mean": 0.0, "norm_std": 1.0, "gap_mean": 0.0, "gap_std": 1.0}

    def params(self) -> dict[str, Any]:
        return {"stats": dict(self.stats)}

    def _fit(self, z: np.ndarray) -> None:
        n, g = self.norm._raw(z), self.gap._raw(z)
        self.stats = {
            "norm_mean": float(n.mean()),
            "norm_std": float(max(n.std(), 1e-6)),
            "gap_mean": float(g.mean()),
            "gap_std": float(max(g.std(), 1e-6)),
        }

    def _raw(self, z: np.ndarray) -> np.ndarray:
        s = self.stats
        n = (self.norm._raw(z) - s["norm_mean"]) / s["norm_std"]
        g = (self.gap._raw(z) - s["gap_mean"]) / s["gap_std"]
        return n + g


def make_scorer(
    name: str, prototypes: np.ndarray | None = None, tau: float | None = None, state: dict | None = None
) -> AmbiguityScorer:
    """Build a registered scorer by name; ``state`` (from :meth:`AmbiguityScorer.state`) restores a
    calibrated one (its name wins over ``name``)."""
    thr = None
    params: dict[str, Any] = {}
    if state is not None:
        name = state["name"]
        params = state.get("params", {})
        thr = None if state.get("threshold") is None else Threshold.from_dict(state["threshold"])
    return get_scorer(name).from_params(prototypes, tau, thr, params)
