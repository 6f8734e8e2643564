"""Forward-backward against brute-force enumeration, pyro's DiscreteHMM and autograd."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from ignota.inference.forward_backward import forward_backward


def random_problem(g, B, T, S, A, O):
    init = torch.rand(S, generator=g) + 0.1
    init /= init.sum()
    trans = torch.rand(A, S, S, generator=g) + 0.05
    trans /= trans.sum(-1, keepdim=True)
    emis = torch.rand(S, O, generator=g) + 0.05
    emis /= emis.sum(-1, keepdim=True)
    obs = torch.randint(O, (B, T), generator=g)
    acts = torch.randint(A, (B, T - 1), generator=g)
    return init, trans, emis, obs, acts


def brute_force(init, trans, lik, acts, length):
    """Enumerate all state sequences of one episode: log p, gamma (T, S), xi counts (A, S, S)."""
    S = init.shape[0]
    A = trans.shape[0]
    total = 0.0
    gamma = torch.zeros(length, S)
    xi = torch.zeros(A, S, S)
    for seq in itertools.product(range(S), repeat=length):
        p = init[seq[0]] * lik[0, seq[0]]
        for t in range(1, length):
            p = p * trans[acts[t - 1], seq[t - 1], seq[t]] * lik[t, seq[t]]
        total += p
        for t in range(length):
            gamma[t, seq[t]] += p
        for t in range(1, length):
            xi[acts[t - 1], seq[t - 1], seq[t]] += p
    return math.log(total), gamma / total, xi / total


@pytest.mark.parametrize("B,T,S,A,O", [(1, 1, 3, 2, 2), (3, 4, 3, 2, 4), (2, 5, 2, 3, 3), (4, 3, 4, 1, 2)])
def test_against_enumeration(generator, B, T, S, A, O):
    init, trans, emis, obs, acts = random_problem(generator, B, T, S, A, O)
    lik = emis.T[obs]  # (B, T, S)
    res = forward_backward(init, trans, lik, acts)
    xi_total = torch.zeros(A, S, S)
    for b in range(B):
        ll, gamma, xi = brute_force(init, trans, lik[b], acts[b], T)
        assert res.log_likelihood[b].item() == pytest.approx(ll, abs=1e-10)
        torch.testing.assert_close(res.posterior[b], gamma, atol=1e-10, rtol=0)
        xi_total += xi
    torch.testing.assert_close(res.transition_counts, xi_total, atol=1e-10, rtol=0)
    torch.testing.assert_close(res.initial_counts, res.posterior[:, 0].sum(0))


def test_variable_lengths_match_separate_runs(generator):
    init, trans, emis, obs, acts = random_problem(generator, 4, 6, 3, 2, 3)
    lengths = torch.tensor([6, 1, 3, 5])
    lik = emis.T[obs]
    # garbage past the end must not matter
    acts = acts.clone()
    acts[2, 2:] = 7
    res = forward_backward(init, trans, lik, acts, lengths)
    counts = torch.zeros(2, 3, 3)
    for b, n in enumerate(lengths.tolist()):
        one = forward_backward(init, trans, lik[b:b + 1, :n], acts[b:b + 1, :n - 1])
        assert res.log_likelihood[b].item() == pytest.approx(one.log_likelihood.item(), abs=1e-12)
        torch.testing.assert_close(res.posterior[b, :n], one.posterior[0])
        assert res.posterior[b, n:].abs().max().item() == 0 if n < 6 else True
        counts += one.transition_counts
    torch.testing.assert_close(res.transition_counts, counts)


@pytest.mark.parametrize("batch_shape", [(), (5,), (2, 4)])
def test_against_pyro_discrete_hmm(generator, batch_shape):
    """pyro.distributions.DiscreteHMM with per-step transition logits indexed by the action.
    Pyro's initial distribution is over the state *before* the first emission, so step 0's
    transition rows are all I and its initial_logits are arbitrary."""
    import pyro.distributions as dist

    S, A, O, T = 3, 2, 4, 7
    n = int(torch.tensor(batch_shape).prod().item()) if batch_shape else 1
    init, trans, emis, obs, acts = random_problem(generator, n, T, S, A, O)
    log_t = trans.log().requires_grad_(True)
    step_logits = torch.cat(
        [init.log().expand(n, 1, S, S), log_t[acts]], dim=1
    )  # (n, T, S, S)
    hmm = dist.DiscreteHMM(
        torch.zeros(batch_shape + (S,)),
        step_logits.reshape(batch_shape + (T, S, S)),
        dist.Categorical(probs=emis),
    )
    pyro_ll = hmm.log_prob(obs.reshape(batch_shape + (T,)))
    res = forward_backward(init, trans, emis.T[obs], acts)
    torch.testing.assert_close(res.log_likelihood.reshape(batch_shape), pyro_ll.detach(), atol=1e-10, rtol=0)
    # Fisher identity: d sum ln p / d logits[a, s, s'] = xi[a, s, s'] - T[a, s, s'] sum_s'' xi[a, s, s'']
    # (pyro normalises the logits with log_softmax, hence the second term)
    (grad,) = torch.autograd.grad(pyro_ll.sum(), log_t)
    xi = res.transition_counts
    torch.testing.assert_close(xi - trans * xi.sum(-1, keepdim=True), grad, atol=1e-9, rtol=0)


def test_long_sequence_is_finite(generator):
    init, trans, emis, obs, acts = random_problem(generator, 2, 100_000, 4, 2, 5)
    res = forward_backward(init, trans, emis.T[obs], acts)
    assert torch.isfinite(res.log_likelihood).all()
    assert res.log_likelihood.max().item() < -1e4  # far below float64's exp range: scaling works
    torch.testing.assert_close(res.posterior.sum(-1), torch.ones(2, 100_000))
    assert res.transition_counts.sum().item() == pytest.approx(2 * 99_999, rel=1e-9)


def test_subnormalised_parameters_change_only_the_normaliser(generator):
    init, trans, emis, obs, acts = random_problem(generator, 3, 5, 3, 2, 3)
    lik = emis.T[obs]
    a = forward_backward(init, trans, lik, acts)
    b = forward_backward(init * 0.5, trans * 0.9, lik * 0.7, acts)
    torch.testing.assert_close(a.posterior, b.posterior)
    torch.testing.assert_close(b.log_likelihood, a.log_likelihood + math.log(0.5) + 4 * math.log(0.9) + 5 * math.log(0.7))


def test_errors(generator):
    init, trans, emis, obs, acts = random_problem(generator, 2, 4, 3, 2, 3)
    lik = emis.T[obs]
    with pytest.raises(ValueError, match="actions must have shape"):
        forward_backward(init, trans, lik, acts[:, :2])
    with pytest.raises(ValueError, match="actions must lie in"):
        forward_backward(init, trans, lik, acts + 5)
    with pytest.raises(ValueError, match="lengths must lie"):
        forward_backward(init, trans, lik, acts, torch.tensor([0, 4]))
    lik0 = lik.clone()
    lik0[1, 2] = 0
    with pytest.raises(ValueError, match="episode 1 has probability zero .* step 2"):
        forward_backward(init, trans, lik0, acts)


@pytest.mark.gpu
def test_cuda_matches_cpu(generator):
    """The same call on CUDA tensors gives the CPU's numbers (needs a CUDA device)."""
    if not torch.cuda.is_available():
        pytest.fail("the gpu tier needs a CUDA device")
    init, trans, emis, obs, acts = random_problem(generator, 8, 300, 6, 3, 5)
    lengths = torch.randint(1, 301, (8,), generator=generator)
    cpu = forward_backward(init, trans, emis.T[obs], acts, lengths)
    dev = forward_backward(init.cuda(), trans.cuda(), emis.T[obs].cuda(), acts.cuda(), lengths.cuda())
    torch.testing.assert_close(dev.log_likelihood.cpu(), cpu.log_likelihood)
    torch.testing.assert_close(dev.posterior.cpu(), cpu.posterior)
    torch.testing.assert_close(dev.transition_counts.cpu(), cpu.transition_counts)


