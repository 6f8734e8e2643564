"""Population simulated annealing over finite state controllers (thesis 5.3, Algorithm 5.1).

At each temperature (an *iteration*) every member ``s`` of the population ``p`` runs a chain of
``proposals`` proposals. A proposal is made by one operator of Table 5.1, chosen with fixed
probabilities:

- **cloning** (global, probability ``cloning``): a copy of a member of ``p`` drawn with
  probability increasing in its estimated return (see :func:`cloning_weights`);
- **jumping** (``jumping``): a random controller with one state more or fewer than ``s``
  (within ``min_states..max_states``), weights ``U[0.1, 2]``;
- **GAPS** (``gaps``): one GAPS step (:mod:`ignota.policies.gaps`) from ``s``, its gradient
  estimated from ``episodes`` episodes of ``s``;
- **perturbation** (otherwise): one weight ``v`` of the action or (equally likely) the
  transition matrix replaced by ``0.5 v + U(0, v)``.

Each proposal's quality is its mean return over ``episodes`` fresh episodes (eq. 5.1). It
replaces ``s`` when ``d = quality(proposal) - quality(s) >= 0``, and otherwise with the
probability the text of 5.3.3 describes: proportional to the temperature and inversely
proportional to the loss, ``min(1, temp / |d|)`` (``acceptance="text"``, the default; the
printed ``min(1, exp(d) / temp)`` grows as the temperature falls, contradicting the text; see
``docs/deviations.md``). ``acceptance="printed"`` is the formula as printed, for measurement;
``acceptance="metropolis"`` gives ``exp(d / temp)``. When no chain
accepts anything the search stops (Algorithm 5.1: ``p = p'``); otherwise the temperature is
multiplied by ``cooling`` until it reaches ``final_temperature``.

All chains of an iteration are independent given ``p`` (cloning reads the population at the
start of the iteration), so one compiled kernel runs them in parallel, each chain with its own
random stream: the result does not depend on the thread count. ``cloning_source="current"``
instead runs the chains one after another, cloning from members in their new state. Between
iterations the state can be checkpointed (atomically) and a run resumed from it gives the same
numbers.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from ignota.models.atomic import atomic_path

from .fsc import FSCPopulation
from .rollout import (
    WorldTables,
    _as_world,
    _env_step_limit,
    _episode,
    _episode_grad,
    _pick,
    _policy_tables,
    _is_env,
    _uniform,
    policy_arrays,
    rollout,
    rollout_env,
    seed_streams,
    world_sizes,
)

if TYPE_CHECKING:
    import gymnasium

    from ignota.models import TabularPOMDP

__all__ = ["AnnealingConfig", "AnnealingResult", "population_annealing", "cloning_weights", "OPERATORS"]

log = logging.getLogger(__name__)


def _drop_stale_kernels() -> None:
    """numba's ``cache=True`` checks only the file that defines a function: the kernels cached here
    compile rollout.py's episode code into themselves, so after an edit of rollout.py alone they would
    keep running the old code. Cache files here older than rollout.py are removed (the kernels compile
    again on first use). Only numba's default cache location (``__pycache__`` beside this file)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    from . import rollout as _rollout

    try:
        source = Path(_rollout.__file__).stat().st_mtime
        for f in (Path(__file__).parent / "__pycache__").glob("annealing.*.nb[ic]"):
            if f.stat().st_mtime < source:
                f.unlink(missing_ok=True)
    except OSError:  # a read-only install, or another process removed it first
        pass


_drop_stale_kernels()

OPERATORS = ("cloning", "jumping", "gaps", "perturbation")
ACCEPTANCE = ("text", "metropolis", "printed")
GAPS_UPDATES = ("batch", "episode")
CLONING_SOURCES = ("iteration-start", "current")


