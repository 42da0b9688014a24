"""The process's one thread policy: how many threads torch, the C++ rasterizer and BLAS may use.

The count comes from ``--threads`` (the CLI's root option), else ``$SAAF_THREADS``, else the default, and is
applied once, at process start, to every pool that can run work in parallel:

- torch's intra-op pool, which the C++ kernel's ``at::parallel_for`` also uses (the extension shares torch's
  libgomp: one OpenMP runtime in the process, so one setting governs both);
- torch's inter-op pool, which can only be sized before its first parallel work, hence "at process start";
- numpy's OpenBLAS pool (through threadpoolctl when it is installed) and, through the environment, any
  child process (the extension's ninja build, benchmarks' workers).

Only the innermost level runs in parallel: inter-op gets one thread, so nothing nests a parallel region
inside another (``at::parallel_for`` already runs serially inside a parallel region).

Why the default is one thread: on a machine shared with other jobs, a process that sizes its pools to every
core oversubscribes them as soon as anything else runs, and OpenMP's spinning barriers turn that into a
several-fold slowdown (DESIGN §8: a splat step 7.9x slower, the autoencoder 508 s instead of 41 s).
``benchmarks/threads_bench.py`` measures it on the machine at hand (README, "Threads"); ``--threads 0``
(or ``SAAF_THREADS=0``) asks for every CPU this process may use, for a machine that is known to be idle.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from saaf.errors import SaafError

ENV_VAR = "SAAF_THREADS"
DEFAULT_THREADS = 1
# Environment variables that size the pools of libraries (and of child processes) at their load.
_POOL_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@dataclass(frozen=True)
class ThreadPolicy:
    """``threads``: intra-op threads (torch, the C++ kernel, BLAS); ``interop``: torch's inter-op threads;
    ``source``: where the count came from; ``usable_cpus``: the CPUs this process may run on."""

    threads: int
    interop: int
    source: str
    usable_cpus: int

    def describe(self) -> str:
        """One line for ``saaf version`` and benchmark records."""
        return (
            f"threads {self.threads} ({self.source}; inter-op {self.interop}; "
            f"{self.usable_cpus} CPUs usable by this process)"
        )


_APPLIED: ThreadPolicy | None = None


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask, which containers and ``taskset`` narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no sched_getaffinity (macOS)
        return max(1, os.cpu_count() or 1)


def resolve(threads: int | str | None = None, env: dict[str, str] | None = None) -> ThreadPolicy:
    """The policy for ``threads`` (the ``--threads`` value; None: ``$SAAF_THREADS``, else the default).

    0 means every usable CPU; a count above the usable CPUs is capped to them (more threads than CPUs only
    oversubscribe). Anything that is not a non-negative integer is a :class:`SaafError`.
    """
    env = os.environ if env is None else env
    cpus = usable_cpus()
    if threads is not None:
        name, raw = "--threads", threads
    elif env.get(ENV_VAR, "").strip():
        name, raw = ENV_VAR, env[ENV_VAR].strip()
    else:
        return ThreadPolicy(DEFAULT_THREADS, 1, "default", cpus)
    try:
        n = int(raw)
    except (TypeError, ValueError):
        raise SaafError(
            name, f"must be a whole number of threads (0 = all usable CPUs), got {raw!r}"
        ) from None
    if n < 0:
        raise SaafError(name, f"must be >= 0 (0 = all usable CPUs), got {n}")
    if n == 0:
        return ThreadPolicy(cpus, 1, f"{name}=0: every usable CPU", cpus)
    if n > cpus:
        return ThreadPolicy(cpus, 1, f"{name}={n}, capped to the usable CPUs", cpus)
    return ThreadPolicy(n, 1, f"{name}={n}", cpus)


def apply(threads: int | str | None = None) -> ThreadPolicy:
    """Resolve the policy and size every pool by it; call at process start (the CLI's entry point does).

    A later call may change the intra-op count; the inter-op pool keeps the size it got first (torch
    refuses to resize it once it exists).
    """
    global _APPLIED
    import torch

    policy = resolve(threads)
    for var in _POOL_ENV:
        os.environ[var] = str(policy.threads)
    torch.set_num_threads(policy.threads)
    if _APPLIED is None:
        try:
            torch.set_num_interop_threads(policy.interop)
        except RuntimeError:
            # Something already ran inter-op work (an embedding host that imported saaf late): its pool
            # stays as it is, and the report says so.
            policy = ThreadPolicy(
                policy.threads, torch.get_num_interop_threads(), policy.source, policy.usable_cpus
            )
    else:
        policy = ThreadPolicy(policy.threads, _APPLIED.interop, policy.source, policy.usable_cpus)
    _limit_blas(policy.threads)
    _APPLIED = policy
    return policy


def current() -> ThreadPolicy:
    """The applied policy, or (when nothing applied one) what the process's torch pools are now."""
    if _APPLIED is not None:
        return _APPLIED
    import torch

    return ThreadPolicy(
        torch.get_num_threads(), torch.get_num_interop_threads(), "not applied (torch's own)", usable_cpus()
    )


def _limit_blas(n: int) -> None:
    """numpy's OpenBLAS read its environment when numpy was imported (before the CLI parsed anything):
    resize its pool in place when threadpoolctl is there; without it only child processes follow."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(n, user_api="blas")