@pytest.mark.parametrize("method", ["numba", "loop", "scan"])
def test_expected_counts_against_enumeration(method):
    """The POMDP E-step (action-dependent observations with a first-observation row, rewards as
    observations, occupancy rewards) against enumeration of all state paths of each episode, for
    each forward-backward (the compiled one accumulates the observation counts in its pass)."""
    from ignota.inference.forward_backward import expected_counts
    from ignota.models.bayes_pomdp import EpisodeBatch, POMDPParameters

    g = torch.Generator().manual_seed(5)
    S, A, O, K = 3, 2, 2, 2
    p = POMDPParameters.random(S, A, O, g, tied=False, num_rewards=K)
    values = torch.tensor([-1.0, 2.0])
    batch = EpisodeBatch.from_lists([[0, 1, 1, 0], [1, 0], [1, 1, 0]], [[0, 1, 1], [1], [1, 0]],
                                    [[-1.0, 2.0, 2.0], [-1.0], [2.0, -1.0]], num_observations=O, num_actions=A)
    symbols = batch.reward_symbols(values)
    got = expected_counts(p, batch, symbols, occupancy_rewards=True, method=method)
    want = {k: torch.zeros_like(v) for k, v in p.tables().items()}
    r_sum, r_w, total_ll = torch.zeros(A, S), torch.zeros(A, S), 0.0
    for b in range(batch.num_episodes):
        n = int(batch.lengths[b])
        o, a, k = batch.observations[b, :n], batch.actions[b, : n - 1], symbols[b, : n - 1]
        r = batch.rewards[b, : n - 1]
        paths = list(itertools.product(range(S), repeat=n))
        weights = []
        for s in paths:
            w = p.initial[s[0]] * p.initial_observation[s[0], o[0]]
            for t in range(1, n):
                w = w * p.reward[a[t - 1], s[t - 1], k[t - 1]] * p.transition[a[t - 1], s[t - 1], s[t]] * p.observation[a[t - 1], s[t], o[t]]
            weights.append(w)
        z = sum(weights)
        total_ll += math.log(z)
        for s, w in zip(paths, weights):
            w = w / z
            want["initial"][s[0]] += w
            want["initial_observation"][s[0], o[0]] += w
            for t in range(1, n):
                want["transition"][a[t - 1], s[t - 1], s[t]] += w
                want["observation"][a[t - 1], s[t], o[t]] += w
                want["reward"][a[t - 1], s[t - 1], k[t - 1]] += w
                r_sum[a[t - 1], s[t - 1]] += w * r[t - 1]
                r_w[a[t - 1], s[t - 1]] += w
    assert got.log_likelihood.item() == pytest.approx(total_ll, abs=1e-10)
    for name, table in want.items():
        torch.testing.assert_close(getattr(got, name), table, atol=1e-10, rtol=0)
    torch.testing.assert_close(got.reward_sum, r_sum, atol=1e-10, rtol=0)
    torch.testing.assert_close(got.reward_weight, r_w, atol=1e-10, rtol=0)