@dataclass
class AnnealingConfig:
    """Parameters of population simulated annealing; defaults are the thesis' (5.3, 5.5)."""

    population: int = 10
    """Individuals in the population (Table 5.3 uses 10 to 80)."""
    proposals: int = 1000
    """Proposals per individual per temperature step (5.5)."""
    episodes: int = 10
    """Episodes per return estimate (5.5), and per GAPS gradient."""
    min_states: int = 1
    max_states: int = 5
    """Controllers have min_states..max_states internal states (5.5: 1 to 5)."""
    initial_states: int = 1
    """Internal states of the initial controller (5.5: one state)."""
    initial_weight: float = 1.0
    """Every weight of the initial controller (5.5: all one)."""
    cloning: float = 0.10
    jumping: float = 0.05
    gaps: float = 0.0
    """Operator probabilities; perturbation has the rest (5.5: cloning 0.10, jumping 0.05)."""
    initial_temperature: float = 100.0
    final_temperature: float = 0.001
    cooling: float = 0.9
    """Geometric cooling: temp <- cooling * temp while temp > final_temperature (5.5)."""
    max_steps: int = 1000
    """Episodes are halted after this many steps (5.5)."""
    tau: float = 1.0
    """Boltzmann temperature of the controllers (4.4; the thesis gives no value)."""
    gaps_step_size: float = 0.001
    """GAPS step size alpha (eq. 4.16-4.17; the thesis gives no value)."""
    jump_low: float = 0.1
    jump_high: float = 2.0
    """Weights of a jumped-to controller are U[jump_low, jump_high] (5.3.2)."""
    acceptance: str = "text"
    """``"text"``: min(1, temp / |d|) as 5.3.3 describes; ``"metropolis"``: exp(d / temp);
    ``"printed"``: min(1, exp(d) / temp), the formula as printed in 5.3.3."""
    gaps_update: str = "episode"
    """``"episode"`` (default): a step after every episode, each from that episode's estimate at
    the weights it ran with (eq. 4.16-4.17 applied per episode; ``episodes`` times the batch
    step's length on average); ``"batch"``: one GAPS step of ``gaps_step_size`` times the
    estimate averaged over the ``episodes`` episodes. The default is the one whose Table 5.5
    matches the thesis under the caption's reading (``docs/deviations.md``)."""
    cloning_source: str = "iteration-start"
    """Whom cloning copies. ``"iteration-start"``: the population as it was when the iteration
    began (Algorithm 5.1 builds ``p'`` from an unchanged ``p``; the chains are independent and run
    in parallel). ``"current"``: members are processed one after another and a clone copies
    members already processed in this iteration in their new state (``p`` updated in place, a
    sequential implementation's reading); cloning weights follow the current estimates."""
    reestimate: bool = False
    """False: the incumbent ``s`` keeps the estimate it was accepted with. True: ``quality(s)`` is
    re-estimated from ``episodes`` fresh episodes at every proposal, as Algorithm 5.1 calls it
    (twice the episodes; a lucky estimate no longer shields the incumbent)."""
    max_iterations: int | None = None
    """Stop after this many temperature steps (None: only the schedule and the stopping rule)."""

    def validate(self) -> "AnnealingConfig":
        def need(cond, msg):
            if not cond:
                raise ValueError(f"annealing config: {msg}")
        need(self.population >= 1, f"population must be >= 1, got {self.population}")
        need(self.proposals >= 1, f"proposals must be >= 1, got {self.proposals}")
        need(self.episodes >= 1, f"episodes must be >= 1, got {self.episodes}")
        need(1 <= self.min_states <= self.max_states, f"need 1 <= min_states <= max_states, got {self.min_states}, {self.max_states}")
        need(self.min_states <= self.initial_states <= self.max_states,
             f"initial_states must lie in {self.min_states}..{self.max_states}, got {self.initial_states}")
        for name in ("cloning", "jumping", "gaps"):
            v = getattr(self, name)
            need(0.0 <= v <= 1.0, f"{name} probability must lie in [0, 1], got {v}")
        need(self.cloning + self.jumping + self.gaps <= 1.0 + 1e-12,
             f"cloning + jumping + gaps = {self.cloning + self.jumping + self.gaps} exceeds 1")
        need(self.initial_temperature > 0 and self.final_temperature > 0,
             f"temperatures must be positive, got {self.initial_temperature}, {self.final_temperature}")
        need(0.0 < self.cooling < 1.0, f"cooling must lie in (0, 1), got {self.cooling}")
        need(self.max_steps >= 1, f"max_steps must be >= 1, got {self.max_steps}")
        need(self.tau > 0, f"tau must be positive, got {self.tau}")
        need(self.jump_low <= self.jump_high, f"need jump_low <= jump_high, got {self.jump_low}, {self.jump_high}")
        need(self.acceptance in ACCEPTANCE, f"acceptance must be one of {ACCEPTANCE}, got {self.acceptance!r}")
        need(self.gaps_update in GAPS_UPDATES, f"gaps_update must be one of {GAPS_UPDATES}, got {self.gaps_update!r}")
        need(self.cloning_source in CLONING_SOURCES,
             f"cloning_source must be one of {CLONING_SOURCES}, got {self.cloning_source!r}")
        need(self.max_iterations is None or self.max_iterations >= 0, f"max_iterations must be >= 0, got {self.max_iterations}")
        return self

    def schedule_length(self) -> int:
        """Temperature steps the schedule allows (110 with the thesis' values)."""
        n, t = 0, self.initial_temperature
        while t > self.final_temperature:
            n += 1
            t *= self.cooling
        return n


