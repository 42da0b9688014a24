"""MCMCStrategy (saaf.splat.mcmc): the relocation rule, relocation of dead Gaussians, 5 % growth to the
cap, covariance-shaped noise for transparent Gaussians only, and the loss term."""

from __future__ import annotations

import math

import pytest
import torch

from saaf.splat.mcmc import MCMCStrategy, add_by_opacity, inject_noise, relocate_dead, relocation
from test_splat_fit import tiny_scene  # noqa: F401 (the fixture)


def gaussians(opacities: list[float], seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    n = len(opacities)
    o = torch.tensor(opacities)
    raw = {
        "means": torch.randn(n, 3, generator=g),
        "quats": torch.randn(n, 4, generator=g),
        "scales": torch.log(torch.full((n, 3), 0.05)),
        "opacities": torch.logit(o),
        "sh0": torch.rand(n, 1, 3, generator=g),
    }
    params = {k: torch.nn.Parameter(v) for k, v in raw.items()}
    optimizers = {k: torch.optim.Adam([p], lr=1e-2) for k, p in params.items()}
    loss = sum(p.square().sum() for p in params.values())
    loss.backward()
    for opt in optimizers.values():
        opt.step()  # Adam moments exist, as they do mid-fit
    return params, optimizers


def test_one_copy_keeps_a_gaussian_and_n_copies_stack_to_its_opacity():
    o = torch.tensor([0.3, 0.7, 0.95])
    s = torch.full((3, 3), 0.1)
    new_o, new_s = relocation(o, s, torch.ones(3, dtype=torch.long))
    torch.testing.assert_close(new_o, o)
    torch.testing.assert_close(new_s, s)
    for n in (2, 3, 7):
        new_o, new_s = relocation(o, s, torch.full((3,), n))
        torch.testing.assert_close(1 - (1 - new_o) ** n, o)  # the copies composite to the one
        assert bool((new_s < s).all())  # and are each smaller
    # Two copies, by hand: o' = 1 - sqrt(1 - o); the scale is o / (2 o' - o'^2 / sqrt 2) of the one's.
    new_o, new_s = relocation(o, s, torch.full((3,), 2))
    op = 1 - torch.sqrt(1 - o)
    torch.testing.assert_close(new_s[:, 0], 0.1 * o / (2 * op - op**2 / math.sqrt(2)))


def test_dead_gaussians_move_onto_live_ones_and_start_afresh():
    torch.manual_seed(0)
    params, optimizers = gaussians([0.001, 0.9, 0.002, 0.6, 0.8])
    live_means = params["means"].detach()[[1, 3, 4]].clone()
    assert relocate_dead(params, optimizers, min_opacity=0.005) == 2
    means = params["means"].detach()
    assert len(means) == 5
    for i in (0, 2):  # each dead one now sits on a live one
        assert min(float((means[i] - m).norm()) for m in live_means) < 1e-6
    assert float(torch.sigmoid(params["opacities"].detach()).min()) >= 0.005 - 1e-6
    state = optimizers["means"].state[params["means"]]
    assert float(state["exp_avg"][[0, 2]].abs().sum()) == 0.0
    assert optimizers["means"].param_groups[0]["params"][0] is params["means"]


def test_growth_is_five_percent_per_round_and_stops_at_the_cap():
    params, optimizers = gaussians([0.5] * 40)
    assert add_by_opacity(params, optimizers, cap_max=1000, min_opacity=0.005) == 2
    assert len(params["means"]) == 42 and len(params["sh0"]) == 42
    assert len(optimizers["sh0"].state[params["sh0"]]["exp_avg"]) == 42
    assert add_by_opacity(params, optimizers, cap_max=43, min_opacity=0.005) == 1
    assert add_by_opacity(params, optimizers, cap_max=43, min_opacity=0.005) == 0
    assert len(params["quats"]) == 43


def test_noise_moves_transparent_gaussians_only():
    torch.manual_seed(1)
    params, _ = gaussians([0.9, 0.0001])
    before = params["means"].detach().clone()
    inject_noise(params, scaler=1e3)
    moved = (params["means"].detach() - before).norm(dim=-1)
    assert float(moved[0]) < 1e-9 < float(moved[1])


def test_schedule_and_loss_term():
    st = MCMCStrategy(cap_max=100, refine_start_iter=10, refine_stop_iter=50, refine_every=10, noise_lr=0.0)
    params, optimizers = gaussians([0.001, 0.5, 0.5, 0.5])
    assert st.step_post_backward(params, optimizers, {}, 10, {}) == {"relocated": 0, "added": 0}
    assert st.step_post_backward(params, optimizers, {}, 20, {}) == {"relocated": 1, "added": 0}
    assert len(params["means"]) == 4  # 1.05 x 4 rounds down: no growth on 4
    reg = st.regularization(params)
    reg.backward()
    assert float(reg.detach()) > 0
    assert float(params["opacities"].grad.min()) > 0  # the term pulls opacities down


@pytest.mark.parametrize("bad", [{"sh0"}, set()])
def test_sanity_names_what_is_missing(bad):
    params, optimizers = gaussians([0.5])
    for k in bad:
        optimizers.pop(k)
    if bad:
        with pytest.raises(ValueError, match="differ"):
            MCMCStrategy().check_sanity(params, optimizers)
    else:
        MCMCStrategy().check_sanity(params, optimizers)


def test_an_mcmc_fit_holds_its_budget_and_learns(tiny_scene):  # noqa: F811 (the imported fixture)
    """``--densify mcmc``: the count grows by relocation and 5 % rounds up to cap_max, never past it,
    and the fit reaches the default strategy's held-out quality class on the tiny scene."""
    import dataclasses

    from saaf.errors import SaafError
    from saaf.splat.fit import SplatConfig, fit_scene
    from test_splat_fit import small_cfg, spec

    torch.set_num_threads(1)
    mcmc = MCMCStrategy(cap_max=700, refine_start_iter=20, refine_stop_iter=0, refine_every=20)
    cfg = dataclasses.replace(small_cfg(), densify="mcmc", mcmc=mcmc)
    g, m = fit_scene(spec(tiny_scene).load(), cfg)
    assert 600 < m["n_gaussians"] <= 700, m["n_gaussians"]
    assert m["test_psnr"] > 18.0, m
    with pytest.raises(SaafError, match="--densify"):
        SplatConfig(densify="gradient")
    with pytest.raises(SaafError, match="--mcmc.cap-max"):
        SplatConfig(mcmc=MCMCStrategy(cap_max=0))
