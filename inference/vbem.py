"""Variational Bayesian EM for POMDPs (thesis 6.3.3, eq. 6.35-6.51; MacKay 1997, Beal 2003).

q(theta, s) = q(I) q(T) q(Z) q(s_{1:T}) with Dirichlet factors. Each iteration:

- VBE step (eq. 6.44-6.51): forward-backward on the sub-normalised parameters
  exp(E_q[ln theta]) = exp(psi(alpha) - psi(sum alpha)); its log-normaliser is ln Z(o).
- bound: F = ln Z(o) - KL(q(theta) || p(theta)), exact, the Dirichlet KL summed over the learned
  rows, computed for the q(theta) that entered the VBE step (as hmmlearn's
  ``VariationalCategoricalHMM``); it never decreases (a :class:`~.baum_welch.ConvergenceMonitor`
  raises otherwise).
- VBM step (eq. 6.41-6.43): alpha = prior + expected counts.

Rows held fixed (:class:`~ignota.models.bayes_pomdp.FixedParts`) use their known values in the VBE
step, keep q = prior and contribute no KL. The posterior is exposed as a Pyro guide
(:class:`VariationalPosterior`) over the sites of :func:`~ignota.models.bayes_pomdp.bayes_pomdp_model`.

Typical use (learn only the observation rows of a known world, plan in the MAP model)::

    batch = EpisodeBatch.from_episodes(episodes, world.num_observations, world.num_actions)
    known = POMDPParameters.from_pomdp(world)
    prior = DirichletPrior.uniform(S, A, O, tied=False)           # then set the rows you learn
    fixed = FixedParts.learn_only("observation")
    result = vbem(batch, prior, init=prior, fixed=fixed, known=known, iterations=100)
    planner_model = result.map_model().to_pomdp(template=world)   # or result.posterior_mean()

The same algorithm on a model you wrote (:func:`vbem_model`): its Dirichlet sites, tied rows and
fixed rows are read from a trace, and the result's guide trains under SVI or sits beside NUTS::

    def model(batch):                       # e.g. one transition Dirichlet per state, shared by all actions
        I = pyro.sample("initial", dist.Dirichlet(torch.ones(S)))
        T = pyro.sample("transition", dist.Dirichlet(torch.ones(S, S)).to_event(1)).expand(A, S, S)
        Z = pyro.sample("observation", dist.Dirichlet(torch.ones(S, O)).to_event(1))
        with pyro.plate("episodes", batch.num_episodes, dim=-1):
            pyro.sample("observations", episode_likelihood(I, T, Z, batch.actions, batch.lengths, tied=True),
                        obs=batch.observations)

    result = vbem_model(model, batch, generator=torch.Generator().manual_seed(0), restarts=3)
    result.posterior_mean(), result.guide.concentrations
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from torch import Tensor

from ignota.models.bayes_pomdp import (
    DirichletPrior,
    EpisodeBatch,
    ExpectedCounts,
    FixedParts,
    POMDPParameters,
    bayes_pomdp_model,
)

from .estep import ConvergenceMonitor, e_step, prepare_rewards, with_known

__all__ = ["VBEMResult", "vbem", "vb_e_step", "vb_m_step", "lower_bound", "VariationalPosterior", "model_and_guide",
           "DirichletGuide", "ModelVBEMResult", "vbem_model"]


@dataclass
class VBEMResult:
    """What :func:`vbem` returns.

    Attributes
    ----------
    posterior : DirichletPrior, q(theta) after the last VBM step
    prior : DirichletPrior
    trace : list of float, F at each iteration (for the q(theta) entering it)
    iterations : int
    converged : bool
    counts : ExpectedCounts of the last VBE step
    reward_function : Tensor ``(A, S)`` or None: the learned R[a, s] (posterior-mean reward under
        "observation", occupancy-weighted mean under "occupancy")
    reward_values : Tensor ``(K,)`` or None
    known, fixed : the known rows, as given
    seconds : float
    """

    posterior: DirichletPrior
    prior: DirichletPrior
    trace: list[float]
    iterations: int
    converged: bool
    counts: ExpectedCounts
    reward_function: Tensor | None = None
    reward_values: Tensor | None = None
    known: POMDPParameters | None = None
    fixed: FixedParts | None = None
    seconds: float = 0.0
    final_bound: float = float("nan")
    restarts: list[float] = field(default_factory=list)

    def posterior_mean(self) -> POMDPParameters:
        """E_q[theta] with the known rows in place (the thesis' 'expectation' model, 6.4.2)."""
        return with_known(self.posterior.mean(), self.known, self.fixed)

    def map_model(self) -> POMDPParameters:
        """The mode of q(theta) with the known rows in place (the 'MAP model' of 6.4)."""
        return with_known(self.posterior.mode(), self.known, self.fixed)

    def guide(self, hidden_states: bool = False) -> "VariationalPosterior":
        return VariationalPosterior(self.posterior, self.prior, self.known, self.fixed, hidden_states)


def _vb_parameters(q: DirichletPrior, known, fixed) -> POMDPParameters:
    return with_known(q.expected_log(), known, fixed)


def vb_e_step(q: DirichletPrior, batch: EpisodeBatch, reward_symbols: Tensor | None = None,
              occupancy_rewards: bool = False, known: POMDPParameters | None = None,
              fixed: FixedParts | None = None) -> ExpectedCounts:
    """Forward-backward on exp(E_q[ln theta]) (eq. 6.49-6.51); ``log_likelihood`` is ln Z(o)."""
    return e_step(_vb_parameters(q, known, fixed), batch, reward_symbols, occupancy_rewards)


def _at_prior(q: DirichletPrior, prior: DirichletPrior, fixed: FixedParts | None) -> DirichletPrior:
    """``q`` with the fixed rows set to the prior's concentrations."""
    if fixed is None or not fixed.any():
        return q
    return q.map(lambda k, a, p: torch.where(fixed.mask(k, a).unsqueeze(-1), p, a), prior)


def vb_m_step(prior: DirichletPrior, counts: ExpectedCounts, fixed: FixedParts | None = None) -> DirichletPrior:
    """Eq. 6.41-6.43; fixed rows stay at the prior."""
    return _at_prior(prior.update(counts), prior, fixed)


def lower_bound(q: DirichletPrior, prior: DirichletPrior, counts: ExpectedCounts, fixed: FixedParts | None = None) -> Tensor:
    """F = ln Z(o) - KL(q(theta) || p(theta)) for the q(theta) that gave ``counts``."""
    return counts.log_likelihood - q.kl(prior, fixed)


def _check_prior(prior: DirichletPrior, batch: EpisodeBatch) -> None:
    if batch.num_actions > prior.num_actions:
        raise ValueError(f"the data has {batch.num_actions} actions, the prior {prior.num_actions}")
    if batch.num_observations > prior.num_observations:
        raise ValueError(f"the data has {batch.num_observations} observation symbols, the prior {prior.num_observations}")


def vbem(
    batch: EpisodeBatch,
    prior: DirichletPrior,
    *,
    init: DirichletPrior | POMDPParameters | None = None,
    generator: torch.Generator | None = None,
    iterations: int = 100,
    tolerance: float = 1e-6,
    fixed: FixedParts | None = None,
    known: POMDPParameters | None = None,
    rewards: str | None = None,
    init_baum_welch: bool = False,
    baum_welch_iterations: int = 20,
    monitor_round_off: float = 1e-9,
    progress: Callable[..., object] | None = None,
    restarts: int = 1,
) -> VBEMResult:
    """Variational Bayesian EM (thesis 6.3.3).

    Parameters
    ----------
    batch : EpisodeBatch
    prior : DirichletPrior (its shapes fix S, A, O, tied or not, and K for rewards="observation")
    init : the starting q(theta): a DirichletPrior, or POMDPParameters turned into q = prior +
        (number of data steps / S) * params (as hmmlearn starts its variational HMMs). Default:
        random parameters from ``generator`` in that form; or, with ``init_baum_welch``, the
        Baum-Welch estimate from that start (Beal 2003, section 3.5).
    iterations, tolerance : at most this many iterations; stop when F increases by less than
        ``tolerance``
    fixed, known : rows held at known values
    rewards : None, "observation" or "occupancy" (:mod:`.estep`)
    restarts : with a random start (no ``init``), this many starts drawn in turn from
        ``generator``, the highest final F kept (its ``restarts`` lists each start's final F);
        ``progress`` is then called as ``(iteration, value, restart=r)``

    Raises
    ------
    BoundDecreasedError if F decreases by more than round-off.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be at least 1, got {iterations}")
    if restarts < 1:
        raise ValueError(f"restarts must be at least 1, got {restarts}")
    if restarts > 1:
        if init is not None:
            raise ValueError("restarts > 1 draws its own random starts: give no init")
        start = time.perf_counter()
        best = None
        finals = []
        for r in range(restarts):
            res = vbem(batch, prior, generator=generator, iterations=iterations, tolerance=tolerance, fixed=fixed,
                       known=known, rewards=rewards, init_baum_welch=init_baum_welch,
                       baum_welch_iterations=baum_welch_iterations, monitor_round_off=monitor_round_off,
                       progress=None if progress is None else (lambda it, v, r=r: progress(it, v, restart=r)))
            finals.append(res.final_bound)
            if best is None or res.final_bound > best.final_bound:
                best = res
        best.restarts = finals
        best.seconds = time.perf_counter() - start
        return best
    _check_prior(prior, batch)
    prior = prior.to(device=batch.device)
    values, symbols = prepare_rewards(batch, rewards)
    if rewards == "observation" and (prior.reward is None or prior.reward.shape[-1] != len(values)):
        got = None if prior.reward is None else tuple(prior.reward.shape)
        raise ValueError(f"rewards='observation' needs a prior reward table of shape (A, S, K={len(values)}) "
                         f"(the distinct rewards {values.tolist()}), got {got}")
    occupancy = rewards == "occupancy"
    start = time.perf_counter()
    S, A, O = prior.num_states, prior.num_actions, prior.num_observations
    scale = batch.num_steps / S
    if init is None or isinstance(init, POMDPParameters) or init_baum_welch:
        if isinstance(init, POMDPParameters):
            params = init.to(device=batch.device)
        else:
            if generator is None:
                raise ValueError("random initialisation needs a generator (torch.Generator) for reproducibility")
            params = POMDPParameters.random(S, A, O, generator, tied=prior.tied,
                                            num_rewards=0 if prior.reward is None else prior.reward.shape[-1],
                                            dtype=prior.transition.dtype, device=batch.device)
        if init_baum_welch:
            from .baum_welch import baum_welch  # the algorithm as an initialiser, not the data path

            bw = baum_welch(batch, S, init=params, iterations=baum_welch_iterations, tolerance=tolerance,
                            tied=prior.tied, fixed=fixed, known=known,
                            rewards="observation" if rewards == "observation" else None)
            params = bw.params
        params = with_known(params, known, fixed)
        q = prior.map(lambda k, a, p: a + scale * p, params)
    else:
        q = init.to(device=batch.device)
    q = _at_prior(q, prior, fixed)

    monitor = ConvergenceMonitor(tolerance, monitor_round_off, what="lower bound F")
    for it in range(iterations):
        counts = vb_e_step(q, batch, symbols, occupancy, known, fixed)
        monitor.report(float(lower_bound(q, prior, counts, fixed)))
        if progress is not None:
            progress(it, monitor.history[-1])
        q = vb_m_step(prior, counts, fixed)
        if monitor.converged:
            break
    final = vb_e_step(q, batch, symbols, occupancy, known, fixed)
    result = VBEMResult(q, prior, list(monitor.history), len(monitor.history), monitor.converged, final,
                        reward_values=values, known=known, fixed=fixed,
                        final_bound=float(lower_bound(q, prior, final, fixed)))
    result.restarts = [result.final_bound]
    if rewards == "observation":
        result.reward_function = result.posterior_mean().expected_reward(values)
    elif occupancy:
        result.reward_function = final.occupancy_reward()
    result.seconds = time.perf_counter() - start
    return result


# --------------------------------------------------------------------------- the Pyro guide
class VariationalPosterior:
    """A custom Pyro guide: the VBEM posterior over the sites of
    :func:`~ignota.models.bayes_pomdp.bayes_pomdp_model` (same call signature).

    - The Dirichlet sites ``initial``, ``transition``, ``observation`` (and ``initial_observation``,
      ``reward``) get Dirichlet(alpha_q), over the learned rows only, as the model's sites
      (:func:`~ignota.models.bayes_pomdp.sample_tables`: a fixed table is no site). With
      ``hidden_states=True`` the model must have the state sites (``hidden="enumerate"``). With ``learnable=True`` the concentrations are ``pyro.param`` s (positive
      constraint, started at alpha_q, names ``q_<site>``), so the guide can be trained with
      ``pyro.infer.SVI``.
    - With ``hidden_states=False`` the hidden states are left to the model, where
      ``TraceEnum_ELBO`` enumerates them: its estimate is E_q[ln p(o | theta)] - KL, the
      *collapsed* bound, which is >= the thesis' mean-field F.
    - With ``hidden_states=True`` the guide also samples s_{1:T} from q(s), the Markov chain of the
      VBE step (forward filtering on exp(E[ln theta]), then s_T, s_{T-1}, ... backwards): the
      mean-field family of eq. 6.38, whose ELBO is exactly F, so a Monte Carlo ELBO estimate
      (``Trace_ELBO`` or ``TraceEnum_ELBO``) is unbiased for the analytic F of :func:`vbem`.
      (q(s) is held at the VBE solution for the current alpha_q; it carries no parameters.)
    """

    def __init__(self, posterior: DirichletPrior, prior: DirichletPrior, known: POMDPParameters | None = None,
                 fixed: FixedParts | None = None, hidden_states: bool = False, learnable: bool = False):
        self.posterior = posterior
        self.prior = prior
        self.known = known
        self.fixed = fixed
        self.hidden_states = hidden_states
        self.learnable = learnable

    def concentrations(self) -> DirichletPrior:
        """alpha_q with fixed rows at the prior (the current pyro.param values if learnable)."""
        import pyro
        from torch.distributions import constraints

        q = self.posterior
        if self.learnable:
            q = q.map(lambda k, a: pyro.param(f"q_{k}", a.detach().clone(), constraint=constraints.positive))
        return _at_prior(q, self.prior, self.fixed)

    def __call__(self, batch: EpisodeBatch, prior: DirichletPrior | None = None, known=None, fixed=None,
                 reward_symbols: Tensor | None = None) -> None:
        import pyro
        import pyro.distributions as dist

        q = self.concentrations()
        for k, a in q.tables().items():
            # the model's sites (sample_tables): none for a fixed table, the learned rows of a partly fixed one
            mask = self.fixed.mask(k, a) if self.fixed is not None else None
            if mask is None or not bool(mask.any()):
                pyro.sample(k, dist.Dirichlet(a).to_event(a.dim() - 1))
            elif not bool(mask.all()):
                rows = a.reshape(-1, a.shape[-1])[~mask.reshape(-1)]
                pyro.sample(k, dist.Dirichlet(rows).to_event(1))
        if not self.hidden_states:
            return
        with torch.no_grad():
            params = _vb_parameters(q.map(lambda k, a: a.detach()), self.known, self.fixed)
            if params.reward is not None and reward_symbols is None:
                reward_symbols = batch.reward_symbols()
            lik = params.likelihood(batch, reward_symbols)
            filtered = _filter(params, lik, batch)  # (T, B, S)
        B, T = batch.observations.shape
        lengths = batch.lengths
        trans = params.transition
        with pyro.plate("episodes", B, dim=-1):
            # Backward sampling: s_T ~ alpha_T; s_t | s_{t+1} ~ alpha_t(s) T~[a_t, s, s_{t+1}].
            # Past an episode's end the model copies the state (identity), so for t >= T_b - 1
            # (and t < T - 1) the guide copies s_{t+1}: a point mass, log q = 0 = log p there.
            nxt = None
            for t in range(T - 1, -1, -1):
                if nxt is None:
                    probs = filtered[t]
                else:
                    before_end = t < lengths - 1  # (B,)
                    a = torch.where(before_end, batch.actions[:, t], torch.zeros_like(batch.actions[:, t]))
                    back = filtered[t] * trans[a, :, nxt]  # (B, S)
                    copy = torch.nn.functional.one_hot(nxt, back.shape[-1]).to(back)
                    probs = torch.where(before_end.unsqueeze(-1), back / back.sum(-1, keepdim=True), copy)
                nxt = pyro.sample(f"s_{t}", dist.Categorical(probs))

    def sample(self, generator: torch.Generator) -> POMDPParameters:
        """One model theta ~ q(theta) (known rows in place), drawn with ``generator``."""
        return with_known(self.concentrations().sample(generator), self.known, self.fixed)


def _filter(params: POMDPParameters, lik: Tensor, batch: EpisodeBatch) -> Tensor:
    """Normalised forward messages alpha_t on the (sub-normalised) parameters, shape ``(T, B, S)``.

    Past an episode's end the message is carried unchanged (the model's identity padding)."""
    B, T, S = lik.shape
    out = torch.empty(T, B, S, dtype=lik.dtype, device=lik.device)
    a = params.initial * lik[:, 0]
    out[0] = a / a.sum(-1, keepdim=True)
    for t in range(1, T):
        pred = torch.einsum("bs,bsj->bj", out[t - 1], params.transition[batch.actions[:, t - 1]]) * lik[:, t]
        pred = pred / pred.sum(-1, keepdim=True)
        out[t] = torch.where((t < batch.lengths).unsqueeze(-1), pred, out[t - 1])
    return out


def model_and_guide(result: VBEMResult, batch: EpisodeBatch,
                    hidden_states: bool = False) -> tuple[Callable[..., object], Callable[..., object]]:
    """(model, guide) closures for ``pyro.infer.SVI`` / ``TraceEnum_ELBO`` over ``batch``."""
    guide = result.guide(hidden_states)

    def model(b=batch):
        bayes_pomdp_model(b, result.prior, result.known, result.fixed, hidden="enumerate" if hidden_states else "collapsed")

    def guide_fn(b=batch):
        guide(b)

    return model, guide_fn



# --------------------------------------------------------------------------- VBEM on the user's model
class DirichletGuide:
    """A custom Pyro guide: Dirichlet(alpha_q) for every latent Dirichlet site of a model, in
    the site's own shape (the state that :func:`vbem_model` updates by coordinate ascent).

    ``concentrations`` maps site name to alpha_q (the site's shape). With ``learnable=True``
    they are ``pyro.param`` s named ``q_<site>`` (positive), started at these values, so the same
    guide trains under ``pyro.infer.SVI``. Call it with the model's arguments (ignored)."""

    def __init__(self, concentrations: dict[str, Tensor], learnable: bool = False):
        self.concentrations = dict(concentrations)
        self.learnable = learnable

    @classmethod
    def from_model(cls, model: Callable[..., object], *args: Any, learnable: bool = False,
                   **kwargs: Any) -> "DirichletGuide":
        """A guide at the model's prior concentrations (its Dirichlet sites read from a trace)."""
        from .conjugate import read_structure

        structure = read_structure(model, *args, **kwargs)
        return cls({s.name: s.prior.reshape(s.shape).clone() for s in structure.sites}, learnable)

    def current(self) -> dict[str, Tensor]:
        """alpha_q by site (the pyro.param values when learnable)."""
        import pyro
        from torch.distributions import constraints

        if not self.learnable:
            return self.concentrations
        return {k: pyro.param(f"q_{k}", v.detach().clone(), constraint=constraints.positive)
                for k, v in self.concentrations.items()}

    def __call__(self, *args, **kwargs) -> None:
        import pyro
        import pyro.distributions as dist

        for k, a in self.current().items():
            pyro.sample(k, dist.Dirichlet(a).to_event(a.dim() - 1))


@dataclass
class ModelVBEMResult:
    """What :func:`vbem_model` returns.

    Attributes
    ----------
    guide : DirichletGuide holding q(theta) after the last VBM step
    structure : the model's conjugate structure (:class:`~ignota.inference.conjugate.ConjugateStructure`)
    trace : list of float, F at each iteration (for the q(theta) entering it)
    iterations, converged, final_bound, counts (ExpectedCounts of the last VBE step)
    restarts : the final F of each start; seconds
    """

    guide: DirichletGuide
    structure: object
    trace: list[float]
    iterations: int
    converged: bool
    final_bound: float
    counts: ExpectedCounts
    restarts: list[float] = field(default_factory=list)
    seconds: float = 0.0

    def _rows(self) -> dict[str, Tensor]:
        return {k: v.reshape(-1, v.shape[-1]) for k, v in self.guide.concentrations.items()}

    def posterior_mean(self) -> POMDPParameters:
        """E_q[theta] in the model's tables (tied rows share, fixed rows in place)."""
        return self.structure.parameters({k: a / a.sum(-1, keepdim=True) for k, a in self._rows().items()})

    def posterior_sd(self) -> POMDPParameters:
        """The marginal posterior sd of every table entry under q (0 for fixed rows)."""
        def sd(a):
            a0 = a.sum(-1, keepdim=True)
            m = a / a0
            return (m * (1 - m) / (a0 + 1)).sqrt()

        out = self.structure.parameters({k: sd(a) for k, a in self._rows().items()})
        return out.map(lambda k, v, t: torch.where(self.structure.tables[k].site.reshape(t.shape[:-1]).unsqueeze(-1) >= 0,
                                                   v, torch.zeros_like(v)),
                       POMDPParameters(**{k: t.constant.reshape(t.shape) for k, t in self.structure.tables.items()}))


def _kl_rows(a: Tensor, b: Tensor) -> Tensor:
    """sum over rows of KL(Dir(a) || Dir(b)), rows ``(R, K)``."""
    from ignota.models.bayes_pomdp import _dirichlet_log_norm

    return (_dirichlet_log_norm(b) - _dirichlet_log_norm(a)
            + ((a - b) * (torch.digamma(a) - torch.digamma(a.sum(-1, keepdim=True)))).sum(-1)).sum()


def vbem_model(
    model: Callable[..., object],
    *args: Any,
    guide: DirichletGuide | None = None,
    generator: torch.Generator | None = None,
    restarts: int = 1,
    iterations: int = 100,
    tolerance: float = 1e-6,
    monitor_round_off: float = 1e-9,
    progress: Callable[[int, float], object] | None = None,
    **kwargs: Any,
) -> ModelVBEMResult:
    """Variational Bayesian EM (thesis 6.3.3) on the user's Pyro model, as coordinate ascent on
    the concentrations of a :class:`DirichletGuide`.

    The model's structure is read from its trace (:func:`~ignota.inference.conjugate.read_structure`):
    its Dirichlet sites, their prior concentrations and shapes, and which table rows each feeds
    (tied rows share a site row; fixed rows are constants). Each iteration:

    - VBE: the tables from exp E_q[ln theta] = exp(psi(alpha_q) - psi(sum alpha_q)) per site row
      (constants in place), and the forward-backward of :mod:`.forward_backward` on them
      (eq. 6.44-6.51); its log-normaliser is ln Z(o).
    - bound: F = ln Z(o) - sum over site rows KL(q || prior), for the q entering the step.
    - VBM: alpha_q = prior + the expected counts of every table row the site row feeds (eq. 6.41-6.43).

    ``model(*args, **kwargs)`` is called as Pyro would. The start is ``guide``'s
    concentrations, or (default) prior + (data steps / S) * rows drawn uniformly on the simplex
    with ``generator``, ``restarts`` times, the highest final F kept.

    Raises
    ------
    NonConjugateError (from the structure reader) for a model outside the conjugate family, naming the site.
    BoundDecreasedError if F decreases by more than round-off.
    """
    from ignota.models.bayes_pomdp import _dirichlet

    from .conjugate import read_structure
    from .forward_backward import expected_counts

    if iterations < 1:
        raise ValueError(f"iterations must be at least 1, got {iterations}")
    if restarts < 1:
        raise ValueError(f"restarts must be at least 1, got {restarts}")
    start = time.perf_counter()
    structure = read_structure(model, *args, **kwargs)
    batch, symbols = structure.batch, structure.reward_symbols
    prior = {s.name: s.prior for s in structure.sites}
    S = structure.tables["transition"].shape[-1]
    scale = batch.num_steps / S
    best, finals = None, []
    for r in range(restarts if guide is None else 1):
        if guide is not None:
            q = {k: v.detach().reshape(-1, v.shape[-1]).to(prior[k]) for k, v in guide.current().items()}
        else:
            if generator is None:
                raise ValueError("random initialisation needs a generator (torch.Generator) for reproducibility")
            q = {k: a + scale * _dirichlet(torch.ones_like(a), generator) for k, a in prior.items()}
        monitor = ConvergenceMonitor(tolerance, monitor_round_off, what="lower bound F")
        for it in range(iterations):
            elog = {k: (torch.digamma(a) - torch.digamma(a.sum(-1, keepdim=True))).exp() for k, a in q.items()}
            counts = expected_counts(structure.parameters(elog), batch, symbols)
            kl = sum((_kl_rows(q[k], prior[k]) for k in q), torch.zeros(()))
            monitor.report(float(counts.log_likelihood - kl))
            if progress is not None:
                progress(it, monitor.history[-1])
            sc = structure.site_counts(counts)
            q = {k: prior[k] + sc[k] for k in q}
            if monitor.converged:
                break
        elog = {k: (torch.digamma(a) - torch.digamma(a.sum(-1, keepdim=True))).exp() for k, a in q.items()}
        final = expected_counts(structure.parameters(elog), batch, symbols)
        F = float(final.log_likelihood - sum((_kl_rows(q[k], prior[k]) for k in q), torch.zeros(())))
        finals.append(F)
        if best is None or F > best.final_bound:
            shaped = {s.name: q[s.name].reshape(s.shape) for s in structure.sites}
            best = ModelVBEMResult(DirichletGuide(shaped), structure, list(monitor.history), len(monitor.history),
                                   monitor.converged, F, final)
    if guide is not None:
        guide.concentrations = dict(best.guide.concentrations)
        best.guide = guide
    best.restarts = finals
    best.seconds = time.perf_counter() - start
    return best
