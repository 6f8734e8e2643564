"""The conjugate structure of a Bayesian POMDP, read from a trace of the user's Pyro model.

VBEM (thesis 6.3.3) needs, for every row of every table of the POMDP, which Dirichlet row it is
(several table rows may share one: tied rows) or that it is a constant (a fixed row). Pyro's
guides read a model's sample sites from a trace (``AutoGuide._setup_prototype``); we do the same
and then find the rows by probing: the model is run twice with its Dirichlet sites conditioned on
random draws, and each table row handed to the episode likelihood
(:func:`~ignota.models.action_hmm.episode_likelihood`) is matched, value for value, to a row of
a site (in both runs), or found equal in both runs (a constant). Anything else (a row that is a
transformation or a mixture of site values, a latent site that is not a Dirichlet, a
concentration that depends on another latent site) is outside the conjugate family, and
:func:`read_structure` raises :class:`NonConjugateError` naming the site or the row; such a
model still runs under SVI and NUTS.

Rows are numbered in row-major order of a table's rows (``transition[a, s]`` is row
``a * S + s``) and of a site's batch of rows (a site of shape ``(n, K)`` has rows 0..n-1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import Tensor

from ignota.models.bayes_pomdp import TABLES, EpisodeBatch, ExpectedCounts, POMDPParameters

__all__ = ["NonConjugateError", "DirichletSite", "TableRows", "ConjugateStructure", "read_structure"]


class NonConjugateError(ValueError):
    """The model is outside what VBEM's closed-form updates handle (the message names the site or row)."""


@dataclass(frozen=True)
class DirichletSite:
    """One latent Dirichlet site: its name, its value's shape, and its prior concentrations as
    rows, shape ``(R, K)``."""

    name: str
    shape: torch.Size
    prior: Tensor

    @property
    def num_rows(self) -> int:
        return self.prior.shape[0]


@dataclass(frozen=True)
class TableRows:
    """Where each row of one table comes from: ``site[r]`` the index into the structure's
    sites (-1 for a constant row), ``row[r]`` the row of that site, ``constant`` ``(R, K)`` the
    values of the constant rows (anything elsewhere), ``shape`` the table's shape."""

    site: Tensor
    row: Tensor
    constant: Tensor
    shape: torch.Size


@dataclass(frozen=True)
class ConjugateStructure:
    """What VBEM needs from a model (see the module docstring)."""

    sites: tuple[DirichletSite, ...]
    tables: dict[str, TableRows]
    tied: bool
    batch: EpisodeBatch
    reward_symbols: Tensor | None
    likelihood_site: str

    def site(self, name: str) -> DirichletSite:
        for s in self.sites:
            if s.name == name:
                return s
        raise KeyError(name)

    def parameters(self, rows: dict[str, Tensor]) -> POMDPParameters:
        """The tables with each learned row taken from ``rows[site]`` (``(R, K)`` per site, e.g.
        exp E_q[ln theta] for the VBE step or the posterior mean) and the constant rows in place."""
        out = {}
        for k, t in self.tables.items():
            vals = t.constant.clone()
            for i, s in enumerate(self.sites):
                m = t.site == i
                if bool(m.any()):
                    vals[m] = rows[s.name].to(vals.dtype)[t.row[m]]
            out[k] = vals.reshape(t.shape)
        return POMDPParameters(**out)

    def site_counts(self, counts: ExpectedCounts) -> dict[str, Tensor]:
        """Expected counts per site row ``(R, K)``: the counts of every table row the site row
        feeds, summed (tied rows add)."""
        out = {s.name: torch.zeros_like(s.prior) for s in self.sites}
        for k, t in self.tables.items():
            c = getattr(counts, k)
            if c is None:
                continue
            c = c.reshape(-1, c.shape[-1])
            for i, s in enumerate(self.sites):
                m = t.site == i
                if bool(m.any()):
                    out[s.name].index_add_(0, t.row[m], c[m].to(out[s.name].dtype))
        return out

    def unused_sites(self) -> list[str]:
        used = set()
        for t in self.tables.values():
            used |= set(t.site[t.site >= 0].tolist())
        return [s.name for i, s in enumerate(self.sites) if i not in used]


def _unwrap(fn):
    while True:
        if hasattr(fn, "base_dist"):
            fn = fn.base_dist
        else:
            return fn


def _trace(model, args, kwargs, data=None):
    from pyro import poutine

    m = poutine.condition(model, data=data) if data else model
    with torch.random.fork_rng():  # the structure probe leaves the global RNG as it was
        return poutine.trace(m).get_trace(*args, **kwargs)


