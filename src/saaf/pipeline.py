"""The run folder: one sub-folder per stage, each written atomically, with a manifest in ``run.json``.

A stage's *digest* hashes its config, its code version and the digests of the stages (or the scene) it
reads. A stage whose digest is unchanged and whose folder exists is skipped, so a rerun after a crash
resumes where it stopped, and a changed config re-runs that stage and everything after it.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from saaf import __version__
from saaf.errors import SaafError
from saaf.io import config_hash, file_hash, read_json, write_json
from saaf.scene.load import SceneSpec
from saaf.scene.scene import Scene

_PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")


def check_out_name(name: str, stage: str, option: str = "--out-name") -> str:
    """``name`` if it may name the output folder of stage ``stage`` inside a run, else a SaafError.

    Only ``stage`` itself or ``<stage>_<suffix>`` (e.g. ``autoencoder_langsplat``) is accepted: a plain
    name can neither leave the run (``../x``, ``a/b``) nor replace another stage's folder (``features``,
    ``splat``), since a stage deletes the folder it writes.
    """
    if not isinstance(name, str) or not name:
        raise SaafError(option, f"must name a folder; use '{stage}' or '{stage}_<suffix>'")
    if not _PLAIN_NAME.fullmatch(name):
        raise SaafError(
            option, f"must be a plain folder name (letters, digits, '_', '.', '-'; at most 100), got {name!r}"
        )
    if name != stage and not name.startswith(stage + "_"):
        raise SaafError(
            option, f"must be '{stage}' or start with '{stage}_' (never another stage's folder), got {name!r}"
        )
    return name


def check_range(
    option: str,
    value: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    above: float | None = None,
    integer: bool = False,
) -> None:
    """A SaafError naming ``option`` unless ``value`` is a finite number with ``lo <= value <= hi`` and
    ``value > above`` (each bound optional; ``None`` as the value means "the default" and passes).

    Config dataclasses call this from ``__post_init__`` so that a bad option stops a stage before it
    touches the run (a NaN learning rate or a negative count otherwise yields a degenerate stage that
    replaces a good one).
    """
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) and not hasattr(value, "__float__"):
        raise SaafError(option, f"must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise SaafError(option, f"must be a finite number, got {v}")
    if integer and v != int(v):
        raise SaafError(option, f"must be a whole number, got {value!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi) or (above is not None and v <= above):
        parts = [f"> {above:g}" if above is not None else "", f">= {lo:g}" if lo is not None else ""]
        parts.append(f"<= {hi:g}" if hi is not None else "")
        raise SaafError(option, f"must be {' and '.join(p for p in parts if p)}, got {value!r}")


def option_name(field: str) -> str:
    """The command-line spelling of a config field (``min_frames`` -> ``--min-frames``)."""
    return "--" + field.replace("_", "-")


def check_fields(cfg: Any, option: Callable[[str], str] = option_name, lo: float | None = None) -> None:
    """:func:`check_range` on every ``int`` and ``float`` field of a config dataclass, with the bounds its
    field metadata declares (``field(default=..., metadata={"lo": 1})``: keys ``lo``, ``hi``, ``above``;
    ``lo`` defaults to ``lo``), whole numbers for ``int`` fields; then each such field gets one spelling
    (``16.0`` -> ``16``, ``0`` -> ``0.0``), so that equal values give one stage digest. ``option(name)``
    spells a field in errors. The bounds sit beside the field they bound instead of in name lists."""
    import dataclasses

    for f in dataclasses.fields(cfg):
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        value = getattr(cfg, f.name)
        if kind not in ("int", "float") or value is None:
            continue
        bounds = {"lo": lo, **f.metadata}
        check_range(
            option(f.name),
            value,
            bounds["lo"],
            bounds.get("hi"),
            above=bounds.get("above"),
            integer=kind == "int",
        )
        setattr(cfg, f.name, int(value) if kind == "int" else float(value))


def artifact_hashes(folder: str | Path) -> dict[str, str]:
    """sha1 of every file under ``folder`` by relative path: what a stage wrote, to tell later whether
    its artifacts are still the ones it wrote (a truncated or edited file changes its hash)."""
    folder = Path(folder)
    return {p.relative_to(folder).as_posix(): file_hash(p) for p in sorted(folder.rglob("*")) if p.is_file()}


def stage_digest(config: dict[str, Any], inputs: dict[str, str]) -> str:
    """The digest of a stage run with ``config`` on upstream stages (or the scene) whose digests are
    ``inputs``; ``saaf fit`` predicts with it which stages a rerun will skip."""
    return config_hash({"config": config, "inputs": inputs, "version": __version__})


@dataclass
class StageResult:
    name: str
    dir: Path
    skipped: bool
    seconds: float
    summary: dict[str, Any]


def stage_summary(res: StageResult) -> str:
    """``"unchanged, skipped"`` or ``"12.3 s"`` (what every stage command prints)."""
    return "unchanged, skipped" if res.skipped else f"{res.seconds:.1f} s"


def stage_line(res: StageResult, head: str, figures: str, simulated: str) -> str:
    """A stage command's one line ``HEAD (SIMULATED ...): FIGURES -> FOLDER (TIME)``; the SIMULATED note
    (``simulated`` says what was simulated) only when the stage's summary says it simulated."""
    tag = f" (SIMULATED {simulated})" if res.summary.get("simulated") else ""
    return f"{head}{tag}: {figures} -> {res.dir} ({stage_summary(res)})"