@dataclass
class AnnealingResult:
    """The final population and how the run went.

    population : FSCPopulation; estimated_returns : Tensor ``(P,)``, the quality each final member
    was accepted with; history : one dict per iteration (temperature, acceptance_rate,
    best/mean estimated return, env_steps, seconds, operator counts); env_steps : all steps
    simulated; stopped : ``"schedule"``, ``"nothing accepted"`` or ``"max_iterations"``."""

    population: FSCPopulation
    estimated_returns: Tensor
    history: list[dict]
    env_steps: int
    seconds: float
    iterations: int
    stopped: str
    config: AnnealingConfig = field(repr=False, default_factory=AnnealingConfig)

    @property
    def best_index(self) -> int:
        return int(torch.argmax(self.estimated_returns))

    def to_json(self) -> dict:
        q = self.estimated_returns
        return {
            "best_estimated_return": float(q.max()),
            "worst_estimated_return": float(q.min()),
            "mean_estimated_return": float(q.mean()),
            "sd_estimated_return": float(q.std(unbiased=False)) if q.numel() > 1 else 0.0,
            "estimated_returns": q.tolist(),
            "sizes": self.population.sizes.tolist(),
            "states": int(self.population.sizes[self.best_index]),
            "env_steps": int(self.env_steps),
            "seconds": float(self.seconds),
            "iterations": self.iterations,
            "stopped": self.stopped,
        }


def cloning_weights(estimated_returns: np.ndarray) -> np.ndarray:
    """Cloning probabilities from estimated returns (which are negative in goal tasks).

    Probability proportional to ``q_i - min(q) + (max(q) - min(q)) / P``: increasing in the return,
    invariant to adding a constant to every reward, the worst member keeps a small chance, and
    equal returns give equal probabilities. (The thesis says "proportional to estimated return",
    which is undefined for negative returns; docs/deviations.md.)"""
    q = np.asarray(estimated_returns, dtype=np.float64)
    lo, hi = float(q.min()), float(q.max())
    if not hi > lo:
        return np.full(q.shape, 1.0 / q.size)
    w = q - lo + (hi - lo) / q.size
    return w / w.sum()


# --------------------------------------------------------------------------- the kernel
@njit(cache=True)
def _add_scaled(aw, tw, g_a, g_c, size, scale):
    """The GAPS step (eq. 4.16-4.17) on the first ``size`` nodes: ``aw += scale g_a``,
    ``tw[:, :, :size] += scale g_c``."""
    for m in range(size):
        for a in range(aw.shape[1]):
            aw[m, a] += scale * g_a[m, a]
        for o in range(tw.shape[1]):
            for n in range(size):
                tw[m, o, n] += scale * g_c[m, o, n]


@njit(cache=True)
def _estimate(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma, cum_a, cum_c, m0, episodes,
              max_steps, rng, ri):
    total = 0.0
    steps = 0
    for _ in range(episodes):
        g, k, _d = _episode(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma, cum_a, cum_c, m0,
                            max_steps, rng, ri)
        total += g
        steps += k
    return total / episodes, steps


