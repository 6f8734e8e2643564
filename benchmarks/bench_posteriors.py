"""How honest is each learner's posterior? Tiger's listening accuracy under VBEM, SVI, NUTS and the
exact posterior, side by side (issue 12, part 6).

World: Tiger (accuracy 0.85, continuing: opening a door resets the tiger), 30 episodes of 10
steps from a uniformly random agent (seed 7). Learned: O[listen, s, :] for both states, under the
thesis' prior psi_0 = (5, 3, 3, 5) (Beta(5, 3) on P(hear-left | tiger-left) and on
P(hear-right | tiger-right), thesis 6.4.1); every other row known. Rewards are not used as
evidence (the Pyro model does not see them).

- exact: the Bayes-adaptive POMDP's hyperbelief with no pruning (``max_hyperstates=None``), a
  mixture of Dirichlets whose moments are exact; cross-checked by 2-D quadrature of
  prior x likelihood (forward-backward at every grid point).
- VBEM: ``vbem`` (mean field q(theta) q(s)).
- SVI: ``VariationalPosterior(learnable=True)`` under ``TraceEnum_ELBO`` on the collapsed model
  (mean-field over theta only: Dirichlet per row, the states summed out).
- NUTS: ``pyro.infer.NUTS`` on the collapsed model (its compiled likelihood), the Monte Carlo
  standard error of the mean from the effective sample size.

Run: ``.venv/bin/python benchmarks/bench_posteriors.py [--samples 1000] [--svi-steps 1500]``.
"""

from __future__ import annotations

import argparse
import math
import time

import torch


def setup(num_episodes=30, steps=10, seed=7):
    from ignota.models import RandomAgent, sample_episodes
    from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch, FixedParts, POMDPParameters
    from ignota.models.worlds import make_world

    world = make_world("tiger", accuracy=0.85)
    episodes = sample_episodes(world, RandomAgent(world.num_actions), num_episodes, torch.Generator().manual_seed(seed),
                               max_steps=steps)
    batch = EpisodeBatch.from_episodes(episodes, world.num_observations, world.num_actions)
    S, A, O = world.num_states, world.num_actions, world.num_observations
    listen = world.action_names.index("listen")
    obs_prior = torch.ones(A, S, O)
    obs_prior[listen] = torch.tensor([[5.0, 3.0], [3.0, 5.0]])
    prior = DirichletPrior(torch.ones(S), torch.ones(A, S, S), obs_prior, torch.ones(S, O))
    learned = torch.ones(A, S, dtype=torch.bool)
    learned[listen] = False
    fixed = FixedParts(initial=True, transition=True, observation=learned, initial_observation=True)
    return world, episodes, batch, prior, fixed, POMDPParameters.from_pomdp(world), listen


def beta_moments(a: torch.Tensor, j: int):
    m = (a[..., j] / a.sum(-1))
    return m, m * (1 - m) / (a.sum(-1) + 1)


def exact_bapomdp(world, episodes, listen):
    from ignota.inference.bapomdp import BayesAdaptivePOMDP

    op = torch.zeros(world.num_actions, world.num_states, world.num_observations)
    op[listen] = torch.tensor([[5.0, 3.0], [3.0, 5.0]])
    bap = BayesAdaptivePOMDP(world, observation_prior=op, max_hyperstates=None, condition_on_reward=False)
    b = None
    for ep in episodes:
        b = bap.initial_belief(ep.observations[0]) if b is None else bap.restart(b, ep.observations[0])
        for a, o in zip(ep.actions, ep.observations[1:]):
            b = bap.update(b, a, o)
    w = b.weights[0]
    phi = bap.alpha + b.counts[0].to(bap.alpha.dtype)  # (K, U)
    out = []
    for s, j in ((0, 0), (1, 1)):
        cells = [i for i, c in enumerate(bap.cells) if c[0] == "O" and c[1] == listen and c[2] == s]
        a = phi[:, cells]  # (K, 2)
        m, v = beta_moments(a, j)
        mean = (w * m).sum() / w.sum()
        second = (w * (v + m * m)).sum() / w.sum()
        out.append((mean.item(), math.sqrt(max(second.item() - mean.item() ** 2, 0.0))))
    return out, int((w > 0).sum())


