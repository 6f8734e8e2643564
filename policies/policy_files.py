"""Policy files: one place that turns a policy specification into an agent.

:func:`load_policy` reads what ``ignota simulate --policy`` (and any script) is given:

- ``random``: uniformly random actions;
- ``pomcp``: online Monte-Carlo tree search in the simulated model
  (:class:`~ignota.policies.pomcp.POMCP`, ``simulations`` per step);
- ``FILE.fsc.json`` (any name whose content is an ignota FSC file, see below): a finite state
  controller, stochastic weights kept (:class:`~ignota.policies.fsc.FSCAgent`);
- ``FILE.pg``: a pomdp-solve policy graph (a deterministic controller);
- ``FILE.alpha``: pomdp-solve alpha vectors, acting greedily on the belief tracked in the
  model (the simulated one, or ``belief_model`` when the policy was computed for another).

**The FSC file format** (written by :func:`write_fsc`, ``ignota anneal --out``): one JSON object

.. code-block:: json

    {"format": "ignota-fsc", "version": 1,
     "num_states": N, "num_actions": A, "num_observations": O,
     "tau": 1.0, "initial_state": 0,
     "action_weights": [[...A numbers...] x N],
     "transition_weights": [[[...N numbers...] x O] x N],
     "metadata": {...}}

``mu_a[m, a] = softmax_a(action_weights[m] / tau)`` and
``mu_c[m, o, m'] = softmax_m'(transition_weights[m][o] / tau)`` (thesis 4.4; see
:mod:`ignota.policies.fsc`). Numbers are written with 17 significant digits, so a file read
back gives the same controller bit for bit. ``metadata`` is free-form (source, seed, values).

**Policy graphs** (``.pg``): one line per node, ``node action next_0 ... next_{O-1}`` (node 0
is ``m_0``; a ``-`` for an impossible observation keeps the node). They are read as an FSC
whose chosen entries have weight 0 and the others ``-PG_WEIGHT_GAP`` (probabilities exactly 0
and 1 in float64).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from ignota.models.atomic import write_text_atomic

from .fsc import FSC, FSCAgent

if TYPE_CHECKING:
    from ignota.models import TabularPOMDP
    from ignota.models.agents import Agent

__all__ = ["write_fsc", "read_fsc", "read_pg", "load_policy"]

FSC_FORMAT = "ignota-fsc"
FSC_VERSION = 1
#: weight difference between a policy graph's chosen entry and the others (exp(-1000) == 0.0)
PG_WEIGHT_GAP = 1000.0
#: what :func:`load_policy` accepts, for error messages and ``--help``
POLICY_FORMS = "'random', 'pomcp', an FSC file (.json, from ignota anneal --out), a policy graph (.pg) or alpha vectors (.alpha)"


# --------------------------------------------------------------------------- FSC files
def write_fsc(fsc: FSC, path: str | os.PathLike, metadata: dict | None = None) -> Path:
    """Write ``fsc`` in the ignota FSC format (atomically); returns the path."""
    with torch.no_grad():
        aw = fsc.action_weights.detach().to("cpu", torch.float64)
        tw = fsc.transition_weights.detach().to("cpu", torch.float64)
    if not (torch.isfinite(aw).all() and torch.isfinite(tw).all()):
        raise ValueError("controller weights must be finite to be written")
    doc = {
        "format": FSC_FORMAT, "version": FSC_VERSION,
        "num_states": fsc.num_states, "num_actions": fsc.num_actions, "num_observations": fsc.num_observations,
        "tau": float(fsc.tau), "initial_state": int(fsc.initial_state),
        "action_weights": aw.tolist(), "transition_weights": tw.tolist(),
        "metadata": dict(metadata or {}),
    }
    return write_text_atomic(path, json.dumps(doc, allow_nan=False) + "\n")


def _fsc_from_doc(doc, path: Path) -> FSC:
    def need(cond, msg):
        if not cond:
            raise ValueError(f"{path}: {msg}")
    need(isinstance(doc, dict) and doc.get("format") == FSC_FORMAT,
         f"not an ignota FSC file (expected a JSON object with \"format\": \"{FSC_FORMAT}\")")
    need(doc.get("version") == FSC_VERSION, f"FSC file version {doc.get('version')!r}, this reader knows {FSC_VERSION}")
    for key in ("num_states", "num_actions", "num_observations", "tau", "action_weights", "transition_weights"):
        need(key in doc, f"missing key {key!r}")
    n, a, o = doc["num_states"], doc["num_actions"], doc["num_observations"]
    need(all(isinstance(x, int) and x >= 1 for x in (n, a, o)),
         f"num_states, num_actions, num_observations must be positive integers, got {n!r}, {a!r}, {o!r}")
    try:
        aw = torch.tensor(doc["action_weights"], dtype=torch.float64)
        tw = torch.tensor(doc["transition_weights"], dtype=torch.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: weights must be nested lists of numbers ({error})") from None
    need(tuple(aw.shape) == (n, a), f"action_weights has shape {tuple(aw.shape)}, expected (N, A) = {(n, a)}")
    need(tuple(tw.shape) == (n, o, n), f"transition_weights has shape {tuple(tw.shape)}, expected (N, O, N) = {(n, o, n)}")
    need(bool(torch.isfinite(aw).all() and torch.isfinite(tw).all()), "weights must be finite")
    tau = doc["tau"]
    need(isinstance(tau, (int, float)) and math.isfinite(tau) and tau > 0, f"tau must be a positive number, got {tau!r}")
    m0 = doc.get("initial_state", 0)
    need(isinstance(m0, int) and 0 <= m0 < n, f"initial_state must be an integer in 0..{n - 1}, got {m0!r}")
    return FSC(aw, tw, float(tau), m0)


def read_fsc(path: str | os.PathLike) -> FSC:
    """Read an ignota FSC file (float64 weights); errors name the file."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}:{error.lineno}: not valid JSON ({error.msg})") from None
    return _fsc_from_doc(doc, path)