def read_structure(
    model: Callable[..., object], *args: Any, generator: torch.Generator | None = None, **kwargs: Any
) -> ConjugateStructure:
    """Trace ``model(*args, **kwargs)`` and read its conjugate structure.

    The model must score its data with one observed site whose distribution is
    :func:`~ignota.models.action_hmm.episode_likelihood` (as
    :func:`~ignota.models.bayes_pomdp.bayes_pomdp_model` with ``hidden="collapsed"`` does), and
    have Dirichlet latent sites (any shape, ``to_event`` over all their dimensions) with
    constant concentrations. ``generator`` draws the probes (default: a fixed seed).

    Raises
    ------
    NonConjugateError naming the offending site or table row.
    """
    import pyro.distributions as dist
    from pyro.poutine.util import site_is_subsample

    from ignota.models.bayes_pomdp import _dirichlet

    g = generator if generator is not None else torch.Generator().manual_seed(0)
    tr = _trace(model, args, kwargs)
    sites, lik_name = [], None
    for name, node in tr.nodes.items():
        if node["type"] != "sample" or site_is_subsample(node):
            continue
        fn = _unwrap(node["fn"])
        if node["is_observed"]:
            if getattr(fn, "is_episode_likelihood", False):
                if lik_name is not None:
                    raise NonConjugateError(f"VBEM reads one episode-likelihood site; the model has two: "
                                            f"{lik_name!r} and {name!r}")
                lik_name = name
                continue
            raise NonConjugateError(f"observed site {name!r} ({type(fn).__name__}) is not an episode likelihood: VBEM "
                                    "reads data that enter through ignota.models.action_hmm.episode_likelihood "
                                    "(use SVI or NUTS for other likelihoods)")
        if node["infer"].get("enumerate"):
            raise NonConjugateError(f"site {name!r} is an enumerated hidden state: VBEM runs its own forward-backward "
                                    "on the collapsed model (bayes_pomdp_model(..., hidden='collapsed'))")
        if not isinstance(fn, dist.Dirichlet):
            raise NonConjugateError(f"latent site {name!r} is {type(fn).__name__}, not a Dirichlet: VBEM's closed-form "
                                    "updates need Dirichlet sites conjugate to the counts; use SVI or NUTS for this model")
        value = node["value"]
        conc = fn.concentration.expand(value.shape)
        if conc.requires_grad:
            raise NonConjugateError(f"the concentration of site {name!r} depends on a parameter or another latent site: "
                                    "VBEM needs fixed prior concentrations")
        sites.append(DirichletSite(name, value.shape, conc.detach().reshape(-1, value.shape[-1]).clone()))
    if lik_name is None:
        raise NonConjugateError("the model has no episode-likelihood site (an observed site with "
                                "ignota.models.action_hmm.episode_likelihood): nothing for VBEM's forward-backward")

    probes, tables = [], []
    for _ in range(2):
        data = {s.name: _dirichlet(s.prior, g).reshape(s.shape) for s in sites}
        t = _trace(model, args, kwargs, data)
        for s in sites:
            c = _unwrap(t.nodes[s.name]["fn"]).concentration.expand(s.shape).reshape(-1, s.shape[-1])
            if not torch.equal(c, s.prior):
                raise NonConjugateError(f"the concentration of site {s.name!r} changes with the other sites' values: "
                                        "VBEM needs fixed prior concentrations")
        probes.append(data)
        tables.append(_unwrap(t.nodes[lik_name]["fn"]))
    fn = tables[0]
    index = {}
    for i, s in enumerate(sites):
        for r, row in enumerate(probes[0][s.name].reshape(-1, s.shape[-1])):
            index.setdefault((row.shape[-1], row.numpy().tobytes()), (i, r))
    rows = {}
    for k in TABLES:
        if k not in fn.tables:
            continue
        a, b = fn.tables[k].detach(), tables[1].tables[k].detach()
        K = a.shape[-1]
        fa, fb = a.reshape(-1, K), b.reshape(-1, K)
        site = torch.full((fa.shape[0],), -1, dtype=torch.long)
        row = torch.zeros(fa.shape[0], dtype=torch.long)
        for r in range(fa.shape[0]):
            hit = index.get((K, fa[r].numpy().tobytes()))
            if hit is not None:
                i, j = hit
                if torch.equal(fb[r], probes[1][sites[i].name].reshape(-1, K)[j]):
                    site[r], row[r] = i, j
                    continue
            if torch.equal(fa[r], fb[r]):
                continue  # a constant (fixed) row
            raise NonConjugateError(f"row {_row_name(k, a.shape, r)} is neither a row of one Dirichlet site nor "
                                    f"fixed (it depends on {_dependencies(model, args, kwargs, sites, lik_name, k, r, g)}): "
                                    "VBEM's updates need each row to be a Dirichlet row or a constant; use SVI or NUTS")
        rows[k] = TableRows(site, row, fa.clone(), a.shape)
    obs = tr.nodes[lik_name]["value"]
    num_actions = rows["transition"].shape[-3]
    batch = EpisodeBatch(obs, fn.actions, fn.lengths, num_observations=rows["observation"].shape[-1],
                         num_actions=num_actions)
    return ConjugateStructure(tuple(sites), rows, fn.tied, batch, fn.reward_symbols, lik_name)


def _row_name(table: str, shape, r: int) -> str:
    idx = []
    for d in reversed(shape[:-1]):
        idx.append(r % d)
        r //= d
    return f"{table}[{', '.join(str(i) for i in reversed(idx))}]"


def _dependencies(model, args, kwargs, sites, lik_name, table, r, g) -> str:
    """The sites whose values the row depends on (autograd through one more probe)."""
    from ignota.models.bayes_pomdp import _dirichlet

    data = {s.name: _dirichlet(s.prior, g).reshape(s.shape).requires_grad_(True) for s in sites}
    with torch.enable_grad():
        t = _trace(model, args, kwargs, data)
        x = _unwrap(t.nodes[lik_name]["fn"]).tables[table]
        x = x.reshape(-1, x.shape[-1])[r].sum()
        if not x.requires_grad:
            return "something other than the Dirichlet sites"
        grads = torch.autograd.grad(x, list(data.values()), allow_unused=True)
    names = [s.name for s, gr in zip(sites, grads) if gr is not None and bool((gr != 0).any())]
    return "sites " + ", ".join(repr(n) for n in names) if names else "no site"