# ------------------------------------------------------------------ the compiled and scan paths
IMPLEMENTATIONS = ("numba", "scan")


def _compare(a, b, tol=1e-8):
    for name in ("log_likelihood", "posterior", "transition_counts", "initial_counts"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=tol, rtol=0, msg=name)


@pytest.mark.parametrize("method", IMPLEMENTATIONS)
@pytest.mark.parametrize("B,T,S,A,O", [(1, 1, 3, 2, 2), (5, 9, 4, 3, 3), (3, 6, 2, 1, 2)])
def test_fast_paths_match_the_reference_on_batches(generator, method, B, T, S, A, O):
    init, trans, emis, obs, acts = random_problem(generator, B, T, S, A, O)
    lengths = torch.randint(1, T + 1, (B,), generator=generator)
    lengths[0] = T
    lik = emis.T[obs]
    ref = forward_backward(init, trans, lik, acts, lengths, method="loop")
    _compare(forward_backward(init, trans, lik, acts, lengths, method=method), ref)
    # per-episode initial beliefs and sub-normalised (VB) parameters
    per = torch.rand(B, S, generator=generator) + 0.1
    _compare(forward_backward(per, trans * 0.8, lik * 0.6, acts, lengths, method=method),
             forward_backward(per, trans * 0.8, lik * 0.6, acts, lengths, method="loop"))


def test_fast_paths_handle_zero_transitions(generator):
    """Deterministic rows (Tiger's listen keeps the state): zeros in T must not give NaN."""
    init, trans, emis, obs, acts = random_problem(generator, 3, 12, 3, 2, 3)
    trans = trans.clone()
    trans[0] = torch.eye(3)
    lik = emis.T[obs]
    ref = forward_backward(init, trans, lik, acts, method="loop")
    for method in IMPLEMENTATIONS:
        _compare(forward_backward(init, trans, lik, acts, method=method), ref)


def test_fast_paths_on_one_long_sequence(generator):
    init, trans, emis, obs, acts = random_problem(generator, 1, 100_000, 3, 2, 4)
    lik = emis.T[obs]
    ref = forward_backward(init, trans, lik, acts, method="loop")
    for method in IMPLEMENTATIONS:
        res = forward_backward(init, trans, lik, acts, method=method)
        # the log-likelihood is a sum of 10^5 terms: 1e-8 relative
        assert res.log_likelihood.item() == pytest.approx(ref.log_likelihood.item(), rel=1e-12, abs=1e-8)
        torch.testing.assert_close(res.posterior, ref.posterior, atol=1e-8, rtol=0)
        torch.testing.assert_close(res.transition_counts, ref.transition_counts, atol=1e-8, rtol=1e-12)


