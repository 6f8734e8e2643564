"""Thesis chapter 6 experiments: learning Bayesian POMDPs by variational Bayes and Bayes-adaptive beliefs.

Three experiments, each a config dataclass, a plain function for notebooks, and a registered
:class:`~ignota.experiments.registry.Experiment`:

- ``fig-6.1`` (6.4.1): Tiger, only the listening observation probabilities unknown, prior
  counts (5, 3, 3, 5); VBEM (MAP model, 3-step lookahead, refit after every episode) against
  the Bayes-adaptive POMDP (Most Probable, 16 hyperstates, 3-step lookahead over hyperstates).
- ``table-6.1`` (6.4.2, fig. 6.3 and 6.4): the 4x3 grid with unknown transitions, prior
  eq. 6.52 with n = 10 and p in {0.2, 0.4, 0.6, 0.8}; return and L1 distance of E[T] to T.
- ``table-6.2`` (6.4.3, Tables 6.2 and 6.3): the deterministic M-Maze, priors by eq. 6.53,
  data from the exploiting and exploring policies, VBEM then HSVI.

Every unit is one independent run (one seed of one configuration) and returns a JSON-ready
dict; ``summarise`` puts the thesis' figures beside ours.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ignota.experiments.registry import Experiment, Section, Unit, check_scale, register
from ignota.inference.bapomdp import BAPOMDPAgent, BayesAdaptivePOMDP
from ignota.models import TabularPOMDP, sample_episode
from ignota.models.worlds import make_world
from ignota.policies.bapomdp_lookahead import BAPOMDPLookahead

__all__ = [
    "TigerConfig",
    "tiger_run",
    "tiger_experiment",
    "tiger_observation_prior",
]


def _seed(*parts: int) -> int:
    """A deterministic 63-bit seed from integers (stable across processes, unlike hash())."""
    h = 1469598103934665603
    for p in parts:
        h = ((h ^ (int(p) & 0xFFFFFFFFFFFF)) * 1099511628211) % (1 << 63)
    return h


def _mean_sd(values) -> tuple[float, float]:
    v = [float(x) for x in values]
    if not v:
        return float("nan"), float("nan")
    m = sum(v) / len(v)
    sd = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
    return m, sd


def _plot(path: Path, curves: dict[str, tuple[list[float], list[float]]], xlabel: str, ylabel: str, title: str) -> Path:
    """Mean curves with a shaded band of +- one standard error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, (mean, se) in curves.items():
        x = list(range(1, len(mean) + 1))
        ax.plot(x, mean, label=label)
        ax.fill_between(x, [m - s for m, s in zip(mean, se)], [m + s for m, s in zip(mean, se)], alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
    return path


def _curve(runs: list[list[float]]) -> tuple[list[float], list[float]]:
    """Per-episode mean and standard error over runs."""
    n = min(len(r) for r in runs)
    mean, se = [], []
    for e in range(n):
        m, sd = _mean_sd([r[e] for r in runs])
        mean.append(m)
        se.append(sd / math.sqrt(len(runs)) if len(runs) > 1 else 0.0)
    return mean, se


# =========================================================================== Tiger (6.4.1)
@dataclass(frozen=True)
class TigerConfig:
    """Thesis 6.4.1: Tiger, VBEM against BAPOMDP."""

    runs: int = 1000
    """Independent runs per method (1000 in the thesis)."""
    episodes: int = 100
    """Episodes per run; the learners keep their knowledge across episodes."""
    accuracy: float = 0.85
    """True probability that listening reports the tiger's side."""
    prior: tuple[float, float, float, float] = (5.0, 3.0, 3.0, 5.0)
    """psi_0 = (psi_Ll, psi_Lr, psi_Rl, psi_Rr): Dirichlet counts of O[listen, tiger-left, (hear-left,
    hear-right)] and O[listen, tiger-right, .]. The other actions' observations are known (uniform)."""
    discount: float = 0.75
    depth: int = 3
    """Lookahead depth (actions) of both planners."""
    max_hyperstates: int = 16
    """K of the BAPOMDP's Most Probable approximation."""
    vbem_iterations: int = 100
    """At most this many VBEM iterations per refit (the refit after every episode uses all data so far)."""
    vbem_tolerance: float = 1e-8
    """Stop VBEM when the bound F improves by less than this (relative)."""
    max_steps: int = 100
    """Step limit per episode (an agent that never opens a door is cut off here)."""
    use_rewards: bool = True
    """Both learners use the known reward function as evidence (the reward for opening a door
    reveals where the tiger was); False learns from observations alone."""
    seed: int = 0

    @classmethod
    def quick(cls) -> "TigerConfig":
        return cls(runs=2, episodes=25)

    @classmethod
    def paper(cls) -> "TigerConfig":
        return cls()

    @classmethod
    def for_scale(cls, scale: str) -> "TigerConfig":
        return cls.quick() if check_scale(scale) == "quick" else cls.paper()

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "TigerConfig":
        data = dict(data)
        data["prior"] = tuple(data["prior"])
        return cls(**data)


def tiger_world(config: TigerConfig) -> TabularPOMDP:
    """The episodic Tiger of the thesis (opening a door ends the episode)."""
    return make_world("tiger", discount=config.discount, accuracy=config.accuracy, episodic=True)


def tiger_observation_prior(config: TigerConfig, world: TabularPOMDP) -> torch.Tensor:
    """Dirichlet counts of shape ``(A, S, O)``: psi_0 on the listening rows, zero (known) elsewhere."""
    prior = torch.zeros(world.num_actions, world.num_states, world.num_observations, dtype=world.dtype)
    listen = world.action_names.index("listen")
    left, right = world.state_names.index("tiger-left"), world.state_names.index("tiger-right")
    ll, lr, rl, rr = config.prior
    prior[listen, left] = torch.tensor([ll, lr], dtype=world.dtype)
    prior[listen, right] = torch.tensor([rl, rr], dtype=world.dtype)
    return prior


def _listen_accuracy(observation: torch.Tensor, world: TabularPOMDP) -> float:
    """Mean of the two correct-report probabilities of a (posterior-mean or MAP) model."""
    listen = world.action_names.index("listen")
    left, right = world.state_names.index("tiger-left"), world.state_names.index("tiger-right")
    hl, hr = world.observation_names.index("hear-left"), world.observation_names.index("hear-right")
    return 0.5 * float(observation[listen, left, hl] + observation[listen, right, hr])


def _tiger_bapomdp(config: TigerConfig, world: TabularPOMDP, generator: torch.Generator) -> dict:
    model = BayesAdaptivePOMDP(world, observation_prior=tiger_observation_prior(config, world),
                               max_hyperstates=config.max_hyperstates, condition_on_reward=config.use_rewards)
    agent = BAPOMDPAgent(model, BAPOMDPLookahead(model, depth=config.depth))
    returns, steps, accuracy = [], [], []
    for _ in range(config.episodes):
        episode = sample_episode(world, agent, generator, max_steps=config.max_steps)
        agent.end_episode(episode.terminated)
        returns.append(episode.discounted_return(config.discount))
        steps.append(len(episode.actions))
        accuracy.append(_listen_accuracy(model.expected_parameters(agent.belief)[1], world))
    return {"returns": returns, "steps": steps, "accuracy": accuracy}


def tiger_run(method: str, seed: int, config: dict) -> dict:
    """One run of ``config.episodes`` episodes with ``method`` in ``("vbem", "bapomdp")``.

    Returns ``{"returns": [...], "steps": [...], "accuracy": [...]}``, one entry per episode:
    the discounted return, the number of actions, and the learner's listening accuracy after
    the episode (posterior mean for the BAPOMDP, MAP for VBEM)."""
    cfg = TigerConfig.from_json(config)
    torch.set_num_threads(1)
    world = tiger_world(cfg)
    generator = torch.Generator().manual_seed(_seed(cfg.seed, seed))
    with torch.no_grad():
        if method == "bapomdp":
            out = _tiger_bapomdp(cfg, world, generator)
        elif method == "vbem":
            out = _tiger_vbem(cfg, world, generator)
        else:
            raise ValueError(f"unknown Tiger method {method!r}; expected 'vbem' or 'bapomdp'")
    out.update(method=method, seed=seed)
    return out


# --------------------------------------------------------------------------- VBEM adapter
@dataclass(frozen=True)
class _Learner:
    """What VBEM needs besides the data: the prior, the known rows and which rows are fixed."""

    prior: "object"  # DirichletPrior
    known: "object"  # POMDPParameters
    fixed: "object"  # FixedParts
    world: TabularPOMDP


def _known_reward_table(world: TabularPOMDP, values: torch.Tensor) -> torch.Tensor:
    """P(r = v_k | a, s) = [R(a, s) = v_k], shape ``(A, S, K)``: the known reward function as
    a fixed reward-observation table (thesis "Incorporating Rewards", first treatment). A row
    whose reward is not among the data's values is all zero: such (a, s) cannot have produced
    any observed reward."""
    R = world.expected_reward  # (A, S)
    return (R[..., None] - values.to(R)).abs().le(1e-9 * (1 + R.abs()[..., None])).to(R.dtype)


def _vbem_fit(learner: _Learner, episodes, config_iterations: int, tolerance: float, use_rewards: bool):
    """Refit VBEM on all episodes so far, started from the prior (q = prior); returns the result."""
    from ignota.inference.vbem import vbem
    from ignota.models.bayes_pomdp import DirichletPrior, EpisodeBatch

    w = learner.world
    batch = EpisodeBatch.from_episodes(episodes, w.num_observations, w.num_actions, device=w.device)
    prior, known, fixed = learner.prior, learner.known, learner.fixed
    rewards = None
    if use_rewards and batch.max_length > 1:
        values = batch.reward_values()
        table = _known_reward_table(w, values)
        known = dataclasses.replace(known, reward=table)
        prior = DirichletPrior(prior.initial, prior.transition, prior.observation, prior.initial_observation,
                               torch.ones_like(table))
        fixed = dataclasses.replace(fixed, reward=True)
        rewards = "observation"
    return vbem(batch, prior, init=prior, iterations=config_iterations, tolerance=tolerance,
                fixed=fixed, known=known, rewards=rewards)


def _learner(world: TabularPOMDP, *, transition_prior=None, observation_prior=None) -> _Learner:
    """Dirichlet prior over T and/or O of ``world``; rows with a zero prior are known (fixed)."""
    from ignota.models.bayes_pomdp import DirichletPrior, FixedParts, POMDPParameters

    known = POMDPParameters.from_pomdp(world)
    ones = lambda x: torch.ones_like(x)  # noqa: E731 (placeholder concentrations of fixed rows)
    tp = ones(world.transition) if transition_prior is None else transition_prior
    op = ones(world.observation) if observation_prior is None else observation_prior
    t_fixed = torch.ones(world.num_actions, world.num_states, dtype=torch.bool) if transition_prior is None \
        else transition_prior.sum(-1) <= 0
    o_fixed = torch.ones(world.num_actions, world.num_states, dtype=torch.bool) if observation_prior is None \
        else observation_prior.sum(-1) <= 0
    tp = torch.where(t_fixed[..., None], torch.ones_like(tp), tp)
    op = torch.where(o_fixed[..., None], torch.ones_like(op), op)
    prior = DirichletPrior(torch.ones_like(world.initial_belief), tp, op, torch.ones_like(world.initial_observation))
    fixed = FixedParts(initial=True, transition=t_fixed, observation=o_fixed, initial_observation=True)
    return _Learner(prior, known, fixed, world)


def _map_pomdp(result, world: TabularPOMDP) -> TabularPOMDP:
    """The MAP model of a VBEM posterior as a TabularPOMDP with the world's known reward."""
    return result.map_model().to_pomdp(template=world, reward=world.reward, name=world.name + "-map")


def _prior_map_pomdp(learner: _Learner) -> TabularPOMDP:
    from ignota.inference.baum_welch import with_known

    return with_known(learner.prior.mode(), learner.known, learner.fixed).to_pomdp(
        template=learner.world, reward=learner.world.reward, name=learner.world.name + "-prior-map")


class _PointModelAgent:
    """Acts in a point model (a TabularPOMDP) by depth-d lookahead from the belief over its states.

    The lookahead is :class:`~ignota.policies.bapomdp_lookahead.BAPOMDPLookahead` over a
    Bayes-adaptive POMDP with no unknown rows, which is plain POMDP lookahead (tested against the
    exact d-step values of Tiger in ``tests/inference/test_bapomdp.py``), so that VBEM and the
    BAPOMDP are planned by the same search code."""

    def __init__(self, pomdp: TabularPOMDP, depth: int):
        self.model = BayesAdaptivePOMDP(pomdp, max_hyperstates=None)
        self.planner = BAPOMDPLookahead(self.model, depth=depth)
        self.belief = None

    def reset(self, observation: int, generator: torch.Generator) -> None:
        self.belief = self.model.initial_belief(observation)

    def act(self, generator: torch.Generator) -> int:
        return self.planner(self.belief)

    def observe(self, action: int, observation: int, reward: float) -> None:
        # The learned model may give the true observation probability 0 (a MAP row with a zero
        # entry); then the belief is reset to the prediction without the observation.
        new, prob = self.model.step(self.belief, action, observation, reward)
        if float(prob[0]) <= 0:
            new, prob = self.model.step(self.belief, action, observation, None)
        if float(prob[0]) <= 0:
            t_hat, _, _, _ = self.model._predict(self.belief, torch.tensor([action]), None)
            pred = (self.belief.weights[0, :, None] * t_hat[0]).sum(0)
            new = self.model._from_state_weights(pred[None], self.model._empty_counts(1, 1), torch.ones(1, 1, dtype=pred.dtype))
        self.belief = new


def _tiger_vbem(config: TigerConfig, world: TabularPOMDP, generator: torch.Generator) -> dict:
    learner = _learner(world, observation_prior=tiger_observation_prior(config, world))
    model = _prior_map_pomdp(learner)
    episodes, returns, steps, accuracy, iterations = [], [], [], [], []
    for _ in range(config.episodes):
        agent = _PointModelAgent(model, config.depth)
        episode = sample_episode(world, agent, generator, max_steps=config.max_steps)
        episodes.append(episode)
        returns.append(episode.discounted_return(config.discount))
        steps.append(len(episode.actions))
        result = _vbem_fit(learner, episodes, config.vbem_iterations, config.vbem_tolerance, config.use_rewards)
        model = _map_pomdp(result, world)
        accuracy.append(_listen_accuracy(model.observation, world))
        iterations.append(result.iterations)
    return {"returns": returns, "steps": steps, "accuracy": accuracy, "vbem_iterations": iterations}


def _tiger_units(scale: str, config: TigerConfig | None = None) -> list[Unit]:
    cfg = config or TigerConfig.for_scale(scale)
    return [Unit(f"{method}-run{run:04d}", tiger_run, {"method": method, "seed": run, "config": cfg.to_json()})
            for run in range(cfg.runs) for method in ("vbem", "bapomdp")]


_TIGER_LABELS = {"vbem": "VBEM (MAP model, 3-step lookahead)", "bapomdp": "BAPOMDP (Most Probable, 16)"}


def _tiger_summarise(scale: str, results: dict[str, dict], out_dir: Path, config: TigerConfig | None = None) -> Section:
    cfg = config or TigerConfig.for_scale(scale)
    by_method = {m: [r for r in results.values() if r.get("method") == m] for m in ("vbem", "bapomdp")}
    by_method = {m: sorted(rs, key=lambda r: r["seed"]) for m, rs in by_method.items() if rs}
    curves = {m: _curve([r["returns"] for r in rs]) for m, rs in by_method.items()}
    acc = {m: _curve([r["accuracy"] for r in rs]) for m, rs in by_method.items()}
    figures = []
    if curves:
        figures.append(_plot(out_dir / "fig-6.1-tiger-return.png",
                             {_TIGER_LABELS[m]: c for m, c in curves.items()}, "episode",
                             "average discounted return", f"Tiger: average over {min(len(v) for v in by_method.values())} runs (thesis fig. 6.1)"))
        figures.append(_plot(out_dir / "fig-6.1-tiger-accuracy.png",
                             {_TIGER_LABELS[m]: c for m, c in acc.items()}, "episode",
                             "learned listening accuracy (true 0.85)", "Tiger: the learners' sensor model"))
    n_ep = min((len(c[0]) for c in curves.values()), default=0)
    marks = sorted({1, *range(10, n_ep + 1, 10), n_ep} - {0}) if n_ep else []
    lines = [
        f"Tiger (thesis 6.4.1, fig. 6.1): only O[listen] unknown, prior psi_0 = {cfg.prior}, true accuracy "
        f"{cfg.accuracy}, discount {cfg.discount}, {cfg.depth}-step lookahead, {cfg.episodes} episodes per run, "
        f"runs: " + ", ".join(f"{m} {len(rs)}" for m, rs in by_method.items()) + f" (thesis: 1000). "
        f"Rewards used as evidence by both learners: {cfg.use_rewards}.",
        "",
        "The thesis prints fig. 6.1 as a plot only, without the curve's numbers, and says 'the variational "
        "algorithm outperforms the Bayes-adaptive algorithm'; so the comparison is qualitative.",
        "",
        "| episode | " + " | ".join(f"{_TIGER_LABELS[m]} return (± s.e.)" for m in curves) + " | "
        + " | ".join(f"{m} accuracy" for m in acc) + " |",
        "|---|" + "---|" * (2 * len(curves)),
    ]
    for e in marks:
        row = [f"{curves[m][0][e - 1]:.3f} ± {curves[m][1][e - 1]:.3f}" for m in curves]
        row += [f"{acc[m][0][e - 1]:.3f}" for m in acc]
        lines.append(f"| {e} | " + " | ".join(row) + " |")
    data = {"curves": {m: {"mean": c[0], "se": c[1]} for m, c in curves.items()},
            "accuracy": {m: {"mean": c[0], "se": c[1]} for m, c in acc.items()},
            "runs": {m: len(rs) for m, rs in by_method.items()}, "config": cfg.to_json()}
    rows = []
    if len(curves) == 2:
        per_run = {m: [sum(r["returns"]) / len(r["returns"]) for r in rs] for m, rs in by_method.items()}
        mv, sv = _mean_sd(per_run["vbem"])
        mb, sb = _mean_sd(per_run["bapomdp"])
        diff = mv - mb
        se = math.sqrt((sv ** 2) / max(len(per_run["vbem"]), 1) + (sb ** 2) / max(len(per_run["bapomdp"]), 1))
        verdict = ("agrees with the thesis (VBEM above BAPOMDP)" if diff > 2 * se else
                   "differs from the thesis (BAPOMDP above VBEM)" if diff < -2 * se else
                   "is inconclusive at two standard errors (the thesis has VBEM above)")
        lines += ["", f"Mean return per episode over all episodes: VBEM {mv:.3f}, BAPOMDP {mb:.3f}; difference "
                  f"{diff:+.3f} ± {se:.3f} (s.e.), which {verdict}."]
        data["mean_return"] = {"vbem": mv, "bapomdp": mb, "difference": diff, "se": se}
        rows.append({"experiment": "fig-6.1", "quantity": "mean return VBEM - BAPOMDP (Tiger)",
                     "ours": round(diff, 3), "thesis": "> 0 (plot only)",
                     "agrees": True if diff > 2 * se else False if diff < -2 * se else None})
    return Section("\n".join(lines) + "\n", data, figures, rows)


def tiger_experiment(config: TigerConfig | None = None, out_dir: Path | str | None = None) -> Section:
    """Run the Tiger comparison in this process (for notebooks) and summarise it."""
    cfg = config or TigerConfig.quick()
    results = {u.key: u.fn(**u.kwargs) for u in _tiger_units("quick", cfg)}
    return _tiger_summarise("quick", results, Path(out_dir or "."), cfg)


register(Experiment(
    name="fig-6.1",
    chapter="ch6",
    title="Tiger: VBEM against the Bayes-adaptive POMDP (thesis 6.4.1, fig. 6.1)",
    units=_tiger_units,
    summarise=lambda scale, results, out_dir: _tiger_summarise(scale, results, out_dir),
    estimated_seconds=lambda scale: 20.0 if scale == "quick" else 14.0 * 1000,
))