@njit(cache=True, parallel=True)
def _iteration(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma,
               pop_aw, pop_tw, pop_sizes, pop_q, clone_cdf, temp, proposals, episodes, max_steps,
               p_clone, p_jump, p_gaps, min_states, max_states, tau, step_size, jump_low, jump_high,
               rule, per_episode, reestimate, first, last, rng, out_aw, out_tw, out_sizes, out_q, accepted, env_steps,
               op_tries, op_accepts):
    n_pop = pop_sizes.shape[0]
    n_a = pop_aw.shape[2]
    n_o = pop_tw.shape[2]
    for i in prange(first, last):
        cur_aw = pop_aw[i].copy()
        cur_tw = pop_tw[i].copy()
        cur_size = pop_sizes[i]
        cur_q = pop_q[i]
        prop_aw = np.zeros_like(cur_aw)
        prop_tw = np.zeros_like(cur_tw)
        prob_a = np.zeros_like(cur_aw)
        cum_a = np.ones_like(cur_aw)
        prob_c = np.zeros_like(cur_tw)
        cum_c = np.ones_like(cur_tw)
        g_a = np.zeros_like(cur_aw)
        g_c = np.zeros_like(cur_tw)
        buf_m = np.empty(max_steps + 1, np.int64)
        buf_a = np.empty(max_steps + 1, np.int64)
        buf_o = np.empty(max_steps + 1, np.int64)
        buf_r = np.empty(max_steps + 1, np.float64)
        cur_prob_a = np.zeros_like(cur_aw)
        cur_cum_a = np.ones_like(cur_aw)
        cur_prob_c = np.zeros_like(cur_tw)
        cur_cum_c = np.ones_like(cur_tw)
        if reestimate:
            _policy_tables(cur_aw, cur_tw, cur_size, tau, cur_prob_a, cur_cum_a, cur_prob_c, cur_cum_c)
        steps = 0
        n_acc = 0
        for _j in range(proposals):
            u = _uniform(rng, i)
            prop_size = cur_size
            if u < p_clone:
                op = 0
                k = _pick(clone_cdf, 0, n_pop, _uniform(rng, i))
                prop_size = pop_sizes[k]
                prop_aw[:, :] = pop_aw[k]
                prop_tw[:, :, :] = pop_tw[k]
            elif u < p_clone + p_jump:
                op = 1
                if min_states == max_states:
                    prop_size = cur_size
                elif cur_size <= min_states:
                    prop_size = cur_size + 1
                elif cur_size >= max_states:
                    prop_size = cur_size - 1
                elif _uniform(rng, i) < 0.5:
                    prop_size = cur_size + 1
                else:
                    prop_size = cur_size - 1
                prop_aw[:, :] = 0.0
                prop_tw[:, :, :] = 0.0
                for m in range(prop_size):
                    for a in range(n_a):
                        prop_aw[m, a] = jump_low + (jump_high - jump_low) * _uniform(rng, i)
                    for o in range(n_o):
                        for n in range(prop_size):
                            prop_tw[m, o, n] = jump_low + (jump_high - jump_low) * _uniform(rng, i)
            elif u < p_clone + p_jump + p_gaps:
                op = 2
                prop_aw[:, :] = cur_aw
                prop_tw[:, :, :] = cur_tw
                _policy_tables(cur_aw, cur_tw, cur_size, tau, prob_a, cum_a, prob_c, cum_c)
                g_a[:, :] = 0.0
                g_c[:, :, :] = 0.0
                for _e in range(episodes):
                    _g, k, _d = _episode_grad(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma,
                                              prob_a, cum_a, prob_c, cum_c, cur_size, 0, tau, max_steps,
                                              rng, i, g_a, g_c, buf_m, buf_a, buf_o, buf_r)
                    steps += k
                    if per_episode:  # eq. 4.16-4.17 after this episode, then the next runs the new weights
                        _add_scaled(prop_aw, prop_tw, g_a, g_c, cur_size, step_size)
                        g_a[:, :] = 0.0
                        g_c[:, :, :] = 0.0
                        _policy_tables(prop_aw, prop_tw, cur_size, tau, prob_a, cum_a, prob_c, cum_c)
                _add_scaled(prop_aw, prop_tw, g_a, g_c, cur_size, 0.0 if per_episode else step_size / episodes)
            else:
                op = 3
                prop_aw[:, :] = cur_aw
                prop_tw[:, :, :] = cur_tw
                if _uniform(rng, i) < 0.5:
                    idx = int(_uniform(rng, i) * (cur_size * n_a))
                    if idx >= cur_size * n_a:
                        idx = cur_size * n_a - 1
                    m = idx // n_a
                    a = idx % n_a
                    v = prop_aw[m, a]
                    prop_aw[m, a] = 0.5 * v + v * _uniform(rng, i)
                else:
                    total = cur_size * n_o * cur_size
                    idx = int(_uniform(rng, i) * total)
                    if idx >= total:
                        idx = total - 1
                    m = idx // (n_o * cur_size)
                    rest = idx % (n_o * cur_size)
                    o = rest // cur_size
                    n = rest % cur_size
                    v = prop_tw[m, o, n]
                    prop_tw[m, o, n] = 0.5 * v + v * _uniform(rng, i)
            _policy_tables(prop_aw, prop_tw, prop_size, tau, prob_a, cum_a, prob_c, cum_c)
            q, k = _estimate(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma, cum_a, cum_c, 0,
                             episodes, max_steps, rng, i)
            steps += k
            op_tries[i, op] += 1
            if reestimate:
                cur_q, k = _estimate(start, nxt, obs, cum, rew, alias_p, alias_k, terminal, b0_cum, n_s, gamma, cur_cum_a,
                                     cur_cum_c, 0, episodes, max_steps, rng, i)
                steps += k
            d = q - cur_q
            accept = d >= 0.0
            if not accept:
                if rule == 1:  # metropolis
                    prob = math.exp(d / temp)
                elif rule == 2:  # as printed
                    prob = math.exp(d) / temp
                else:  # as the text describes
                    prob = temp / (-d)
                accept = _uniform(rng, i) < prob
            if accept:
                n_acc += 1
                op_accepts[i, op] += 1
                cur_q = q
                cur_size = prop_size
                cur_aw[:, :] = prop_aw
                cur_tw[:, :, :] = prop_tw
                if reestimate:
                    cur_cum_a[:, :] = cum_a
                    cur_cum_c[:, :, :] = cum_c
        out_aw[i] = cur_aw
        out_tw[i] = cur_tw
        out_sizes[i] = cur_size
        out_q[i] = cur_q
        accepted[i] = n_acc
        env_steps[i] = steps


