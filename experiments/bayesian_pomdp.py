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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from ignota.experiments import verdicts
from ignota.experiments.registry import Experiment, Section, Unit, check_scale, register
from ignota.inference.bapomdp import BAPOMDPAgent, BayesAdaptivePOMDP
from ignota.models import TabularPOMDP, sample_episode

if TYPE_CHECKING:
    from ignota.models.bayes_pomdp import DirichletPrior
from ignota.models.worlds import make_world
from ignota.policies.bapomdp_lookahead import BAPOMDPLookahead
from ignota.policies.lookahead import LookaheadPolicy

__all__ = [
    "TigerConfig",
    "tiger_run",
    "tiger_experiment",
    "tiger_observation_prior",
]


def _world(name: str, **options) -> TabularPOMDP:
    """A built-in world in float64 (the learners' bound monitors need float64 round-off)."""
    return make_world(name, **options).to(dtype=torch.float64)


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
    from ignota.experiments.plotting import new_figure, save_figure

    fig, ax = new_figure(figsize=(6.4, 4.0))
    for label, (mean, se) in curves.items():
        x = list(range(1, len(mean) + 1))
        ax.plot(x, mean, label=label)
        ax.fill_between(x, [m - s for m, s in zip(mean, se)], [m + s for m, s in zip(mean, se)], alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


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
    use_rewards: bool = False
    """False (default, as Ross et al.'s BAPOMDP update, which conditions on observations only):
    both learners learn from the observations alone. True: both also use the known reward function
    as evidence (the reward for opening a door reveals where the tiger was)."""
    seed: int = 0

    @classmethod
    def quick(cls) -> "TigerConfig":
        """Tiny runs for tests and notebooks."""
        return cls(runs=2, episodes=25)

    @classmethod
    def fewer_runs(cls) -> "TigerConfig":
        """The thesis' per-run protocol (100 episodes) with 50 of its 1000 runs: the quick scale of
        ``ignota reproduce``."""
        return cls(runs=50)

    @classmethod
    def paper(cls) -> "TigerConfig":
        return cls()

    @classmethod
    def for_scale(cls, scale: str) -> "TigerConfig":
        return cls.fewer_runs() if check_scale(scale) == "quick" else cls.paper()

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "TigerConfig":
        data = dict(data)
        data["prior"] = tuple(data["prior"])
        return cls(**data)


def tiger_world(config: TigerConfig) -> TabularPOMDP:
    """The episodic Tiger of the thesis (opening a door ends the episode)."""
    return _world("tiger", discount=config.discount, accuracy=config.accuracy, episodic=True)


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
    return (R[..., None] - values.to(R)).abs().le(1e-6 * (1 + R.abs()[..., None])).to(R.dtype)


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


class _RobustBeliefAgent:
    """Tracks the belief over a (learned) point model's states and acts by ``choose(belief)``.

    A learned model may give an observation that really occurred probability 0 (a MAP row with
    a zero entry); then the belief falls back as :meth:`observe` says, instead of failing."""

    def __init__(self, pomdp: TabularPOMDP, choose):
        self.pomdp, self.choose = pomdp, choose
        self.belief = pomdp.initial_belief

    def reset(self, observation: int, generator: torch.Generator) -> None:
        b = self.pomdp.initial_belief * self.pomdp.initial_observation[:, observation]
        self.belief = b / b.sum() if float(b.sum()) > 0 else self.pomdp.initial_belief

    def act(self, generator: torch.Generator) -> int:
        return int(self.choose(self.belief))

    def observe(self, action: int, observation: int, reward: float) -> None:
        # The episode goes on, so the state is not terminal. In order of preference: the
        # posterior b T[a] O[a, :, o]; the prediction b T[a]; the states that can emit o; any
        # live state (the last two only when the model rules out what happened).
        live = (~self.pomdp.terminal).to(self.belief.dtype)
        predicted = (self.belief @ self.pomdp.transition[action]) * live
        emits = self.pomdp.observation[action, :, observation] * live
        for b in (predicted * emits, predicted, emits, live):
            if float(b.sum()) > 0:
                self.belief = b / b.sum()
                return


def _point_lookahead(pomdp: TabularPOMDP, depth: int):
    """``belief (S,) -> action`` by depth-``depth`` lookahead in the point model ``pomdp``.

    This is :class:`~ignota.policies.bapomdp_lookahead.BAPOMDPLookahead` over a Bayes-adaptive
    POMDP with no unknown rows, i.e. plain POMDP lookahead (tested against the exact d-step
    values of Tiger in ``tests/inference/test_bapomdp.py``), so that in the Tiger experiment
    VBEM and the BAPOMDP are planned by the same search code."""
    from ignota.inference.bapomdp import HyperBelief

    model = BayesAdaptivePOMDP(pomdp, max_hyperstates=None)
    planner = BAPOMDPLookahead(model, depth=depth)
    states = torch.arange(pomdp.num_states, device=pomdp.device)[None]
    counts = torch.zeros(1, pomdp.num_states, 0, dtype=torch.long, device=pomdp.device)

    def choose(belief: torch.Tensor) -> int:
        return planner(HyperBelief(belief[None], states, counts))

    return choose


def _tiger_vbem(config: TigerConfig, world: TabularPOMDP, generator: torch.Generator) -> dict:
    learner = _learner(world, observation_prior=tiger_observation_prior(config, world))
    model = _prior_map_pomdp(learner)
    episodes, returns, steps, accuracy, iterations = [], [], [], [], []
    for _ in range(config.episodes):
        agent = _RobustBeliefAgent(model, _point_lookahead(model, config.depth))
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


def _block_means(runs: list[dict], lo: int, hi: int) -> list[float]:
    """Each run's mean return over episodes ``lo..hi-1``."""
    return [sum(r["returns"][lo:hi]) / (hi - lo) for r in runs]


def _welch_p(a: list[float], b: list[float]) -> float:
    """Two-sided Welch's t-test p-value (1.0 when both samples are constant and equal)."""
    from scipy.stats import ttest_ind

    p = float(ttest_ind(a, b, equal_var=False).pvalue)
    return 1.0 if math.isnan(p) else p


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
    width = max(1, min(10, n_ep // 5)) if n_ep else 1
    blocks = [(lo, min(lo + width, n_ep)) for lo in range(0, n_ep, width)]
    both = len(curves) == 2 and all(len(rs) > 1 for rs in by_method.values())
    lines = [
        f"Tiger (thesis 6.4.1, fig. 6.1): only O[listen] unknown, prior psi_0 = {cfg.prior}, true accuracy "
        f"{cfg.accuracy}, discount {cfg.discount}, {cfg.depth}-step lookahead, {cfg.episodes} episodes per run, "
        f"runs: " + ", ".join(f"{m} {len(rs)}" for m, rs in by_method.items()) + f" (thesis: 1000). "
        f"Rewards used as evidence by both learners: {cfg.use_rewards}.",
        "",
        "The thesis prints fig. 6.1 as a plot only, without the curve's numbers, and says 'the variational "
        "algorithm outperforms the Bayes-adaptive algorithm'; so the comparison is qualitative. Below: the "
        f"average discounted return per episode over blocks of {width} episodes (mean over runs ± standard "
        "error) and the learned listening accuracy at the block's end (true 0.85).",
        "",
        "| episodes | " + " | ".join(f"{_TIGER_LABELS[m]} return" for m in curves) + " | "
        + " | ".join(f"{m} accuracy" for m in acc) + (" | Welch p |" if both else " |"),
        "|---|" + "---|" * (2 * len(curves) + both),
    ]
    for lo, hi in blocks:
        row = []
        means = {m: _block_means(rs, lo, hi) for m, rs in by_method.items()}
        for m, rs in by_method.items():
            bm, bsd = _mean_sd(means[m])
            row.append(f"{bm:.3f} ± {bsd / math.sqrt(len(rs)) if len(rs) > 1 else 0.0:.3f}")
        row += [f"{acc[m][0][hi - 1]:.3f}" for m in acc]
        if both:
            row.append(f"{_welch_p(means['vbem'], means['bapomdp']):.2g}")
        lines.append(f"| {lo + 1}-{hi} | " + " | ".join(row) + " |")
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
        n_runs = min(len(per_run["vbem"]), len(per_run["bapomdp"]))
        p_all = _welch_p(per_run["vbem"], per_run["bapomdp"]) if n_runs > 1 else None
        rows.append({"experiment": "fig-6.1", "quantity": "mean return VBEM - BAPOMDP (Tiger)",
                     "ours": round(diff, 3), "thesis": "> 0 (plot only)",
                     "agrees": True if diff > 2 * se else False if diff < -2 * se else None,
                     **verdicts.claim(diff, p_all, n_runs, 1000)})
        seeds = [[r["seed"] for r in by_method[m]] for m in ("vbem", "bapomdp")]
        if both and seeds[0] == seeds[1]:
            from scipy.stats import ttest_rel

            paired = ttest_rel(per_run["vbem"], per_run["bapomdp"])
            lines += ["", f"Paired by run (run r of both methods starts from the same seed): t = "
                      f"{paired.statistic:.2f}, two-sided p = {paired.pvalue:.2g}."]
            data["mean_return"]["paired_t"] = float(paired.statistic)
            data["mean_return"]["paired_p"] = float(paired.pvalue)
        if both and blocks:
            lo, hi = blocks[0]
            first = [_block_means(by_method[m], lo, hi) for m in ("vbem", "bapomdp")]
            d_first = sum(first[0]) / len(first[0]) - sum(first[1]) / len(first[1])
            p_first = _welch_p(*first)
            late = [_block_means(by_method[m], hi, n_ep) for m in ("vbem", "bapomdp")] if hi < n_ep else None
            text = (f"Episodes {lo + 1}-{hi}, while the learners still know little: VBEM - BAPOMDP = {d_first:+.3f} "
                    f"(Welch p = {p_first:.2g}).")
            if late:
                d_late = sum(late[0]) / len(late[0]) - sum(late[1]) / len(late[1])
                text += f" Episodes {hi + 1}-{n_ep}: {d_late:+.3f} (Welch p = {_welch_p(*late):.2g})."
            lines += ["", text]
            data["first_block"] = {"episodes": [lo + 1, hi], "difference": d_first, "welch_p": p_first}
            rows.append({"experiment": "fig-6.1", "quantity": f"mean return VBEM - BAPOMDP, first {hi - lo} episodes (Tiger)",
                         "ours": round(d_first, 3), "thesis": "> 0 (plot only)",
                         "agrees": (d_first > 0) if p_first < 0.05 else None,
                         **verdicts.claim(d_first, p_first, n_runs, 1000)})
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
    estimated_seconds=lambda scale: 100 * 3.6 if scale == "quick" else 14.0 * 1000,
))


# =========================================================================== 4x3 with priors (6.4.2)
@dataclass(frozen=True)
class Grid4x3Config:
    """Thesis 6.4.2: the 4x3 grid, transitions unknown, prior eq. 6.52."""

    runs: int = 10
    """Runs per prior (10 in the thesis)."""
    episodes: int = 50
    """Episodes per run (50 in the thesis); VBEM is refitted on all data after each."""
    mixing: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
    """p of eq. 6.52: the weight of the true transition matrix against the uniform one."""
    strength: float = 10.0
    """n of eq. 6.52 (each row's counts sum to n / 2)."""
    discount: float = 0.75
    depth: int = 7
    """Lookahead depth (actions) in the MAP model."""
    vbem_iterations: int = 100
    vbem_tolerance: float = 1e-6
    max_steps: int = 100
    """Step limit per episode (an agent that never reaches a terminal is cut off)."""
    seed: int = 0

    @classmethod
    def quick(cls) -> "Grid4x3Config":
        return cls(runs=1, episodes=4, mixing=(0.2, 0.8), depth=3, max_steps=30, vbem_iterations=30)

    @classmethod
    def paper(cls) -> "Grid4x3Config":
        return cls()

    @classmethod
    def for_scale(cls, scale: str) -> "Grid4x3Config":
        return cls.quick() if check_scale(scale) == "quick" else cls.paper()

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "Grid4x3Config":
        data = dict(data)
        data["mixing"] = tuple(data["mixing"])
        return cls(**data)


#: Table 6.1 of the thesis: average L1 distance at the start and the end of the runs.
THESIS_TABLE_6_1 = {0.2: (47.53, 41.41), 0.4: (39.85, 36.72), 0.6: (33.81, 33.19), 0.8: (29.86, 27.19)}


def grid_learning_world(world: TabularPOMDP) -> TabularPOMDP:
    """The 4x3 as the learner sees it: the reward for entering a terminal square is an
    observation of that square (symbols ``good``/``bad`` added), the rest as in ``world``.

    The grid's reward depends on the state reached (+1, -1, or -0.04), so the known reward
    function used as evidence (thesis "Incorporating Rewards", first treatment) is exactly an
    observation of s_{t+1}; this is the 6-observation form of Cassandra's ``4x3.95.POMDP``."""
    terminal = torch.nonzero(world.terminal).flatten().tolist()
    S, O = world.num_states, world.num_observations
    Z = torch.zeros(S, O + len(terminal), dtype=world.dtype)
    Z[:, :O] = world.initial_observation
    for k, s in enumerate(terminal):
        Z[s] = 0.0
        Z[s, O + k] = 1.0
    names = tuple(world.observation_names) + tuple(
        ("good" if float(world.full_reward[0, 0, s, 0]) > 0 else "bad") if len(terminal) == 2 else f"terminal-{s}"
        for s in terminal)
    return world.replace(observation=Z.expand(world.num_actions, S, O + len(terminal)).clone(),
                         initial_observation=Z, observation_names=names, name=world.name + "-learner")


def _grid_symbol(world: TabularPOMDP, observation: int, reward: float) -> int:
    """The learner's observation symbol given the world's observation and the step's reward."""
    terminal = torch.nonzero(world.terminal).flatten().tolist()
    for k, s in enumerate(terminal):
        entering = world.full_reward[0, 0, s, 0]
        if abs(float(entering) - reward) <= 1e-9 and abs(reward - float(world.full_reward[0, 0, 0, 0])) > 1e-9:
            return world.num_observations + k
    return observation


class _MappedAgent:
    """Wraps an agent of the learner's model: observations mapped by ``symbol(obs, reward)``."""

    def __init__(self, agent, symbol):
        self.agent, self.symbol = agent, symbol

    def reset(self, observation, generator):
        self.agent.reset(observation, generator)

    def act(self, generator):
        return self.agent.act(generator)

    def observe(self, action, observation, reward):
        self.agent.observe(action, self.symbol(observation, reward), reward)


def _mapped_episodes(world: TabularPOMDP, episodes) -> list:
    out = []
    for ep in episodes:
        obs = [ep.observations[0]] + [_grid_symbol(world, o, r) for o, r in zip(ep.observations[1:], ep.rewards)]
        out.append(dataclasses.replace(ep, observations=obs))
    return out


def transition_l1(estimate: torch.Tensor, true: torch.Tensor) -> float:
    """L1 distance between transition tables: the sum of |E[T] - T| over all (a, s, s')
    (every row, the terminal squares' too; 6.4.2 and docs/deviations.md)."""
    return float((estimate - true).abs().sum())


def _grid_nonterminal_base() -> float:
    """sum of |U - T| over the non-terminal rows of the thesis' 4x3."""
    world = _world("grid-4x3")
    T = world.transition[:, ~world.terminal]
    return float((T - 1.0 / world.num_states).abs().sum())


def grid_run(p: float, seed: int, config: dict) -> dict:
    """One run on the 4x3 with mixing proportion ``p``: per episode the discounted return and
    the L1 distance of the posterior-mean transitions to the truth (after that episode's refit);
    ``l1_prior`` is the distance of the prior mean."""
    from ignota.models.bayes_pomdp import mixed_prior

    cfg = Grid4x3Config.from_json(config)
    torch.set_num_threads(1)
    world = _world("grid-4x3", discount=cfg.discount)
    learn = grid_learning_world(world)
    generator = torch.Generator().manual_seed(_seed(cfg.seed, int(round(p * 1000)), seed))
    prior_t = mixed_prior(world.transition, p, cfg.strength)
    from ignota.models.bayes_pomdp import DirichletPrior, FixedParts, POMDPParameters

    known = POMDPParameters.from_pomdp(learn, tied=True)
    prior = DirichletPrior(torch.ones_like(known.initial), prior_t, torch.ones_like(known.observation))
    learner = _Learner(prior, known, FixedParts(initial=True, observation=True), learn)
    model = _prior_map_pomdp(learner)
    l1_prior = transition_l1(prior.mean().transition, world.transition)
    episodes, returns, l1, steps = [], [], [], []
    with torch.no_grad():
        for _ in range(cfg.episodes):
            agent = _MappedAgent(_RobustBeliefAgent(model, LookaheadPolicy(model, cfg.depth)),
                                 lambda o, r: _grid_symbol(world, o, r))
            ep = sample_episode(world, agent, generator, max_steps=cfg.max_steps)
            episodes.append(ep)
            returns.append(ep.discounted_return(cfg.discount))
            steps.append(len(ep.actions))
            result = _vbem_fit(learner, _mapped_episodes(world, episodes), cfg.vbem_iterations, cfg.vbem_tolerance, False)
            l1.append(transition_l1(result.posterior_mean().transition, world.transition))
            model = _map_pomdp(result, learn)
    return {"p": p, "seed": seed, "returns": returns, "l1": l1, "l1_prior": l1_prior, "steps": steps}


def _grid_units(scale: str, config: Grid4x3Config | None = None) -> list[Unit]:
    cfg = config or Grid4x3Config.for_scale(scale)
    return [Unit(f"p{p:.1f}-run{run:02d}", grid_run, {"p": p, "seed": run, "config": cfg.to_json()})
            for run in range(cfg.runs) for p in cfg.mixing]


def _grid_summarise(scale: str, results: dict[str, dict], out_dir: Path, config: Grid4x3Config | None = None) -> Section:
    cfg = config or Grid4x3Config.for_scale(scale)
    by_p: dict[float, list[dict]] = {}
    for r in results.values():
        by_p.setdefault(float(r["p"]), []).append(r)
    by_p = {p: sorted(rs, key=lambda r: r["seed"]) for p, rs in sorted(by_p.items())}
    ret = {p: _curve([r["returns"] for r in rs]) for p, rs in by_p.items()}
    l1 = {p: _curve([r["l1"] for r in rs]) for p, rs in by_p.items()}
    figures = []
    if by_p:
        runs = min(len(rs) for rs in by_p.values())
        figures.append(_plot(out_dir / "fig-6.3-4x3-return.png", {f"p = {p}": c for p, c in ret.items()}, "episode",
                             "average discounted return", f"4x3: average over {runs} runs (thesis fig. 6.3)"))
        figures.append(_plot(out_dir / "fig-6.4-4x3-l1.png", {f"p = {p}": c for p, c in l1.items()}, "episode",
                             "L1 distance of E[T] to T", f"4x3: average over {runs} runs (thesis fig. 6.4)"))
    lines = [
        f"4x3 with priors (thesis 6.4.2): transitions unknown, prior eq. 6.52 with n = {cfg.strength}, discount "
        f"{cfg.discount}, lookahead depth {cfg.depth}, {cfg.episodes} episodes per run, runs per p: "
        + ", ".join(f"{p} {len(rs)}" for p, rs in by_p.items()) + " (thesis: 50 episodes x 10 runs). "
        "L1 = sum over all (a, s, s') of |E_q[T] - T|, E_q the posterior mean after each episode's refit.",
        "",
        "| p | prior L1 (ours) | START ours (after episode 1) | START thesis | END ours | END thesis | mean return ours |",
        "|---|---|---|---|---|---|---|",
    ]
    rows = []
    data = {"l1": {}, "returns": {}, "config": cfg.to_json()}
    for p, rs in by_p.items():
        prior_l1 = _mean_sd([r["l1_prior"] for r in rs])[0]
        start, end = l1[p][0][0], l1[p][0][-1]
        ts, te = THESIS_TABLE_6_1.get(round(p, 1), (float("nan"), float("nan")))
        mr = _mean_sd([sum(r["returns"]) / len(r["returns"]) for r in rs])[0]
        lines.append(f"| {p} | {prior_l1:.2f} | {start:.2f} | {ts} | {end:.2f} | {te} | {mr:.3f} |")
        data["l1"][str(p)] = {"mean": l1[p][0], "se": l1[p][1], "prior": prior_l1}
        data["returns"][str(p)] = {"mean": ret[p][0], "se": ret[p][1]}
        # END is after the thesis' 50 episodes only with its protocol (50 episodes, depth 7); the quick
        # runs stop earlier, so they are no runs of that protocol; the statistic: within 10% (the
        # thesis prints one number, no spread)
        protocol = cfg.episodes == 50 and cfg.depth == 7
        within = abs(end - te) <= 0.1 * te
        rows.append({"experiment": "table-6.1", "quantity": f"L1 END, p = {p}", "ours": round(end, 2), "thesis": te,
                     "agrees": within if protocol else None,
                     **(verdicts.from_flag(within, len(rs)) if protocol else verdicts.from_flag(None, 0))})
    if by_p:
        base = _grid_nonterminal_base()
        lines += ["",
                  "The prior's L1 is (1 - p) * sum |U - T| under any elementwise convention, so it is linear in "
                  "1 - p; the thesis' START values (47.53, 39.85, 33.81, 29.86) are not (START / (1 - p) = 59.4, "
                  "66.4, 84.5, 149.3), so they are not the prior's distance under this or any other elementwise "
                  "sum. Summed over the nine non-terminal squares only, the prior's L1 would be "
                  + ", ".join(f"{(1 - p) * base:.2f}" for p in by_p) + " (p = "
                  + ", ".join(str(p) for p in by_p) + "); we sum over all rows. See docs/deviations.md.",
                  "",
                  "Ordering: in the thesis the weaker priors never catch up with the stronger (L1 decreasing in p "
                  "throughout); ours: " + (
                      "the same ordering at the end." if all(l1[a][0][-1] > l1[b][0][-1] for a, b in zip(list(l1), list(l1)[1:]))
                      else "not the same ordering at the end.")]
    return Section("\n".join(lines) + "\n", data, figures, rows)


def grid_experiment(config: Grid4x3Config | None = None, out_dir: Path | str | None = None) -> Section:
    """Run the 4x3 prior experiment in this process (for notebooks) and summarise it."""
    cfg = config or Grid4x3Config.quick()
    results = {u.key: u.fn(**u.kwargs) for u in _grid_units("quick", cfg)}
    return _grid_summarise("quick", results, Path(out_dir or "."), cfg)


register(Experiment(
    name="table-6.1",
    chapter="ch6",
    title="4x3 with priors: return and L1 distance of E[T] (thesis 6.4.2, fig. 6.3, 6.4, Table 6.1)",
    units=_grid_units,
    summarise=lambda scale, results, out_dir: _grid_summarise(scale, results, out_dir),
    estimated_seconds=lambda scale: 15.0 if scale == "quick" else 40 * 120.0,
))


# =========================================================================== M-Maze with priors (6.4.3)
@dataclass(frozen=True)
class MMazeConfig:
    """Thesis 6.4.3: the deterministic M-Maze, priors by eq. 6.53, VBEM then HSVI."""

    repetitions: int = 40
    """Independent repetitions of each (prior, data policy) pair (40 in the thesis)."""
    episodes: int = 100
    """Episodes of data collected by the data policy (100 in the thesis)."""
    priors: tuple[str, ...] = ("uniform", "weak", "strong")
    """``uniform``: Dirichlet(1, ..., 1) (the uniform distribution on each simplex); ``weak``:
    eq. 6.53 with S = 1, B = 0.5; ``strong``: eq. 6.53 with S = 5, B = 20; on every row of I, T, Z."""
    policies: tuple[str, ...] = ("exploiting", "exploring")
    """``exploiting``: the optimal policy; ``exploring``: the optimal action with probability 0.5,
    otherwise a uniformly random one."""
    discount: float = 0.99
    """The optimal return -3.95 and the hopeless -91.98 of Tables 6.2/6.3 are returns at discount
    0.99 (5 steps of -1 then +1; 251 steps of -1)."""
    max_steps: int = 251
    """Step limit of an episode, data and evaluation alike (251 steps of -1 give -91.98)."""
    vbem_iterations: int = 100
    vbem_tolerance: float = 1e-6
    planner: str = "hsvi"
    """``hsvi`` (the thesis) or ``qmdp`` (a fast stand-in for experiments on the pipeline)."""
    hsvi_trials: int | None = 2000
    """HSVI's budget per learned model in trials (``max_trials``): a budget in work, not seconds,
    so that the same seed gives the same numbers on any machine (the thesis: at most 10 minutes).
    On the learned models of the quick scale HSVI reaches the gap within 80 trials."""
    hsvi_time_limit: float | None = None
    """Optional wall-clock cap in seconds as well (None: none; a run that hits it is no longer
    reproducible from its seed, and says so in ``hsvi_stopped``)."""
    hsvi_gap: float = 0.01
    seed: int = 0

    @classmethod
    def quick(cls) -> "MMazeConfig":
        """Tiny runs for tests and notebooks."""
        return cls(repetitions=1, episodes=20, hsvi_trials=100)

    @classmethod
    def fewer_runs(cls) -> "MMazeConfig":
        """The thesis' data protocol (100 episodes) with 4 of its 40 repetitions and at most 500
        HSVI trials per model: the quick scale of ``ignota reproduce``."""
        return cls(repetitions=4, hsvi_trials=500)

    @classmethod
    def paper(cls) -> "MMazeConfig":
        return cls()

    @classmethod
    def for_scale(cls, scale: str) -> "MMazeConfig":
        return cls.fewer_runs() if check_scale(scale) == "quick" else cls.paper()

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "MMazeConfig":
        data = dict(data)
        data["priors"] = tuple(data["priors"])
        data["policies"] = tuple(data["policies"])
        return cls(**data)


#: Tables 6.2 and 6.3 of the thesis: (mean, sd) of the return and the number of optimal runs of 40.
THESIS_TABLE_6_2 = {("uniform", "exploiting"): (-91.98, 0.00), ("uniform", "exploring"): (-91.98, 0.00),
                    ("weak", "exploiting"): (-91.98, 0.00), ("weak", "exploring"): (-17.16, 31.83),
                    ("strong", "exploiting"): (-91.98, 0.00), ("strong", "exploring"): (-25.96, 38.60)}
THESIS_TABLE_6_3 = {("uniform", "exploiting"): 0, ("uniform", "exploring"): 0, ("weak", "exploiting"): 0,
                    ("weak", "exploring"): 34, ("strong", "exploiting"): 0, ("strong", "exploring"): 30}
_PRIOR_PARAMETERS = {"weak": (1.0, 0.5), "strong": (5.0, 20.0)}
OPTIMAL_RETURN = -3.95


def mmaze_prior(world: TabularPOMDP, prior: str) -> DirichletPrior:
    """The Dirichlet prior over I, T and the thesis' action-free Z of the M-Maze (eq. 6.53)."""
    from ignota.models.bayes_pomdp import DirichletPrior, biased_prior

    I, T, Z = world.initial_belief, world.transition, world.initial_observation
    if prior == "uniform":
        return DirichletPrior(torch.ones_like(I), torch.ones_like(T), torch.ones_like(Z))
    if prior not in _PRIOR_PARAMETERS:
        raise ValueError(f"unknown M-Maze prior {prior!r}; expected uniform, weak or strong")
    samples, bias = _PRIOR_PARAMETERS[prior]
    return DirichletPrior(biased_prior(I, samples, bias), biased_prior(T, samples, bias), biased_prior(Z, samples, bias))


class _DataPolicy:
    """The data-collecting agent: the optimal policy of the true maze (QMDP on it, which is
    optimal here: the start's uncertainty is resolved by the corners before it matters; checked
    in the tests), with probability ``explore`` replaced by a uniformly random action."""

    def __init__(self, world: TabularPOMDP, explore: float):
        from ignota.models import BeliefAgent
        from ignota.policies.value_iteration import QMDPPolicy

        self.world, self.explore = world, explore
        self.inner = BeliefAgent(world, QMDPPolicy(world))

    def reset(self, observation, generator):
        self.inner.reset(observation, generator)

    def act(self, generator):
        a = self.inner.act(generator)
        if self.explore > 0 and float(torch.rand((), generator=generator)) < self.explore:
            a = int(torch.randint(self.world.num_actions, (), generator=generator))
        return a

    def observe(self, action, observation, reward):
        self.inner.observe(action, observation, reward)


def _mmaze_planner(model: TabularPOMDP, cfg: MMazeConfig):
    """``belief -> action`` in the learned model: HSVI's lower-bound policy (or QMDP)."""
    if cfg.planner == "qmdp":
        from ignota.policies.value_iteration import QMDPPolicy

        return QMDPPolicy(model, max_iterations=100_000), {}
    if cfg.planner != "hsvi":
        raise ValueError(f"unknown planner {cfg.planner!r}; expected hsvi or qmdp")
    return _hsvi_policy(model, cfg)


def mmaze_run(prior: str, policy: str, seed: int, config: dict) -> dict:
    """One repetition: collect data with ``policy``, learn by VBEM from ``prior``, plan in the MAP
    model, and evaluate the plan in the true maze from each start (exactly: it is deterministic)."""
    from ignota.models.bayes_pomdp import EpisodeBatch

    cfg = MMazeConfig.from_json(config)
    if policy not in ("exploiting", "exploring"):
        raise ValueError(f"unknown data policy {policy!r}; expected exploiting or exploring")
    torch.set_num_threads(1)
    world = _world("m-maze", discount=cfg.discount)
    generator = torch.Generator().manual_seed(_seed(cfg.seed, cfg.priors.index(prior), cfg.policies.index(policy), seed))
    with torch.no_grad():
        collector = _DataPolicy(world, 0.5 if policy == "exploring" else 0.0)
        data = [sample_episode(world, collector, generator, max_steps=cfg.max_steps) for _ in range(cfg.episodes)]
        batch = EpisodeBatch.from_episodes(data, world.num_observations, world.num_actions)
        from ignota.inference.vbem import vbem

        # Started at q = prior for the biased priors; from random parameters (vbem's default,
        # drawn from this run's generator) for the uniform prior, where q = prior is a symmetric
        # fixed point in which every state is alike.
        p0 = mmaze_prior(world, prior)
        result = vbem(batch, p0, init=None if prior == "uniform" else p0, generator=generator,
                      iterations=cfg.vbem_iterations, tolerance=cfg.vbem_tolerance, rewards="occupancy")
        mean_reward = float(sum(sum(e.rewards) for e in data) / max(sum(len(e.rewards) for e in data), 1))
        reward = result.counts.occupancy_reward(default=mean_reward)
        model = result.map_model().to_pomdp(reward=reward, discount=cfg.discount, name="m-maze-learned")
    choose, planner_info = _mmaze_planner(model, cfg)
    returns = []
    with torch.no_grad():
        for start in torch.nonzero(world.initial_belief).flatten().tolist():
            b0 = torch.zeros_like(world.initial_belief)
            b0[start] = 1.0
            ep = sample_episode(world.replace(initial_belief=b0), _RobustBeliefAgent(model, choose),
                                generator, max_steps=cfg.max_steps)
            returns.append(ep.discounted_return(cfg.discount))
    weights = world.initial_belief[world.initial_belief > 0].tolist()
    value = float(sum(w * r for w, r in zip(weights, returns)))
    return {"prior": prior, "policy": policy, "seed": seed, "return": value, "returns_by_start": returns,
            "optimal": abs(value - OPTIMAL_RETURN) < 0.005, "vbem_iterations": result.iterations,
            "vbem_converged": result.converged, "data_steps": batch.num_steps, **planner_info}


def _mmaze_units(scale: str, config: MMazeConfig | None = None) -> list[Unit]:
    cfg = config or MMazeConfig.for_scale(scale)
    return [Unit(f"{prior}-{policy}-rep{rep:02d}", mmaze_run,
                 {"prior": prior, "policy": policy, "seed": rep, "config": cfg.to_json()})
            for rep in range(cfg.repetitions) for prior in cfg.priors for policy in cfg.policies]


def _mmaze_summarise(scale: str, results: dict[str, dict], out_dir: Path, config: MMazeConfig | None = None) -> Section:
    cfg = config or MMazeConfig.for_scale(scale)
    cells: dict[tuple[str, str], list[dict]] = {}
    for r in results.values():
        cells.setdefault((r["prior"], r["policy"]), []).append(r)
    lines = [
        f"M-Maze with priors (thesis 6.4.3, Tables 6.2 and 6.3): deterministic 11-state M-Maze, I, T and Z "
        f"unknown, {cfg.episodes} data episodes per repetition, VBEM at most {cfg.vbem_iterations} iterations, "
        f"planner {cfg.planner}" + (f" (at most {cfg.hsvi_trials} trials per model"
                                    + (f" and {cfg.hsvi_time_limit:g} s" if cfg.hsvi_time_limit is not None else "")
                                    + "; the thesis allowed 10 min)" if cfg.planner == "hsvi" else "")
        + f", returns at discount {cfg.discount} over at most {cfg.max_steps} steps, evaluated exactly from both "
        "starts (the mean of the two). Repetitions per cell: "
        + ", ".join(f"{p}/{q} {len(v)}" for (p, q), v in sorted(cells.items())) + " (thesis: 40).",
        "",
        "Table 6.2, mean (sd) of the return, ours | thesis:",
        "",
        "| prior | " + " | ".join(f"{q} ours | {q} thesis" for q in cfg.policies) + " |",
        "|---|" + "---|---|" * len(cfg.policies),
    ]
    data, rows = {}, []
    for prior in cfg.priors:
        row = []
        for policy in cfg.policies:
            rs = cells.get((prior, policy), [])
            m, sd = _mean_sd([r["return"] for r in rs])
            tm, tsd = THESIS_TABLE_6_2[(prior, policy)]
            row += [f"{m:.2f} ({sd:.2f})" if rs else "-", f"{tm:.2f} ({tsd:.2f})"]
            n_opt = sum(bool(r["optimal"]) for r in rs)
            data[f"{prior}/{policy}"] = {"mean": m, "sd": sd, "optimal": n_opt, "runs": len(rs),
                                         "returns": [r["return"] for r in sorted(rs, key=lambda r: r["seed"])]}
        lines.append(f"| {prior} | " + " | ".join(row) + " |")
    lines += ["", "Table 6.3, runs reaching the optimal -3.95 (ours of our runs | thesis of 40):", "",
              "| prior | " + " | ".join(f"{q} ours | {q} thesis" for q in cfg.policies) + " |",
              "|---|" + "---|---|" * len(cfg.policies)]
    for prior in cfg.priors:
        row = []
        for policy in cfg.policies:
            d = data[f"{prior}/{policy}"]
            t = THESIS_TABLE_6_3[(prior, policy)]
            row += [f"{d['optimal']} of {d['runs']}", f"{t} of 40"]
            if d["runs"]:
                ours_frac, thesis_frac = d["optimal"] / d["runs"], t / 40
                # agreement: within two binomial standard errors of the thesis' fraction (at least 0.1)
                tol = max(0.1, 2 * math.sqrt(max(thesis_frac * (1 - thesis_frac), 0.05) / d["runs"]))
                # the verdict: Fisher's exact test of our k of n against the thesis' k of 40, counting
                # only runs with the thesis' 100 data episodes
                n = d["runs"] if cfg.episodes == 100 else 0
                rows.append({"experiment": "table-6.3", "quantity": f"optimal runs, {prior} prior, {policy} data",
                             "ours": f"{d['optimal']}/{d['runs']}", "thesis": f"{t}/40",
                             "agrees": abs(ours_frac - thesis_frac) <= tol,
                             **verdicts.counts(d["optimal"] if n else 0, n, t, 40)})
        lines.append(f"| {prior} | " + " | ".join(row) + " |")
    figures = []
    if cells:
        from ignota.experiments.plotting import new_figure, save_figure

        fig, ax = new_figure(figsize=(6.4, 3.6))
        labels = [f"{p}\n{q}" for p in cfg.priors for q in cfg.policies]
        ours = [data[f"{p}/{q}"]["optimal"] / max(data[f"{p}/{q}"]["runs"], 1) for p in cfg.priors for q in cfg.policies]
        thesis = [THESIS_TABLE_6_3[(p, q)] / 40 for p in cfg.priors for q in cfg.policies]
        x = range(len(labels))
        ax.bar([i - 0.2 for i in x], ours, 0.4, label="ours")
        ax.bar([i + 0.2 for i in x], thesis, 0.4, label="thesis")
        ax.set_xticks(list(x))
        ax.set_xticklabels(labels, fontsize=7)
        ax.set_ylabel("fraction of runs optimal")
        ax.set_title("M-Maze: runs reaching -3.95 (thesis Table 6.3)")
        ax.legend()
        fig.tight_layout()
        figures.append(save_figure(fig, out_dir / "table-6.3-mmaze-optimal.png", dpi=100))
    return Section("\n".join(lines) + "\n", data, figures, rows)


def mmaze_experiment(config: MMazeConfig | None = None, out_dir: Path | str | None = None) -> Section:
    """Run the M-Maze prior experiment in this process (for notebooks) and summarise it."""
    cfg = config or MMazeConfig.quick()
    results = {u.key: u.fn(**u.kwargs) for u in _mmaze_units("quick", cfg)}
    return _mmaze_summarise("quick", results, Path(out_dir or "."), cfg)


register(Experiment(
    name="table-6.2",
    chapter="ch6",
    title="M-Maze with priors: VBEM then HSVI (thesis 6.4.3, Tables 6.2 and 6.3)",
    units=_mmaze_units,
    summarise=lambda scale, results, out_dir: _mmaze_summarise(scale, results, out_dir),
    estimated_seconds=lambda scale: 24 * 3.0 if scale == "quick" else 240 * 65.0,
    revision=1,  # 1: HSVI's budget in trials, not seconds (issue 11, item 9)
))


def _hsvi_policy(model: TabularPOMDP, cfg: MMazeConfig):
    """HSVI (Smith and Simmons 2004) on the learned model; its lower-bound policy acts."""
    from ignota.policies.hsvi import hsvi

    result = hsvi(model, gap=cfg.hsvi_gap, time_limit=cfg.hsvi_time_limit, max_trials=cfg.hsvi_trials)
    stopped = ("gap" if result.converged else "trials" if cfg.hsvi_trials is not None and result.trials >= cfg.hsvi_trials
               else "time")
    return result.policy(), {"hsvi_lower": float(result.lower), "hsvi_upper": float(result.upper),
                             "hsvi_trials": int(result.trials), "hsvi_stopped": stopped}