# --------------------------------------------------------------------------- policy graphs
def read_pg(path: str | os.PathLike, num_actions: int, num_observations: int) -> FSC:
    """Read a pomdp-solve ``.pg`` policy graph as a deterministic FSC; errors name file and line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    rows: dict[int, tuple[int, list[str], int]] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) != 2 + num_observations:
            raise ValueError(f"{path}:{number}: expected 'node action' and {num_observations} next nodes, "
                             f"got {len(tokens)} fields")
        try:
            node, action = int(tokens[0]), int(tokens[1])
        except ValueError:
            raise ValueError(f"{path}:{number}: node and action must be integers, got {tokens[:2]}") from None
        if not 0 <= action < num_actions:
            raise ValueError(f"{path}:{number}: action {action} outside 0..{num_actions - 1}")
        if node in rows:
            raise ValueError(f"{path}:{number}: node {node} defined twice (first on line {rows[node][2]})")
        rows[node] = (action, tokens[2:], number)
    if not rows:
        raise ValueError(f"{path}: no policy graph nodes")
    n = len(rows)
    if sorted(rows) != list(range(n)):
        raise ValueError(f"{path}: nodes must be numbered 0..{n - 1}, got {sorted(rows)}")
    aw = torch.full((n, num_actions), -PG_WEIGHT_GAP, dtype=torch.float64)
    tw = torch.full((n, num_observations, n), -PG_WEIGHT_GAP, dtype=torch.float64)
    for node, (action, nexts, number) in rows.items():
        aw[node, action] = 0.0
        for o, token in enumerate(nexts):
            if token == "-":
                nxt = node
            else:
                try:
                    nxt = int(token)
                except ValueError:
                    raise ValueError(f"{path}:{number}: next node must be an integer or '-', got {token!r}") from None
                if not 0 <= nxt < n:
                    raise ValueError(f"{path}:{number}: next node {nxt} outside 0..{n - 1}")
            tw[node, o, nxt] = 0.0
    return FSC(aw, tw, 1.0, 0)


# --------------------------------------------------------------------------- specifications
def load_policy(spec: str, pomdp: TabularPOMDP, *, belief_model: TabularPOMDP | None = None,
                generator: torch.Generator | None = None, simulations: int | None = None) -> Agent:
    """The agent a policy specification names (see the module docstring for the forms).

    Parameters
    ----------
    spec : ``"random"`` or a file path (``.pg``, ``.alpha``, or an FSC file)
    pomdp : TabularPOMDP, the simulated model (its action and observation counts are checked)
    belief_model : TabularPOMDP, optional, where an ``.alpha`` policy tracks its belief (default
        ``pomdp``; it must have the same actions and observations)
    generator : torch.Generator, optional, for a controller's draws outside ``sample_episode``
    simulations : int, optional, for ``"pomcp"``: simulations per step (default 1000)

    Raises
    ------
    ValueError
        With one line naming the spec (or file and line) on bad input.
    """
    from ignota.models import BeliefAgent, RandomAgent

    if spec == "random":
        return RandomAgent(pomdp.num_actions)
    if spec == "pomcp":  # online planning in the simulated model (policies/pomcp.py)
        from .pomcp import POMCP

        return POMCP(pomdp, simulations=1000 if simulations is None else simulations)
    path = Path(spec)
    if not path.exists():
        raise ValueError(f"--policy {spec!r}: expected {POLICY_FORMS}; no such file")
    if path.is_dir():
        raise ValueError(f"--policy {spec!r} is a directory, expected {POLICY_FORMS}")
    suffix = path.suffix.lower()
    if suffix == ".alpha":
        model = belief_model if belief_model is not None else pomdp
        if (model.num_actions, model.num_observations) != (pomdp.num_actions, pomdp.num_observations):
            raise ValueError(f"belief model has (A, O) = ({model.num_actions}, {model.num_observations}), "
                             f"the simulated model ({pomdp.num_actions}, {pomdp.num_observations})")
        from .alpha_vectors import read_alpha

        alpha = read_alpha(path, num_states=model.num_states)
        if int(alpha.actions.max()) >= pomdp.num_actions:
            raise ValueError(f"{path}: action {int(alpha.actions.max())} outside 0..{pomdp.num_actions - 1}")
        return BeliefAgent(model, alpha.to(dtype=model.transition.dtype))
    if suffix == ".pg":
        fsc = read_pg(path, pomdp.num_actions, pomdp.num_observations)
    else:
        fsc = read_fsc(path)
    if (fsc.num_actions, fsc.num_observations) != (pomdp.num_actions, pomdp.num_observations):
        raise ValueError(f"{path}: controller has (A, O) = ({fsc.num_actions}, {fsc.num_observations}), "
                         f"the model ({pomdp.num_actions}, {pomdp.num_observations})")
    return FSCAgent(fsc, generator)
