"""The baselines' networks: LSTM+GMM's mixture and BC+GSA's abstract states, trained by behavior cloning."""

import pytest
import torch

from torchrl_test.data import window_replay_buffer
from torchrl_test.data.synthetic import synthetic_trajectories
from torchrl_test.modules.baselines import GMM, GSAPolicyNet, LSTMGMMNet
from torchrl_test.objectives.behavior_cloning import BCLoss


@pytest.fixture(scope="module")
def steps():
    return synthetic_trajectories(6, seed=0)


@pytest.mark.parametrize("net_cls", [LSTMGMMNet, GSAPolicyNet])
def test_bc_loss_decreases(net_cls, steps):
    torch.manual_seed(0)
    kwargs = {"hidden_size": 32} if net_cls is LSTMGMMNet else {"hidden": 32}
    net = net_cls.from_example(steps, seed=0, **kwargs)
    if net_cls is GSAPolicyNet:
        net.fit_abstraction(steps, seed=0)
    loss = BCLoss(net.make_actor())
    windows = window_replay_buffer(steps, 5, 32)
    windows.set_rng(torch.Generator().manual_seed(0))
    batch = windows.sample()
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    first = float(loss(batch)["loss_bc"].detach())
    for _ in range(60):
        opt.zero_grad()
        loss(batch)["loss_bc"].backward()
        opt.step()
    assert float(loss(batch)["loss_bc"].detach()) < first - 1.0


def test_gsa_abstract_state_is_the_nearest_centre(steps):
    net = GSAPolicyNet.from_example(steps, hidden=8, seed=0)
    with pytest.raises(RuntimeError, match="fit_abstraction"):
        net(steps[:2].copy())
    net.fit_abstraction(steps, seed=0)
    out = net(steps[:10].copy())
    c = (net._cluster_features(steps[:10]) - net.cluster_mean) / net.cluster_std
    nearest = torch.cdist(c, net.centers).argmin(-1)
    assert torch.equal(out["abstract_state"], nearest)
    assert len(out["abstract_state"].unique()) >= 1 and int(out["abstract_state"].max()) < net.num_clusters


def test_gmm_mode_and_log_prob():
    d = GMM(torch.tensor([[0.0, 3.0]]), torch.tensor([[[1.0, 1.0], [-2.0, 0.5]]]), torch.ones(1, 2, 2))
    assert d.deterministic_sample.tolist() == [[-2.0, 0.5]]
    lp = d.log_prob(torch.zeros(1, 2))
    w = torch.softmax(torch.tensor([0.0, 3.0]), 0)
    normal = torch.distributions.Normal(torch.tensor([[1.0, 1.0], [-2.0, 0.5]]), 1.0)
    expected = torch.logsumexp(w.log() + normal.log_prob(torch.zeros(2)).sum(-1), 0)
    assert float(lp) == pytest.approx(float(expected), abs=1e-5)


def test_mixture_scales_keep_a_floor_of_a_tenth_of_a_standardized_action(steps):
    # a collapsed mixture (scales near 0) acts with the wrong mode: the floor keeps them apart
    net = LSTMGMMNet.from_example(steps[:10].unsqueeze(0), hidden_size=8, seed=0)  # the default floor
    with torch.no_grad():
        net.head.bias.fill_(-30.0)
    scale = net(steps[:10].unsqueeze(0).copy())["gmm", "scale"]
    torch.testing.assert_close(scale, torch.full_like(scale, 0.1))