@dataclass(frozen=True)
class Stage:
    """One pipeline stage, described once: each stage package defines ``STAGE = Stage(...)`` in its own
    ``stage.py``, and the stage tables (``saaf.app.stages.STAGES``), ``saaf fit``'s order, the presets'
    config tree, the prerequisites and the stage commands (``saaf.cli_kit.stage_command``) are built from
    these objects.

    ``name`` is the stage's one name: its package (``saaf.<name>``), its folder in the run (``RUN/<name>/``),
    its command (``saaf <name>``) and its field in the pipeline config. ``runner(run, cfg, force=False)``
    runs it; ``upstream`` names the stages (or ``scene``) its digest may read; ``summary`` is the line
    ``--help`` and the docs show; ``report(result)`` is what its command prints. ``main``, when set, is the
    command's function for a stage that reads more than a run folder (the splat reads a scene).
    ``registry`` (``"module:NAME"``) is the backend registry its config selects from, if it has one.
    """

    name: str
    config: type
    runner: Callable[..., StageResult]
    upstream: tuple[str, ...]
    summary: str
    report: Callable[[StageResult], str] = field(default=lambda res: f"{res.name}: {res.dir}")
    main: Callable[..., None] | None = None
    registry: str | None = None

    @property
    def folder(self) -> str:
        return self.name

    @property
    def command(self) -> str:
        return f"saaf {self.name}"

    def run(self, path: str | Path, cfg: Any, force: bool = False, keep: Collection[str] = ()) -> StageResult:
        """Run this stage in the existing run folder ``path`` as its command does: unless ``force``, a
        finished stage that one of the finished stages ``keep`` read is not replaced (``Run.keep_fitted``)."""
        run = Run.open(path)
        run.keep_fitted = frozenset() if force else frozenset(keep)
        return self.runner(run, cfg, force=force)


_HASHES: dict[tuple[str, int, int], str] = {}  # (path, size, mtime_ns) -> sha1, for this process


def _content_hash(path: Path) -> str:
    """sha1 of a file, remembered while its size and mtime stay the same (a command digests its scene
    several times; a real scene's images are read once per process)."""
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _HASHES:
        _HASHES[key] = file_hash(path)
    return _HASHES[key]


def scene_digest(scene: Scene) -> str:
    """Hash of what a run reads of its scene: the contents of its metadata files (cameras, split,
    scene.json, queries.json), the names and contents of the files its frames name, and the run's split and
    resolution. The list comes from the scene itself, so every format's files count (a NeRF-synthetic
    scene's train/ test/ val/ images as much as a COLMAP scene's images/)."""
    root = scene.root

    def name(p: Path) -> str:
        return p.relative_to(root).as_posix() if p.is_relative_to(root) else str(p)

    # Contents, not sizes: a garbled image of the same size must not pass for the one a stage was fitted to.
    meta = {name(p): _content_hash(p) for p in scene.meta_files}
    frames = [(name(p), _content_hash(p)) for p in scene.files()[len(scene.meta_files) :]]
    read = {
        "meta": meta,
        "frames": frames,
        "split": scene.split(),
        "downscale": scene.downscale,
        "background": list(scene.background_color),
    }
    if any(f.lens is not None for f in scene.frames):  # pixels served undistorted: their code counts too
        from saaf.scene.undistort import VERSION

        read["undistort"] = VERSION
    return config_hash(read)