def exact_grid(batch, known, listen, n=400):
    """Midpoint quadrature of Beta(5,3) x Beta(5,3) x p(o | theta) on an n x n grid."""
    from ignota.inference.forward_backward import expected_counts
    from ignota.models.bayes_pomdp import POMDPParameters

    x = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    logs = torch.empty(n, n)
    for i in range(n):
        for j in range(n):
            O = known.observation.clone()
            O[listen, 0] = torch.tensor([x[i], 1 - x[i]])
            O[listen, 1] = torch.tensor([1 - x[j], x[j]])
            p = POMDPParameters(known.initial, known.transition, O, known.initial_observation)
            logs[i, j] = expected_counts(p, batch).log_likelihood
    log_prior = (4 * x.log() + 2 * (1 - x).log())
    logp = logs + log_prior[:, None] + log_prior[None, :]
    w = (logp - logp.max()).exp()
    w = w / w.sum()
    mi, mj = (w.sum(1) * x).sum(), (w.sum(0) * x).sum()
    si = ((w.sum(1) * x * x).sum() - mi ** 2).sqrt()
    sj = ((w.sum(0) * x * x).sum() - mj ** 2).sqrt()
    return [(mi.item(), si.item()), (mj.item(), sj.item())]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--svi-steps", type=int, default=1500)
    ap.add_argument("--grid", type=int, default=0, help="also the quadrature check on an N x N grid (slow)")
    args = ap.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    import pyro
    from pyro.infer import MCMC, NUTS, SVI, TraceEnum_ELBO
    from pyro.optim import Adam

    from ignota.inference.vbem import VariationalPosterior, vbem
    from ignota.models.bayes_pomdp import bayes_pomdp_model

    world, episodes, batch, prior, fixed, known, listen = setup()
    rows = {}
    t0 = time.perf_counter()
    rows["exact (Bayes-adaptive hyperbelief)"], support = exact_bapomdp(world, episodes, listen)
    t_exact = time.perf_counter() - t0
    if args.grid:
        rows[f"exact ({args.grid}^2 quadrature)"] = exact_grid(batch, known, listen, args.grid)

    t0 = time.perf_counter()
    vb = vbem(batch, prior, init=prior, fixed=fixed, known=known, iterations=500, tolerance=1e-10)
    q = vb.posterior.observation[listen]
    rows["VBEM (mean field over theta and s)"] = [tuple(x.sqrt().item() if k else x.item()
                                                        for k, x in enumerate(beta_moments(q[s], s))) for s in (0, 1)]
    t_vb = time.perf_counter() - t0

    def model():
        bayes_pomdp_model(batch, prior, known, fixed)

    pyro.clear_param_store()
    pyro.set_rng_seed(0)
    guide = VariationalPosterior(prior, prior, known, fixed, learnable=True)
    svi = SVI(model, lambda: guide(batch), Adam({"lr": 0.05}),
              TraceEnum_ELBO(max_plate_nesting=1, num_particles=8, vectorize_particles=True,
                             strict_enumeration_warning=False))
    t0 = time.perf_counter()
    for _ in range(args.svi_steps):
        svi.step()
    t_svi = time.perf_counter() - t0
    qs = guide.concentrations().observation[listen].detach()
    rows["SVI (Dirichlet per row, states summed out)"] = [
        tuple(x.sqrt().item() if k else x.item() for k, x in enumerate(beta_moments(qs[s], s))) for s in (0, 1)]

    pyro.set_rng_seed(0)
    t0 = time.perf_counter()
    mcmc = MCMC(NUTS(model), num_samples=args.samples, warmup_steps=args.warmup, disable_progbar=True)
    mcmc.run()
    t_nuts = time.perf_counter() - t0
    draws = mcmc.get_samples()["observation"]  # (N, 2, 2): the two learned rows O[listen, s, :]
    from pyro.ops.stats import effective_sample_size

    nuts = []
    for s in (0, 1):
        x = draws[:, s, s]
        ess = effective_sample_size(x.reshape(1, -1, 1), chain_dim=0, sample_dim=1).item()
        nuts.append((x.mean().item(), x.std().item(), x.std().item() / math.sqrt(ess), ess))
    rows["NUTS"] = [(m, sd) for m, sd, _, _ in nuts]

    print(f"Tiger, {batch.num_episodes} episodes x {batch.max_length - 1} steps, prior (5, 3, 3, 5) on O[listen]; "
          f"truth 0.85; exact support {support} hyperstates")
    print("| method | P(hear-left given left): mean | sd | P(hear-right given right): mean | sd | seconds |")
    print("|---|---|---|---|---|---|")
    secs = {"exact (Bayes-adaptive hyperbelief)": t_exact, "VBEM (mean field over theta and s)": t_vb,
            "SVI (Dirichlet per row, states summed out)": t_svi, "NUTS": t_nuts}
    for name, ((m1, s1), (m2, s2)) in rows.items():
        print(f"| {name} | {m1:.4f} | {s1:.4f} | {m2:.4f} | {s2:.4f} | {secs.get(name, float('nan')):.1f} |")
    print(f"\nNUTS: {args.samples} samples after {args.warmup} warm-up; Monte Carlo s.e. of the means "
          f"{nuts[0][2]:.4f} and {nuts[1][2]:.4f} (effective sample sizes {nuts[0][3]:.0f}, {nuts[1][3]:.0f}); "
          f"SVI: {args.svi_steps} steps of Adam(0.05), 8 vectorised particles")


if __name__ == "__main__":
    main()