# --------------------------------------------------------------------------- the general path
def _iteration_general(env, discount, pop_aw, pop_tw, pop_sizes, pop_q, clone_cdf, temp, config: AnnealingConfig, tau,
                       first, last, rng, out_aw, out_tw, out_sizes, out_q, accepted, env_steps, op_tries, op_accepts):
    """:func:`_iteration` for an environment without a tabular model: the same chains and
    operators, in Python, with every estimate and GAPS gradient from :func:`rollout_env`. Each
    chain's operator draws come from a numpy generator and its rollouts from a torch generator,
    both seeded from chain ``i``'s stream state ``rng[i]``."""
    n_pop = pop_sizes.shape[0]
    n_a, n_o = pop_aw.shape[2], pop_tw.shape[2]
    n_max = pop_aw.shape[1]
    p_clone, p_jump, p_gaps = config.cloning, config.jumping, config.gaps
    rule = ACCEPTANCE.index(config.acceptance)

    def member(aw, tw, size):
        return FSCPopulation(torch.from_numpy(aw[None].copy()), torch.from_numpy(tw[None].copy()), [size], tau)

    for i in range(first, last):
        draws = np.random.default_rng(int(rng[i]))
        gen = torch.Generator().manual_seed(int(draws.integers(0, 2**62)))

        def estimate(aw, tw, size):
            res = rollout_env(env, member(aw, tw, size), config.episodes, gen, config.max_steps, discount=discount)
            return float(res.returns.mean()), res.env_steps

        cur_aw, cur_tw = pop_aw[i].copy(), pop_tw[i].copy()
        cur_size, cur_q = int(pop_sizes[i]), float(pop_q[i])
        steps = n_acc = 0
        for _j in range(config.proposals):
            u = draws.random()
            prop_size = cur_size
            if u < p_clone:
                op = 0
                k = min(int(np.searchsorted(clone_cdf, draws.random(), side="right")), n_pop - 1)
                prop_size = int(pop_sizes[k])
                prop_aw, prop_tw = pop_aw[k].copy(), pop_tw[k].copy()
            elif u < p_clone + p_jump:
                op = 1
                lo, hi = config.min_states, config.max_states
                if lo == hi:
                    prop_size = cur_size
                elif cur_size <= lo:
                    prop_size = cur_size + 1
                elif cur_size >= hi:
                    prop_size = cur_size - 1
                else:
                    prop_size = cur_size + (1 if draws.random() < 0.5 else -1)
                prop_aw, prop_tw = np.zeros((n_max, n_a)), np.zeros((n_max, n_o, n_max))
                span = config.jump_high - config.jump_low
                prop_aw[:prop_size] = config.jump_low + span * draws.random((prop_size, n_a))
                prop_tw[:prop_size, :, :prop_size] = config.jump_low + span * draws.random((prop_size, n_o, prop_size))
            elif u < p_clone + p_jump + p_gaps:
                op = 2
                prop_aw, prop_tw = cur_aw.copy(), cur_tw.copy()
                rounds = config.episodes if config.gaps_update == "episode" else 1
                per_round = 1 if config.gaps_update == "episode" else config.episodes
                for _r in range(rounds):
                    res = rollout_env(env, member(prop_aw, prop_tw, cur_size), per_round, gen, config.max_steps,
                                      gradient=True, discount=discount)
                    steps += res.env_steps
                    prop_aw[:cur_size] += config.gaps_step_size * res.action_gradient[0, :cur_size].numpy()
                    prop_tw[:cur_size, :, :cur_size] += (config.gaps_step_size
                                                         * res.transition_gradient[0, :cur_size, :, :cur_size].numpy())
            else:
                op = 3
                prop_aw, prop_tw = cur_aw.copy(), cur_tw.copy()
                if draws.random() < 0.5:
                    idx = min(int(draws.random() * cur_size * n_a), cur_size * n_a - 1)
                    m, a = divmod(idx, n_a)
                    v = prop_aw[m, a]
                    prop_aw[m, a] = 0.5 * v + v * draws.random()
                else:
                    total = cur_size * n_o * cur_size
                    idx = min(int(draws.random() * total), total - 1)
                    m, rest = divmod(idx, n_o * cur_size)
                    o, n = divmod(rest, cur_size)
                    v = prop_tw[m, o, n]
                    prop_tw[m, o, n] = 0.5 * v + v * draws.random()
            q, k_steps = estimate(prop_aw, prop_tw, prop_size)
            steps += k_steps
            op_tries[i, op] += 1
            if config.reestimate:
                cur_q, k_steps = estimate(cur_aw, cur_tw, cur_size)
                steps += k_steps
            d = q - cur_q
            accept = d >= 0.0
            if not accept:
                prob = (math.exp(d / temp) if rule == 1 else math.exp(d) / temp if rule == 2 else temp / (-d))
                accept = draws.random() < prob
            if accept:
                n_acc += 1
                op_accepts[i, op] += 1
                cur_q, cur_size, cur_aw, cur_tw = q, prop_size, prop_aw, prop_tw
        out_aw[i], out_tw[i], out_sizes[i], out_q[i] = cur_aw, cur_tw, cur_size, cur_q
        accepted[i] = n_acc
        env_steps[i] = steps


