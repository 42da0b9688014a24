"""``saaf fit-many``: many scenes fitted in parallel on Ray, one task per scene.

Each scene's task runs ``saaf fit``'s own function (:func:`saaf.app.fit.fit`) one stage at a time into
``RUNS/<scene name>/``, so the run folder's stage digests make a rerun resume where a scene stopped and the
driver can print a line as each stage finishes. A scene that fails reports its error line and the others go
on; the command exits non-zero when any failed and prints a table of every scene.

Why Ray rather than a process pool: the same command runs on a local Ray started for it (quiet, no
dashboard) or on a cluster (``--address``), and Ray places each task by its declared resources (CPUs, and
a GPU when the config's devices ask for CUDA). The scenes and ``RUNS`` must then be on a file system every
node sees.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any

import typer
import tyro

from saaf.app.presets import PipelineConfig, PresetName, offline
from saaf.cli_kit import Flat, add_command
from saaf.errors import MissingDependency, SaafError
from saaf.scene.load import SceneSpec

log = logging.getLogger("saaf.fleet")


@dataclasses.dataclass(frozen=True)
class SceneOptions(SceneSpec):
    """How every scene of ``saaf fit-many`` is read: SceneSpec's --format, --background, --test-every and
    --downscale (their help is SceneSpec's), shared by all the scenes; the folders are the positional
    SCENES."""

    path: Annotated[Path, tyro.conf.Suppress] = Path(".")

    def spec_for(self, scene: str | Path) -> SceneSpec:
        """The SceneSpec of ``scene`` with these options."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(SceneSpec)}
        return SceneSpec(**{**fields, "path": Path(scene)})


@dataclasses.dataclass
class SceneOutcome:
    """What became of one scene: ``status`` "done" or "failed"; ``stages`` (name, skipped, seconds) in
    order for those that finished; ``error`` the one-line error of a failed scene."""

    scene_id: str
    scene: Path
    run: Path
    status: str
    stages: list[tuple[str, bool, float]]
    seconds: float
    error: str | None = None
    log: Path | None = None
    pid: int | None = None
    started: float | None = None  # epoch seconds the task began and ended (None when its worker died)
    finished: float | None = None


def scene_id(scene: str | Path) -> str:
    """The run name of a scene: its folder's name (a transforms .json file names its folder)."""
    p = Path(scene).resolve()
    return (p.parent if p.suffix == ".json" else p).name


def run_ids(scenes: Sequence[str | Path]) -> list[str]:
    """One distinct run name per scene, or a SaafError naming the scenes that would share a run folder."""
    if not scenes:
        raise SaafError("SCENES", "give at least one scene folder")
    ids = [scene_id(s) for s in scenes]
    seen: dict[str, str | Path] = {}
    for s, i in zip(scenes, ids, strict=True):
        if i in seen:
            raise SaafError(
                s, f"has the run name {i!r} of {seen[i]} too (runs are named after the scene folder)"
            )
        seen[i] = s
    return ids


def wants_gpu(config: Any) -> bool:
    """True when any ``device`` setting anywhere in the config tree names CUDA."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        for f in dataclasses.fields(config):
            v = getattr(config, f.name)
            if f.name == "device" and isinstance(v, str) and v.startswith("cuda"):
                return True
            if wants_gpu(v):
                return True
    return False


def fit_scene(
    spec: SceneSpec,
    run_dir: str | Path,
    config: PipelineConfig,
    threads: int,
    name: str,
    report: Callable[[str, str, bool, float], None] | None = None,
    log_path: str | Path | None = None,
) -> dict[str, Any]:
    """One scene's task: ``saaf fit``'s pipeline, a stage at a time, with ``threads`` threads.

    ``report(name, stage, skipped, seconds)`` is called as each stage finishes. Stage output goes to
    ``log_path`` when given. Never raises: a failure is returned as ``{"status": "failed", "error": ...}``
    (a SaafError's own line; anything else its type and message, with the traceback in the log). The
    result also says which process ran it and when (``pid``, ``started``, ``finished``: epoch seconds).
    """
    from saaf import threads as thread_policy
    from saaf.app.fit import fit
    from saaf.app.stages import NAMES as STAGES

    t0, started = time.perf_counter(), time.time()
    stages: list[tuple[str, bool, float]] = []
    where = {"pid": os.getpid(), "started": started}
    with contextlib.ExitStack() as stack:
        if log_path is not None:
            out = stack.enter_context(open(log_path, "a", encoding="utf-8"))
            stack.enter_context(contextlib.redirect_stdout(out))
            stack.enter_context(contextlib.redirect_stderr(out))
        try:
            thread_policy.apply(threads)
            for stage in STAGES:
                # fit() resumes the run folder; one stage per call so that progress is reported per stage.
                (res,) = fit(spec, run_dir, config=config, only=[stage])
                stages.append((res.name, res.skipped, res.seconds))
                if report is not None:
                    report(name, res.name, res.skipped, res.seconds)
        except SaafError as e:
            error = str(e)
        except Exception as e:  # isolate the scene: the driver reports it and the others go on
            traceback.print_exc()
            error = f"{type(e).__name__}: {e}"
        else:
            error = None
        if error is not None:
            if log_path is not None:
                print(f"error: {error}")
            return {"status": "failed", "stages": stages, "seconds": time.perf_counter() - t0, "error": error,
                    "finished": time.time(), **where}  # fmt: skip
    return {"status": "done", "stages": stages, "seconds": time.perf_counter() - t0, "error": None,
            "finished": time.time(), **where}  # fmt: skip


def _ray_task(
    spec: SceneSpec,
    run_dir: str,
    config: PipelineConfig,
    threads: int,
    name: str,
    queue: Any,
    log_path: str,
) -> dict[str, Any]:
    """The Ray task of one scene: :func:`fit_scene`, reporting each stage on the driver's queue.

    A report is sent without waiting for it (``Queue.put`` would ``ray.get`` the actor's answer): a task
    blocked in ``ray.get`` hands its CPUs back to Ray, which then starts another scene on them, so
    ``--num-cpus 2`` ran three one-CPU scenes at once. Reports sent that way may arrive out of order (the
    queue is an async actor), so each carries its place in the scene's sequence.
    """
    sent = iter(range(1, 1 << 30))

    def report(n: str, stage: str, skipped: bool, seconds: float) -> None:
        queue.actor.put_nowait.remote((n, next(sent), stage, skipped, seconds))  # unbounded: never full

    return fit_scene(spec, run_dir, config, threads, name, report=report, log_path=log_path)


def start_ray(address: str | None, num_cpus: int | None) -> bool:
    """Connect to the Ray at ``address``, or start a local one with ``num_cpus`` CPUs (default: the
    usable ones); quiet and without the dashboard. Returns whether this call started it (and so should
    shut it down). An already initialised Ray (a host program's) is used as it is."""
    import ray

    from saaf.threads import usable_cpus

    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    quiet = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
    if address is not None:
        if num_cpus is not None:
            raise SaafError("--num-cpus", "sizes a local Ray only; a cluster (--address) has its own CPUs")
        _check_reachable(address)
        try:
            ray.init(address=address, **quiet)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise SaafError("--address", f"cannot connect to Ray at {address!r}: {e}") from None
        return True
    n = usable_cpus() if num_cpus is None else num_cpus
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise SaafError("--num-cpus", f"must be a whole number >= 1, got {num_cpus!r}")
    ray.init(num_cpus=n, **quiet)
    return True


def _check_reachable(address: str) -> None:
    """A SaafError unless something listens at a ``host:port`` (or ``ray://host:port``) address: Ray
    itself retries an unreachable head for minutes, printing a warning every few seconds. ``auto`` and
    other forms are left to Ray."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit() or not host:
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as e:
        raise SaafError(
            "--address", f"nothing answers at {address} ({e.strerror or e}); is the Ray head running?"
        ) from None


def validate_scenes(specs: Sequence[SceneSpec]) -> None:
    """Every scene read and its structure checked (``saaf.scene.check.check_structure``: files present,
    decodable and of the intrinsics' size) before any task starts: a broken scene is one SaafError naming
    its file, raised at once rather than minutes into its task."""
    from saaf.scene.check import CheckReport, check_structure

    for spec in specs:
        scene = spec.load()
        error = CheckReport(len(scene.frames), check_structure(scene)).error()
        if error is not None:
            raise error


def task_slots(total: dict[str, float], cpus: int, gpus: float) -> int:
    """How many scene tasks the cluster's resources hold at once: the driver never has more in flight,
    whatever Ray would do with a task's CPUs while it waits (a second guard beside Ray's own)."""
    slots = int(total.get("CPU", 0.0) // cpus)
    if gpus > 0:
        slots = min(slots, int(total.get("GPU", 0.0) // gpus))
    return max(1, slots)


def fit_many(
    scenes: Sequence[SceneSpec | str | Path],
    out: str | Path,
    config: PipelineConfig,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_scene: int = 1,
    gpus_per_scene: float | None = None,
    progress: Callable[[str], None] | None = print,
) -> list[SceneOutcome]:
    """Fit every scene into ``out/<scene name>/`` on Ray, one task per scene; returns one outcome per
    scene, in the order given.

    ``address``: a Ray cluster (default: a local Ray of ``num_cpus`` CPUs, shut down at the end).
    ``cpus_per_scene``: CPUs each task declares and the threads it runs with (saaf.threads);
    ``gpus_per_scene``: GPUs each task declares (default: 1 when a device in ``config`` names CUDA, else
    0). ``progress`` gets one line per finished stage and per finished scene.

    Every scene is validated (:func:`validate_scenes`) and Ray reached before ``out`` is created, so a
    refused request leaves nothing behind. At most :func:`task_slots` scenes run at once.
    """
    from saaf.app.stages import NAMES as STAGES
    from saaf.pipeline import check_range

    try:
        import ray
        from ray.util.queue import Empty, Queue
    except ImportError:
        raise MissingDependency("ray", "ray", "saaf fit-many") from None

    check_range("--cpus-per-scene", cpus_per_scene, 1, integer=True)
    check_range("--gpus-per-scene", gpus_per_scene, 0)
    if num_cpus is not None:
        check_range("--num-cpus", num_cpus, 1, integer=True)
        if cpus_per_scene > num_cpus:
            raise SaafError(
                "--cpus-per-scene", f"{cpus_per_scene} is more than the local Ray's {num_cpus} CPUs"
            )
    specs = [s if isinstance(s, SceneSpec) else SceneSpec(Path(s)) for s in scenes]
    ids = run_ids([s.path for s in specs])
    out = Path(out).resolve()
    if out.exists() and not out.is_dir():
        raise SaafError(out, "is a file; --out names a folder for the runs")
    if (out / "run.json").exists():
        raise SaafError(out, "is a run folder; --out names the folder that holds one run per scene")
    gpus = (1.0 if wants_gpu(config) else 0.0) if gpus_per_scene is None else float(gpus_per_scene)
    validate_scenes(specs)
    say = progress or (lambda line: None)

    started = start_ray(address, num_cpus)
    try:
        total = ray.cluster_resources()
        asks = (("CPU", cpus_per_scene, "--cpus-per-scene"), ("GPU", gpus, "--gpus-per-scene"))
        for what, need, option in asks:
            have = total.get(what, 0.0)
            if need > have:
                raise SaafError(option, f"each scene asks for {need:g} {what}s; the Ray cluster has {have:g}")
        out.mkdir(parents=True, exist_ok=True)
        queue = Queue(actor_options={"num_cpus": 0})
        task = ray.remote(_ray_task).options(
            num_cpus=cpus_per_scene, num_gpus=gpus, max_retries=0, name="saaf-fit-scene"
        )
        slots = task_slots(total, cpus_per_scene, gpus)
        t0 = time.perf_counter()
        refs = {}
        waiting = list(zip(specs, ids, strict=True))

        def submit() -> None:
            while waiting and len(refs) - len(done) < slots:
                spec, i = waiting.pop(0)
                logfile = out / f"{i}.log"
                refs[task.remote(spec, str(out / i), config, cpus_per_scene, i, queue, str(logfile))] = i

        done: dict[str, dict[str, Any]] = {}
        submit()
        if getattr(config.features, "encoder", None) == "simulated":  # said once every input is checked
            say("the image encoder is SIMULATED from ground truth (offline preset; not recognition)")
        say(
            f"fit-many: {len(specs)} scene(s) into {out}, {cpus_per_scene} CPU(s)"
            + (f" and {gpus:g} GPU(s)" if gpus else "")
            + f" per scene, on {'Ray at ' + address if address else 'a local Ray'} "
            f"({total.get('CPU', 0):g} CPUs, {slots} scene(s) at once); logs in {out}/<scene>.log"
        )
        counts = dict.fromkeys(ids, 0)
        early: dict[tuple[str, int], tuple[str, bool, float]] = {}  # reports ahead of their turn

        def drain() -> None:
            while True:
                try:
                    name, seq, stage, skipped, seconds = queue.get_nowait()
                except Empty:
                    return
                early[name, seq] = (stage, skipped, seconds)
                while (name, counts[name] + 1) in early:
                    counts[name] += 1
                    stage, skipped, seconds = early.pop((name, counts[name]))
                    what = "unchanged, skipped" if skipped else f"ran {seconds:.1f} s"
                    say(f"[{name}] {stage} {what} ({counts[name]}/{len(STAGES)})")

        def drain_scene(name: str, reported: int) -> None:
            """Lines of every stage a finished scene reported, before its own line (its last reports
            may still be on their way to the queue); a report lost with a dead worker is not waited for
            past a few seconds."""
            deadline = time.monotonic() + 10.0
            drain()
            while counts[name] < reported and time.monotonic() < deadline:
                time.sleep(0.05)
                drain()

        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            drain()
            new = len(refs)
            for ref in ready:
                name = refs[ref]
                try:
                    done[name] = ray.get(ref)
                except ray.exceptions.RayError as e:  # the worker died (killed, out of memory)
                    first = str(e).strip().splitlines()[0] if str(e).strip() else ""
                    done[name] = {"status": "failed", "stages": [], "seconds": 0.0,
                                  "error": f"{type(e).__name__}: {first}"}  # fmt: skip
                r = done[name]
                drain_scene(name, len(r["stages"]))
                if r["status"] == "done":
                    say(f"[{name}] done in {r['seconds']:.1f} s")
                else:
                    say(f"[{name}] FAILED: error: {r['error']}")
            submit()
            pending += list(refs)[new:]
        drain()
        say(f"fit-many: {len(specs)} scene(s) in {time.perf_counter() - t0:.1f} s")
    finally:
        if started:
            ray.shutdown()
    return [
        SceneOutcome(
            scene_id=i,
            scene=Path(spec.path),
            run=out / i,
            status=done[i]["status"],
            stages=[tuple(s) for s in done[i]["stages"]],
            seconds=float(done[i]["seconds"]),
            error=done[i]["error"],
            log=out / f"{i}.log",
            pid=done[i].get("pid"),
            started=done[i].get("started"),
            finished=done[i].get("finished"),
        )
        for spec, i in zip(specs, ids, strict=True)
    ]


def outcome_table(outcomes: Sequence[SceneOutcome]):
    """A rich table: one row per scene with its status, stages run and skipped, time and run (or error)."""
    from rich.table import Table

    table = Table(title="saaf fit-many")
    for col in ("scene", "status", "ran", "skipped", "seconds", "run / error"):
        table.add_column(col, justify="right" if col in ("ran", "skipped", "seconds") else "left")
    for o in outcomes:
        ran = sum(not skipped for _, skipped, _ in o.stages)
        table.add_row(
            o.scene_id,
            o.status,
            str(ran),
            str(len(o.stages) - ran),
            f"{o.seconds:.1f}",
            str(o.run) if o.status == "done" else f"error: {o.error} (log {o.log})",
        )
    return table


def fit_many_cmd(
    scenes: Annotated[tuple[Path, ...], tyro.conf.Positional, tyro.conf.arg(metavar="SCENES")],
    out: Annotated[Path, tyro.conf.arg(aliases=("-o",))],
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_scene: int = 1,
    gpus_per_scene: float | None = None,
    preset: PresetName = "offline",
    fast: bool = False,
    scene: Flat[SceneOptions] = SceneOptions(),
    config: Flat[PipelineConfig] = offline(),
) -> None:
    """Fit many scenes in parallel on Ray, one task per scene, into OUT/<scene name>/ (resumable).

    Each scene runs the stages of 'saaf fit' with the same options (--preset, --fast, --splat.steps ...);
    a line is printed as each stage of a scene finishes, a failed scene reports its error while the others
    go on, and the command exits 2 when any scene failed. Rerunning skips every finished stage.

    Args:
        scenes: Scene folders (docs/SCENE_FORMAT.md); each run is named after its folder.
        out: Folder for the runs, one sub-folder per scene (and a <scene>.log of each scene's stages).
        address: Ray cluster to run on (e.g. ray://head:10001 or auto); default: a local Ray started for
            this command. On a cluster, the scenes and OUT must be on a file system every node sees.
        num_cpus: CPUs of the local Ray (default: every CPU this process may use).
        cpus_per_scene: CPUs each scene's task declares, and the threads it runs with.
        gpus_per_scene: GPUs each scene's task declares (default: 1 when a --*.device names cuda, else 0).
        preset: offline: offline tracker and labeller, SIMULATED image encoder (needs ground truth);
            real: SAM2, VLM labeller, CLIP.
        fast: Few optimisation steps and fewer Gaussians (tests, quick looks).
        scene: How every scene is read.
        config: Every stage's settings, the same for every scene.
    """
    from rich.console import Console

    specs = [scene.spec_for(s) for s in scenes]
    outcomes = fit_many(
        specs,
        out,
        config,
        address=address,
        num_cpus=num_cpus,
        cpus_per_scene=cpus_per_scene,
        gpus_per_scene=gpus_per_scene,
        progress=typer.echo,
    )
    Console().print(outcome_table(outcomes))
    failed = [o for o in outcomes if o.status != "done"]
    if failed:
        raise SaafError(
            "fit-many",
            f"{len(failed)} of {len(outcomes)} scene(s) failed: " + ", ".join(o.scene_id for o in failed),
        )


def register(app: typer.Typer) -> None:
    from saaf.app.commands import _preset_defaults

    add_command(app, "fit-many", fit_many_cmd, defaults=_preset_defaults)