class Run:
    """A run folder ``RUN/`` holding every stage's artifacts for one scene."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._meta_path = self.path / "run.json"
        self._scene: tuple[SceneSpec, Scene] | None = None
        # Set by a stage command (Stage.run) unless --force: a finished stage that one of these finished
        # stages read is never replaced by one of other settings (``saaf splat --steps 0`` on a fitted run).
        self.keep_fitted: frozenset[str] = frozenset()

    @classmethod
    def create(cls, path: str | Path, scene: SceneSpec | str | Path) -> Run:
        """Open ``path`` as the run of ``scene``, creating it if needed.

        A ``SceneSpec`` is recorded in run.json (replacing the one of an existing run of the same folder:
        its stages then rerun, since the scene's digest includes the split and resolution); a bare path
        opens an existing run as it is, or creates one with the default spec.
        """
        run = cls(path)
        spec = scene if isinstance(scene, SceneSpec) else SceneSpec(Path(scene))
        spec = spec.resolved()
        if run._meta_path.exists():
            meta = run.meta
            old = SceneSpec.from_json(meta["scene"])
            if old.path != spec.path:
                raise SaafError(
                    run.path, f"this run belongs to scene {old.path}, not {spec.path}; use another --out"
                )
            if isinstance(scene, SceneSpec) and old != spec:
                meta["scene"] = spec.to_json()
                write_json(run._meta_path, meta)
            return run
        if run.path.exists() and any(run.path.iterdir()):
            raise SaafError(run.path, "exists, is not empty and has no run.json; choose another --out")
        run.path.mkdir(parents=True, exist_ok=True)
        write_json(run._meta_path, {"scene": spec.to_json(), "saaf": __version__, "stages": {}})
        return run

    @classmethod
    def open(cls, path: str | Path) -> Run:
        """Open an existing run folder (errors name the folder when it is not one)."""
        run = cls(path)
        if not run.path.is_dir():
            raise SaafError(run.path, "run folder not found")
        if not run._meta_path.is_file():
            raise SaafError(
                run.path, "not a saaf run folder (no run.json); create one with 'saaf splat SCENE --out RUN'"
            )
        return run

    @property
    def meta(self) -> dict[str, Any]:
        return read_json(self._meta_path)

    @property
    def spec(self) -> SceneSpec:
        """How this run reads its scene (run.json's ``scene``)."""
        return SceneSpec.from_json(self.meta["scene"])

    @property
    def scene_root(self) -> Path:
        return self.spec.path

    def scene(self) -> Scene:
        """The run's scene, read once per ``Run`` (and again only when run.json's spec changes); it carries
        the run's split (``scene.split()``) and resolution (``scene.downscale``). Callers must not
        modify it."""
        spec = self.spec
        if self._scene is None or self._scene[0] != spec:
            self._scene = (spec, spec.load())
        return self._scene[1]

    @property
    def preset(self) -> dict[str, Any] | None:
        """The preset ``saaf fit`` made this run with (run.json ``preset``: ``{"name": ..., "fast": ...}``),
        which the stage commands start from; None for a run no fit made."""
        return self.meta.get("preset")

    def record_preset(self, name: str, fast: bool, config: dict[str, Any] | None = None) -> None:
        """Record the preset ``saaf fit`` ran with and, in ``config`` (stage name -> its settings as a
        dict), the settings it was given on top of it, so a later stage command starts from both."""
        meta = self.meta
        old = meta.get("preset") or {}
        same = old.get("name") == name and bool(old.get("fast")) == bool(fast)
        given = {**(old.get("config") or {} if same else {}), **(config or {})}  # a fit --only keeps the rest
        meta["preset"] = {"name": name, "fast": bool(fast), **({"config": given} if given else {})}
        write_json(self._meta_path, meta)

    def readers(self, name: str) -> list[str]:
        """The finished stages whose digest read stage ``name``."""
        return [s for s, m in self.meta["stages"].items() if name in m.get("inputs", {}) and self.manifest(s)]

    def stage_dir(self, name: str) -> Path:
        return self.path / name

    def work_dir(self, name: str) -> Path:
        """A folder that survives a crash of stage ``name`` (checkpoints to resume from)."""
        d = self.path / ".work" / name
        d.mkdir(parents=True, exist_ok=True)
        return d

    def manifest(self, name: str) -> dict[str, Any] | None:
        m = self.meta["stages"].get(name)
        if m is None or not self.stage_dir(name).is_dir():
            return None
        return m

    def changed_artifacts(self, name: str) -> list[str]:
        """Files of stage ``name`` that are missing or differ from what the stage wrote (its manifest
        keeps their hashes; a stage recorded before hashes were kept reports none)."""
        m = self.manifest(name)
        if m is None:
            return []
        folder = self.stage_dir(name)
        bad = []
        for rel, h in m.get("files", {}).items():
            p = folder / rel
            if not p.is_file() or file_hash(p) != h:
                bad.append(rel)
        return bad

    def require(self, name: str) -> Path:
        """The folder of a finished stage whose artifacts are intact, else an error saying which
        command makes it."""
        cmd = f"saaf {name.split('_')[0]}"  # a stage's command is its name (autoencoder_langsplat too)
        if self.manifest(name) is None:
            raise SaafError(
                self.stage_dir(name), f"stage '{name}' has not run yet; run '{cmd} {self.path}' first"
            )
        bad = self.changed_artifacts(name)
        if bad:
            more = f" (and {len(bad) - 1} more files)" if len(bad) > 1 else ""
            raise SaafError(
                self.stage_dir(name) / bad[0],
                f"missing, truncated or changed since the stage wrote it{more}; rerun the stage "
                f"('{cmd} {self.path} --force', or 'saaf fit' which redoes it)",
            )
        return self.stage_dir(name)

    def digest_of(self, upstream: list[str]) -> dict[str, str]:
        """Digests of the named upstream stages ('scene' for the scene folder)."""
        out = {}
        for name in upstream:
            if name == "scene":
                out["scene"] = scene_digest(self.scene())
            else:
                self.require(name)
                out[name] = self.manifest(name)["digest"]
        return out

    def is_current(self, name: str, digest: str) -> bool:
        """Whether stage ``name`` finished with ``digest`` and its artifacts are still the ones it wrote
        (a truncated or garbled file is rebuilt rather than trusted): ``run_stage`` then skips it."""
        old = self.manifest(name)
        return old is not None and old.get("digest") == digest and not self.changed_artifacts(name)

    def run_stage(
        self,
        name: str,
        config: dict[str, Any],
        upstream: list[str],
        build: Callable[[Path, Path], dict[str, Any] | None],
        force: bool = False,
    ) -> StageResult:
        """Run stage ``name`` unless its digest is unchanged.

        ``build(out_dir, work_dir)`` writes the stage's artifacts into ``out_dir`` (a temporary folder
        that replaces ``RUN/name`` only when ``build`` returns) and may keep checkpoints in
        ``work_dir``, which survives a crash so that a rerun can resume. It returns a small summary dict
        stored in the manifest.
        """
        inputs = self.digest_of(upstream)
        digest = stage_digest(config, inputs)
        if not force and self.is_current(name, digest):
            return StageResult(name, self.stage_dir(name), True, 0.0, self.manifest(name).get("summary", {}))
        old = self.manifest(name)
        kept = [s for s in self.readers(name) if s.split("_")[0] in self.keep_fitted] if old else []
        if kept and not force and old.get("digest") != digest:
            raise SaafError(
                self.stage_dir(name),
                f"was made with other settings and {', '.join(kept)} read it; pass --force to replace it "
                f"(or change the setting under 'saaf fit', which redoes every stage after it)",
            )

        tmp = self.path / f".{name}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        work = self.work_dir(name)
        stamp = work / "digest.json"
        if stamp.exists() and json.loads(stamp.read_text()).get("digest") != digest:
            # Checkpoints of another config must not be resumed from.
            shutil.rmtree(work)
            work.mkdir(parents=True)
        stamp.write_text(json.dumps({"digest": digest}))
        t0 = time.perf_counter()
        try:
            summary = build(tmp, work) or {}
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        seconds = time.perf_counter() - t0
        final = self.stage_dir(name)
        trash = self.path / f".{name}.old"
        if final.exists():
            os.replace(final, trash)
        os.replace(tmp, final)
        shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(work, ignore_errors=True)

        meta = self.meta
        meta["stages"][name] = {
            "digest": digest,
            "config": config,
            "inputs": inputs,
            "version": __version__,
            "seconds": round(seconds, 3),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "summary": summary,
            "files": artifact_hashes(final),
        }
        write_json(self._meta_path, meta)
        return StageResult(name, final, False, seconds, summary)