# --------------------------------------------------------------------------- the driver
def _initial_population(config: AnnealingConfig, n_a: int, n_o: int) -> FSCPopulation:
    return FSCPopulation.uniform(config.population, config.initial_states, config.max_states, n_a, n_o,
                                 value=config.initial_weight, tau=config.tau, dtype=torch.float64)


def _resumable(config: dict) -> dict:
    """The config fields a resumed run must share with its checkpoint (all but max_iterations)."""
    return {k: v for k, v in config.items() if k != "max_iterations"}


def _save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` (tensors, numbers, strings, lists and dicts only: what
    :func:`_load_checkpoint` reads back with ``weights_only=True``) atomically."""
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


#: The fields every checkpoint has had; later fields (config entries) take their defaults.
_CHECKPOINT_FIELDS = ("config", "population", "estimated_returns", "generator", "history", "env_steps",
                      "seconds", "iteration", "temperature", "stopped")


def _load_checkpoint(path: Path) -> dict:
    """Read a checkpoint without running code from it: ``torch.load(weights_only=True)`` unpickles
    only tensors and plain containers, so a crafted file cannot execute anything. A truncated,
    corrupt or foreign file is a ``ValueError`` naming the file."""
    import pickle
    import zipfile

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, TypeError,
            AttributeError, ImportError, IndexError, KeyError, UnicodeDecodeError, MemoryError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        if isinstance(error, pickle.UnpicklingError) and "weights_only" in str(error):
            first = "it holds objects other than tensors and plain data (refused: loading them could run code)"
        raise ValueError(f"cannot read checkpoint {path}: not an ignota annealing checkpoint, or truncated or "
                         f"corrupt ({first[:200]}); remove it or pass another --checkpoint") from None
    missing = [k for k in _CHECKPOINT_FIELDS if not isinstance(state, dict) or k not in state]
    if missing:
        raise ValueError(f"cannot read checkpoint {path}: not an ignota annealing checkpoint (missing "
                         f"{', '.join(missing)}); remove it or pass another --checkpoint")
    if not isinstance(state["config"], dict) or not isinstance(state["population"], dict):
        raise ValueError(f"cannot read checkpoint {path}: its config or population is not a mapping")
    return state


def population_annealing(world: TabularPOMDP | WorldTables | gymnasium.Env | gymnasium.vector.VectorEnv, config: AnnealingConfig | None = None, generator: torch.Generator | None = None,
                         *, checkpoint: str | os.PathLike | None = None, resume: bool = True,
                         progress: bool | None = None, initial_population: FSCPopulation | None = None,
                         in_place: bool = False, engine: str = "auto", discount: float | None = None) -> AnnealingResult:
    """Run population simulated annealing (Algorithm 5.1) on ``world``.

    Parameters
    ----------
    world : TabularPOMDP, WorldTables, or a gymnasium environment with ``Discrete`` spaces
        (single or vector; searched through the general rollout path unless it exposes its
        tabular model, see :func:`ignota.policies.rollout.rollout`). Episodes end at terminal
        states or after ``config.max_steps`` steps.
    config : AnnealingConfig (the thesis' defaults)
    generator : torch.Generator (required: same seed, same run)
    checkpoint : path of a checkpoint written after every iteration; with ``resume`` a run
        continues from it when it exists (its config must match)
    progress : log one line per iteration (temperature, acceptance rate, best and mean
        estimated return) at INFO level on the ``ignota.policies.annealing`` logger, and show a
        tqdm bar when stderr is a terminal; default: when stderr is a terminal
    initial_population : start from these controllers instead of the thesis' initial one
    in_place : with ``initial_population``, write the population into that module's parameters
        and buffers after every iteration (same tensors, dtype and device; an optimiser or a
        caller holding them sees the search) and return it as ``result.population``
    engine : ``"auto"``, ``"fast"`` (the compiled kernel) or ``"general"`` (Python chains over
        :func:`ignota.policies.rollout.rollout_env`; environments only)
    discount : the general path's ``gamma`` (default: the environment's model's, else 1)
    """
    config = (config or AnnealingConfig()).validate()
    if generator is None:
        raise TypeError("population_annealing needs an explicit torch.Generator (pass generator=...)")
    if in_place and initial_population is None:
        raise ValueError("in_place=True needs the initial_population module to update")
    tables = _as_world(world, engine)
    general = not isinstance(tables, WorldTables)
    if general:
        n_a, n_o = world_sizes(tables)
    else:
        n_a, n_o = tables.num_actions, tables.num_observations
        if _is_env(world):
            cap = _env_step_limit(world)
            if cap is not None and cap < config.max_steps:
                config = dataclasses.replace(config, max_steps=cap)
    ckpt = Path(checkpoint) if checkpoint is not None else None
    history: list[dict] = []
    env_steps_total = 0
    seconds_before = 0.0
    iteration = 0
    temperature = config.initial_temperature
    stopped = None
    if ckpt is not None and resume and ckpt.exists():
        state = _load_checkpoint(ckpt)
        # fields added after a checkpoint was written take their defaults
        saved = {**dataclasses.asdict(AnnealingConfig()), **state["config"]}
        if _resumable(saved) != _resumable(dataclasses.asdict(config)):
            raise ValueError(f"checkpoint {ckpt} was written with a different config; remove it or pass resume=False")
        pop = FSCPopulation.from_state_dict(state["population"])
        q = np.asarray(state["estimated_returns"], dtype=np.float64)
        generator.set_state(state["generator"])
        history, env_steps_total = state["history"], int(state["env_steps"])
        seconds_before, iteration = float(state["seconds"]), int(state["iteration"])
        temperature, stopped = float(state["temperature"]), state["stopped"]
        if stopped == "max_iterations":
            stopped = None  # the loop below re-checks the (possibly larger) limit
    else:
        pop = initial_population.clone() if initial_population is not None else _initial_population(config, n_a, n_o)
        if bool((pop.initial_states != 0).any()):
            raise ValueError("initial_population: the annealing kernel starts every controller in internal state 0; "
                             f"got initial_states {pop.initial_states.tolist()}")
        if pop.population != config.population or pop.max_states != config.max_states:
            raise ValueError(f"initial_population has {pop.population} members of capacity {pop.max_states}, "
                             f"config expects {config.population} and {config.max_states}")
        res = rollout(tables, pop, config.episodes, generator, max_steps=config.max_steps, discount=discount)
        q = res.mean_returns(pop.population).numpy().astype(np.float64)
        env_steps_total += res.env_steps
    aw, tw, sizes, _m0 = policy_arrays(pop)
    tau = pop.tau
    if progress is None:
        progress = os.isatty(2)
    bar = None
    if progress and os.isatty(2):
        from tqdm import tqdm
        bar = tqdm(total=config.schedule_length() if config.max_iterations is None else config.max_iterations,
                   initial=iteration, desc="annealing", unit="it", leave=False)
    t_start = time.perf_counter()
    if not general:
        w = (tables.start, tables.next_state, tables.obs, tables.cum, tables.reward, tables.alias_prob,
             tables.alias_index, tables.terminal, tables.b0_cum, tables.num_states, tables.discount)
    while stopped is None:
        if temperature <= config.final_temperature:
            stopped = "schedule"
            break
        if config.max_iterations is not None and iteration >= config.max_iterations:
            stopped = "max_iterations"
            break
        t0 = time.perf_counter()
        n_pop = config.population
        clone_cdf = np.cumsum(cloning_weights(q))
        clone_cdf[-1] = 1.0
        rng = seed_streams(generator, n_pop)
        out_aw, out_tw = np.empty_like(aw), np.empty_like(tw)
        out_sizes = np.empty_like(sizes)
        out_q = np.empty_like(q)
        accepted = np.zeros(n_pop, dtype=np.int64)
        steps = np.zeros(n_pop, dtype=np.int64)
        op_tries = np.zeros((n_pop, 4), dtype=np.int64)
        op_accepts = np.zeros((n_pop, 4), dtype=np.int64)
        def run(pop_aw, pop_tw, pop_sizes, pop_q, cdf, first, last):
            if general:
                _iteration_general(tables, discount, pop_aw, pop_tw, pop_sizes, pop_q, cdf, temperature, config, tau,
                                   first, last, rng, out_aw, out_tw, out_sizes, out_q, accepted, steps, op_tries,
                                   op_accepts)
                return
            _iteration(*w, pop_aw, pop_tw, pop_sizes, pop_q, cdf, temperature, config.proposals, config.episodes,
                       config.max_steps, config.cloning, config.jumping, config.gaps, config.min_states,
                       config.max_states, tau, config.gaps_step_size, config.jump_low, config.jump_high,
                       ACCEPTANCE.index(config.acceptance), config.gaps_update == "episode", config.reestimate,
                       first, last, rng, out_aw, out_tw,
                       out_sizes, out_q, accepted, steps, op_tries, op_accepts)

        if config.cloning_source == "current":
            # one member at a time; a member's new state is visible to the members after it
            live_aw, live_tw, live_sizes, live_q = aw.copy(), tw.copy(), sizes.copy(), q.copy()
            for i in range(n_pop):
                cdf = np.cumsum(cloning_weights(live_q))
                cdf[-1] = 1.0
                run(live_aw, live_tw, live_sizes, live_q, cdf, i, i + 1)
                live_aw[i], live_tw[i], live_sizes[i], live_q[i] = out_aw[i], out_tw[i], out_sizes[i], out_q[i]
        else:
            run(aw, tw, sizes, q, clone_cdf, 0, n_pop)
        aw, tw, sizes, q = out_aw, out_tw, out_sizes, out_q
        env_steps_total += int(steps.sum())
        iteration += 1
        n_accepted = int(accepted.sum())
        row = {
            "iteration": iteration,
            "temperature": temperature,
            "acceptance_rate": n_accepted / float(n_pop * config.proposals),
            "best_estimated_return": float(q.max()),
            "mean_estimated_return": float(q.mean()),
            "sizes": sizes.tolist(),
            "env_steps": int(steps.sum()),
            "seconds": time.perf_counter() - t0,
            "operator_tries": dict(zip(OPERATORS, op_tries.sum(0).tolist())),
            "operator_accepts": dict(zip(OPERATORS, op_accepts.sum(0).tolist())),
        }
        history.append(row)
        if progress:
            log.info("iteration %d  temp %.4g  accepted %.3f  best %.3f  mean %.3f  sizes %s", iteration,
                     temperature, row["acceptance_rate"], row["best_estimated_return"],
                     row["mean_estimated_return"], row["sizes"])
        if bar is not None:
            bar.update(1)
            bar.set_postfix(temp=f"{temperature:.3g}", acc=f"{row['acceptance_rate']:.3f}",
                            best=f"{row['best_estimated_return']:.2f}", mean=f"{row['mean_estimated_return']:.2f}")
        if n_accepted == 0:
            stopped = "nothing accepted"
        else:
            temperature *= config.cooling
        if in_place:
            initial_population.assign_(FSCPopulation(torch.from_numpy(aw), torch.from_numpy(tw), torch.from_numpy(sizes), tau))
        if ckpt is not None:
            population = FSCPopulation(torch.from_numpy(aw), torch.from_numpy(tw), torch.from_numpy(sizes), tau)
            _save_checkpoint(ckpt, {
                "config": dataclasses.asdict(config), "population": population.state_dict(),
                "estimated_returns": q.tolist(), "generator": generator.get_state(), "history": history,
                "env_steps": env_steps_total, "seconds": seconds_before + time.perf_counter() - t_start,
                "iteration": iteration, "temperature": temperature, "stopped": stopped,
            })
    if bar is not None:
        bar.close()
    population = FSCPopulation(torch.from_numpy(aw.copy()), torch.from_numpy(tw.copy()), torch.from_numpy(sizes.copy()), tau,
                               requires_grad=False)
    if in_place:
        population = initial_population.assign_(population)
    return AnnealingResult(population, torch.from_numpy(q.copy()), history, env_steps_total,
                           seconds_before + time.perf_counter() - t_start, iteration, stopped, config)
