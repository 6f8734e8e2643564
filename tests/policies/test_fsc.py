"""FSC module and padded population (thesis 4.4, 5.3.1)."""

import pytest
import torch

from ignota.policies.fsc import FSC, FSCPopulation, write_pg


def test_boltzmann_map_matches_formula(generator):
    f = FSC.random(3, 4, 2, generator, tau=0.7)
    mu_a, mu_c = f()
    w = f.action_weights.detach()
    expected = torch.exp(w / 0.7) / torch.exp(w / 0.7).sum(-1, keepdim=True)
    torch.testing.assert_close(mu_a, expected)
    torch.testing.assert_close(mu_c.sum(-1), torch.ones(3, 2))


def test_population_masks_padding(generator):
    small = FSC.random(2, 3, 2, generator)
    big = FSC.random(4, 3, 2, generator)
    pop = FSCPopulation.from_fscs([small, big], max_states=5)
    with torch.no_grad():  # parameters of a module: written under no_grad
        pop.transition_weights[0, :, :, 2:] = 50.0  # padding must not leak into the softmax
        pop.action_weights[0, 2:] = -7.0
    mu_a, mu_c = pop.action_probs().detach(), pop.transition_probs().detach()
    torch.testing.assert_close(mu_a[0, :2], small.action_probs().detach())
    torch.testing.assert_close(mu_c[0, :2, :, :2], small.transition_probs().detach())
    assert float(mu_c[0, :, :, 2:].abs().sum()) == 0.0 and float(mu_a[0, 2:].abs().sum()) == 0.0
    torch.testing.assert_close(mu_c[1, :4, :, :4], big.transition_probs().detach())
    back = pop.member(0)
    assert back.num_states == 2
    torch.testing.assert_close(back.transition_weights.detach(), small.transition_weights.detach())


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="transition_weights"):
        FSC(torch.ones(2, 3), torch.ones(3, 2, 3))
    with pytest.raises(ValueError, match="tau"):
        FSC(torch.ones(2, 3), torch.ones(2, 2, 2), tau=0.0)
    with pytest.raises(ValueError, match="sizes"):
        FSCPopulation(torch.ones(2, 3, 2), torch.ones(2, 3, 2, 3), [1, 4])


def test_pg_export_of_deterministic_controller(tmp_path):
    aw = torch.tensor([[0.0, 100.0], [100.0, 0.0]])
    tw = torch.zeros(2, 3, 2)
    tw[0, :, 1] = 100.0
    tw[1, 0, 0] = 100.0
    tw[1, 1:, 1] = 100.0
    f = FSC(aw, tw, tau=1.0, initial_state=1)
    path = write_pg(f, tmp_path / "c.pg")
    # node 0 is the initial state (old 1): action 0; on o=0 -> old 0 (new 1), else stays (new 0)
    assert path.read_text().splitlines() == ["0 0  1 0 0", "1 1  0 0 0"]
    with pytest.raises(ValueError, match="not deterministic"):
        FSC.uniform(2, 2, 3).to_pg(tmp_path / "u.pg")
