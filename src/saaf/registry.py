"""Registries of the extension points (scene formats, encoders, labellers): a new backend is its own file
plus one registration line where its stage keeps the registry (docs/DESIGN.md §8).

A backend is named by ``"module:Class"`` and imported only when built, so that a heavy one (transformers,
a CUDA extension) costs nothing to a run that does not use it.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from saaf.errors import SaafError

E = TypeVar("E")


def load_object(target: str) -> Any:
    """The object ``"package.module:Name"`` names, imported now."""
    module, _, name = target.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise SaafError(target, f"cannot import the registered backend ({e})") from None


@dataclass(frozen=True)
class Backend:
    """One backend of a stage.

    target:             ``"module:Class"`` of the backend, imported when first built.
    options:            the stage's config -> the constructor's options (recorded in the stage's output
                        where the backend must be rebuilt later, e.g. the encoder for query texts).
    needs_scene:        the constructor takes the run's scene as ``scene=``.
    needs_ground_truth: the backend reads ground truth (scene.json and instance/): a simulator of the
                        offline preset; the stage refuses a scene without it.
    digest:             the stage's config -> what else the stage's digest must cover (the weights' hash,
                        the endpoint the environment picks), None when the config says it all.
    check:              ``"module:function"`` taking the stage's config and raising a SaafError when the
                        backend cannot run here (weights missing or of another architecture, an API key
                        not set, an endpoint that does not answer); ``saaf fit`` calls it before the first
                        stage runs (``check_backend``). Imported only then; None: nothing to check.
    settings:           the stage config's fields that only this backend reads (its nested config, e.g.
                        ``clip``): left out of the stage's digest when another backend is chosen.
    """

    target: str
    options: Callable[[Any], dict[str, Any]] = lambda cfg: {}
    needs_scene: bool = False
    needs_ground_truth: bool = False
    digest: Callable[[Any], dict[str, Any]] | None = None
    check: str | None = None
    settings: tuple[str, ...] = ()

    def build(self, **options: Any) -> Any:
        return load_object(self.target)(**options)

    def check_scene(self, scene: Any, what: str) -> None:
        """A SaafError naming the scene when this backend reads ground truth and ``scene`` has none."""
        if self.needs_ground_truth and not (scene.instances and scene.has_instances):
            raise SaafError(scene.root, f"the {what} needs ground truth (scene.json and instance/)")


class Registry(dict[str, E]):
    """Name -> entry in registration order (a dict); an unknown name is a SaafError naming the option
    and the registered names."""

    def __init__(self, kind: str, option: str) -> None:
        super().__init__()
        self.kind, self.option = kind, option

    def register(self, name: str, entry: E) -> E:
        """Add ``entry`` under ``name`` (a name registered already is an error, not a silent override)."""
        if name in self:
            raise SaafError(name, f"a {self.kind} of this name is registered already")
        self[name] = entry
        return entry

    def __missing__(self, name: str) -> E:
        raise SaafError(self.option, f"unknown {self.kind} {name!r}; choose one of {', '.join(self)}")

    @property
    def field(self) -> str:
        """The config field that names the entry (``--backend`` -> ``backend``)."""
        return self.option.lstrip("-").replace("-", "_")

    def selected(self, cfg: Any) -> E:
        """The entry a stage's config names in its ``field`` (``cfg.backend``, ``cfg.encoder``)."""
        return self[getattr(cfg, self.field)]

    def digest_config(self, cfg: Any) -> dict[str, Any]:
        """What the digest of a stage run with ``cfg`` covers: every field of the config except the
        ``settings`` of the backends not chosen (an offline fit does not rerun when a SAM2 option
        changes), plus what the chosen backend's ``digest`` adds (e.g. the weights' hash)."""
        chosen = self.selected(cfg)
        config = dataclasses.asdict(cfg)
        mine = set(getattr(chosen, "settings", ()))
        for entry in self.values():
            if entry is not chosen:
                for field in set(getattr(entry, "settings", ())) - mine:
                    config.pop(field, None)
        if chosen.digest is not None:
            config.update(chosen.digest(cfg))
        return config


def check_backend(entry: Any, cfg: Any) -> None:
    """Run the prerequisite check a registry entry brings (its ``check``, see :class:`Backend`) on the
    stage's config ``cfg``; entries without one pass."""
    target = getattr(entry, "check", None)
    if target is not None:
        load_object(target)(cfg)


def require_module(module: str, purpose: str) -> None:
    """For a backend's ``check``: a SaafError saying how to install ``module`` when it is not importable."""
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise SaafError(module, f"not installed; {purpose} needs it: pip install {module}")
