"""The thread policy: where the count comes from, its bounds, and that it reaches torch and the CLI."""

from __future__ import annotations

import os

import pytest
import torch

from saaf import threads
from saaf.errors import SaafError


@pytest.fixture
def four_cpus(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})


@pytest.fixture
def restore_pools(monkeypatch):
    """apply() writes the pool variables and torch's count: put both back after the test."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", threads.ENV_VAR):
        monkeypatch.delenv(var, raising=False)
    yield
    torch.set_num_threads(1)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")


def test_default_is_one_thread_whatever_the_cpus(four_cpus):
    p = threads.resolve(None, env={})
    assert (p.threads, p.interop, p.usable_cpus, p.source) == (1, 1, 4, "default")


def test_option_beats_environment_and_zero_means_every_cpu(four_cpus):
    env = {threads.ENV_VAR: "3"}
    assert threads.resolve(None, env=env).threads == 3
    assert threads.resolve(2, env=env).threads == 2
    assert threads.resolve(0, env=env).threads == 4
    assert threads.resolve(None, env={threads.ENV_VAR: " 0 "}).threads == 4
    assert threads.resolve(None, env={threads.ENV_VAR: ""}).source == "default"


def test_count_above_the_affinity_mask_is_capped(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {5})
    p = threads.resolve(8, env={})
    assert (p.threads, p.usable_cpus) == (1, 1)
    assert "capped" in p.source


@pytest.mark.parametrize("bad", ["two", "1.5", -1, "-3"])
def test_bad_counts_are_user_errors(bad):
    with pytest.raises(SaafError) as e:
        threads.resolve(bad, env={})
    assert str(e.value).startswith("--threads:")
    with pytest.raises(SaafError) as e:
        threads.resolve(None, env={threads.ENV_VAR: str(bad)})
    assert str(e.value).startswith(f"{threads.ENV_VAR}:")


def test_apply_sizes_torch_blas_and_the_environment(four_cpus, restore_pools):
    from threadpoolctl import threadpool_info

    p = threads.apply(2)
    assert p.threads == 2 and torch.get_num_threads() == 2
    assert os.environ["OMP_NUM_THREADS"] == "2" and os.environ["OPENBLAS_NUM_THREADS"] == "2"
    assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == {2}
    assert threads.current() == p
    # A second call resizes the intra-op pool; the inter-op pool keeps its first size.
    q = threads.apply(1)
    assert torch.get_num_threads() == 1 and q.interop == p.interop
    assert "threads 1 (--threads=1; inter-op" in q.describe()


def test_cli_threads_option_and_version_line(restore_pools):
    from typer.testing import CliRunner

    from saaf.app.cli import app

    res = CliRunner().invoke(app, ["--threads", "1", "version"])
    assert res.exit_code == 0, res.output
    assert "threads 1 (--threads=1; inter-op" in res.output
    res = CliRunner().invoke(app, ["--threads", "many", "version"])
    assert res.exit_code != 0