@pytest.mark.parametrize("method", IMPLEMENTATIONS)
def test_fast_paths_name_the_impossible_step(generator, method):
    init, trans, emis, obs, acts = random_problem(generator, 2, 4, 3, 2, 3)
    lik = emis.T[obs].clone()
    lik[1, 2] = 0
    with pytest.raises(ValueError, match="episode 1 has probability zero .* step 2"):
        forward_backward(init, trans, lik, acts, method=method)
    with pytest.raises(ValueError, match="method must be one of"):
        forward_backward(init, trans, lik, acts, method="fast")


def test_scan_log_likelihood_gradients_match_finite_differences(generator):
    from ignota.inference.forward_backward import log_likelihood

    init, trans, emis, obs, acts = random_problem(generator, 3, 7, 3, 2, 3)
    lengths = torch.tensor([7, 4, 1])
    lik = emis.T[obs]
    params = [init.clone().requires_grad_(True), trans.clone().requires_grad_(True), lik.clone().requires_grad_(True)]
    f = lambda i, t, l: log_likelihood(i, t, l, acts, lengths).sum()  # noqa: E731
    torch.testing.assert_close(f(*params).detach(), forward_backward(init, trans, lik, acts, lengths).log_likelihood.sum())
    assert torch.autograd.gradcheck(f, params, eps=1e-6, atol=1e-7)
    # and d ln P / d ln L_t(s) is the posterior gamma_t(s) (the identity the scan's posteriors use)
    (g,) = torch.autograd.grad(f(*params), params[2])
    torch.testing.assert_close(g * lik, forward_backward(init, trans, lik, acts, lengths).posterior)


def test_choose_method():
    from ignota.inference.forward_backward import choose_method

    assert choose_method(1, 100_000, 11) == "numba"
    assert choose_method(100, 1000, 200) == "loop"
    assert choose_method(100, 1000, 11, requires_grad=True) == "scan"
    assert choose_method(100, 300, 11, device="cuda") == "scan"


# ------------------------------------------------------------------ Viterbi
@pytest.mark.parametrize("method", ["numba", "loop"])
def test_viterbi_against_enumeration(generator, method):
    from ignota.inference.viterbi import viterbi

    B, T, S, A, O = 4, 5, 3, 2, 3
    init, trans, emis, obs, acts = random_problem(generator, B, T, S, A, O)
    trans = trans.clone()
    trans[1, 0] = torch.tensor([0.0, 0.3, 0.7])  # a zero transition
    lengths = torch.tensor([5, 1, 3, 4])
    lik = emis.T[obs]
    paths, best = viterbi(init, trans, lik, acts, lengths, method=method)
    for b in range(B):
        n = int(lengths[b])

        def logp(seq):
            v = math.log(init[seq[0]]) + math.log(lik[b, 0, seq[0]])
            for t in range(1, n):
                p = trans[acts[b, t - 1], seq[t - 1], seq[t]].item()
                v += (math.log(p) if p > 0 else -math.inf) + math.log(lik[b, t, seq[t]])
            return v

        seq = max(itertools.product(range(S), repeat=n), key=logp)
        assert paths[b, :n].tolist() == list(seq)
        assert paths[b, n:].abs().sum().item() == 0
        assert best[b].item() == pytest.approx(logp(seq), abs=1e-10)


@pytest.mark.parametrize("tied", [True, False])
def test_compiled_e_step_reads_the_observation_table(tied):
    """Without a reward table the compiled E-step reads the observation table through the
    symbols (no likelihood array, no posterior unless asked): every count, the log-likelihood and
    the posterior equal the reference loop's on ragged episodes with several actions."""
    from ignota.inference.forward_backward import expected_counts
    from ignota.models.bayes_pomdp import EpisodeBatch, POMDPParameters

    g = torch.Generator().manual_seed(11)
    S, A, O = 4, 3, 5
    p = POMDPParameters.random(S, A, O, g, tied=tied)
    obs = [[int(x) for x in torch.randint(O, (n,), generator=g)] for n in (7, 1, 4, 9)]
    acts = [[int(x) for x in torch.randint(A, (len(o) - 1,), generator=g)] for o in obs]
    batch = EpisodeBatch.from_lists(obs, acts, num_observations=O, num_actions=A)
    for keep in (False, True):
        ref = expected_counts(p, batch, keep_posterior=keep, method="loop")
        got = expected_counts(p, batch, keep_posterior=keep, method="numba")
        for name in ("initial", "transition", "observation", "initial_observation", "log_likelihood", "posterior"):
            want, have = getattr(ref, name), getattr(got, name)
            if want is None:
                assert have is None, name
            else:
                torch.testing.assert_close(have, want, rtol=1e-10, atol=1e-12, msg=name)
