"""Write a :class:`~ignota.models.pomdp.TabularPOMDP` as POMDPX (the XML format of APPL / SARSOP's
``pomdpsol``, ``pomdpsim`` and ``pomdpeval``; version 0.1 of Ong et al.'s "POMDPX File Format").

The model becomes one unobserved state variable (``state_0`` before a step, ``state_1`` after),
one observation variable ``obs``, one action variable ``action`` and one reward variable
``reward``, each table written in full for each action (``Instance`` ``a - -`` with a
``ProbTable`` in row-major order, the variable itself varying fastest):

- ``InitialStateBelief``: ``P(state_0)``, the initial belief;
- ``StateTransitionFunction``: ``P(state_1 | action, state_0)``, ``transition[a, s, s']``;
- ``ObsFunction``: ``P(obs | action, state_1)``, ``observation[a, s', o]``;
- ``RewardFunction``: ``R`` with the parents it depends on (``action state_0``, plus
  ``state_1`` and/or ``obs`` when the reward depends on them).

Numbers are written with ``repr`` (17 significant digits), so a reader gets the tensors back bit
for bit. Names are the model's where they are XML tokens a POMDPX reader accepts (a letter, then
letters, digits, ``_``, ``.`` or ``-``; unique within the variable), else ``s0 s1 ...``,
``a0 ...``, ``o0 ...``. Like the ``.POMDP`` format, POMDPX cannot say that a state ends an episode
nor that the first observation is drawn from ``initial_observation``: such a model raises
``ValueError`` unless ``allow_lossy=True``, which writes it without them (terminal states become
ordinary states with the rows they have; an XML comment names what was dropped).
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Any
from typing import Sequence
from xml.sax.saxutils import escape

import numpy as np
import torch

from ignota.models.atomic import write_text_atomic
from ignota.models.pomdp import TabularPOMDP
from ignota.models.pomdp_file import dense_for_writing, inexpressible_parts

__all__ = ["format_pomdpx", "write_pomdpx", "pomdpx_names"]

_TOKEN = re.compile(r"[A-Za-z][A-Za-z0-9_.\-]*\Z")


def pomdpx_names(names: Sequence[str], prefix: str) -> list[str]:
    """``names`` when every one is a valid, unique POMDPX value token, else ``prefix0, prefix1, ...``."""
    names = [str(n) for n in names]
    if all(_TOKEN.match(n) for n in names) and len(set(names)) == len(names):
        return names
    return [f"{prefix}{i}" for i in range(len(names))]


def _num(x: float) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"POMDPX cannot hold the non-finite number {x}")
    return repr(x)


def _table(values: np.ndarray) -> str:
    return " ".join(_num(v) for v in np.asarray(values, dtype=np.float64).reshape(-1))


def format_pomdpx(pomdp: TabularPOMDP, *, allow_lossy: bool = False, description: str | None = None) -> str:
    """The text of a POMDPX file describing ``pomdp`` (see the module docstring)."""
    cpu = dense_for_writing(pomdp.to("cpu", torch.float64))  # (a sparse model: dense tables)
    S, A, O = pomdp.num_states, pomdp.num_actions, pomdp.num_observations
    lost = inexpressible_parts(cpu, "POMDPX", allow_lossy, by_name=False)
    states = pomdpx_names(pomdp.state_names, "s")
    actions = pomdpx_names(pomdp.action_names, "a")
    observations = pomdpx_names(pomdp.observation_names, "o")
    text = description if description is not None else f"{pomdp.name}: written by ignota"
    out = ["<?xml version='1.0' encoding='UTF-8'?>",
           "<pomdpx version='0.1' id='ignota' xmlns:xsi='http://www.w3.org/2001/XMLSchema-instance' "
           "xsi:noNamespaceSchemaLocation='pomdpx.xsd'>"]
    for item in lost:
        out.append(f"<!-- not expressible in POMDPX and dropped: {escape(item).replace('--', '- -')} -->")
    out += [f"<Description>{escape(text)}</Description>",
            f"<Discount>{_num(pomdp.discount)}</Discount>",
            "<Variable>",
            "<StateVar vnamePrev='state_0' vnameCurr='state_1' fullyObs='false'>",
            f"<ValueEnum>{' '.join(states)}</ValueEnum>",
            "</StateVar>",
            "<ObsVar vname='obs'>",
            f"<ValueEnum>{' '.join(observations)}</ValueEnum>",
            "</ObsVar>",
            "<ActionVar vname='action'>",
            f"<ValueEnum>{' '.join(actions)}</ValueEnum>",
            "</ActionVar>",
            "<RewardVar vname='reward'/>",
            "</Variable>",
            "<InitialStateBelief>",
            "<CondProb>",
            "<Var>state_0</Var>",
            "<Parent>null</Parent>",
            "<Parameter type='TBL'>",
            f"<Entry><Instance>-</Instance><ProbTable>{_table(cpu.initial_belief.numpy())}</ProbTable></Entry>",
            "</Parameter>",
            "</CondProb>",
            "</InitialStateBelief>"]

    def cond_prob(section: str, var: str, parent: str, table: np.ndarray) -> None:
        out.extend([f"<{section}>", "<CondProb>", f"<Var>{var}</Var>", f"<Parent>{parent}</Parent>",
                    "<Parameter type='TBL'>"])
        for a in range(A):
            out.append(f"<Entry><Instance>{actions[a]} - -</Instance><ProbTable>{_table(table[a])}</ProbTable></Entry>")
        out.extend(["</Parameter>", "</CondProb>", f"</{section}>"])

    cond_prob("StateTransitionFunction", "state_1", "action state_0", cpu.transition.numpy())
    cond_prob("ObsFunction", "obs", "action state_1", cpu.observation.numpy())

    r = cpu.reward.numpy()
    r = np.broadcast_to(r, (A, S) + r.shape[2:])
    parents, keep = ["action", "state_0"], [0, 1]
    if r.shape[2] != 1:
        parents.append("state_1")
        keep.append(2)
    if r.shape[3] != 1:
        parents.append("obs")
        keep.append(3)
    squeeze = tuple(i for i in (2, 3) if i not in keep)
    table = r.squeeze(axis=squeeze) if squeeze else r
    dashes = " ".join("-" for _ in parents[1:])
    out.extend(["<RewardFunction>", "<Func>", "<Var>reward</Var>", f"<Parent>{' '.join(parents)}</Parent>",
                "<Parameter type='TBL'>"])
    for a in range(A):
        out.append(f"<Entry><Instance>{actions[a]} {dashes}</Instance><ValueTable>{_table(table[a])}</ValueTable></Entry>")
    out.extend(["</Parameter>", "</Func>", "</RewardFunction>", "</pomdpx>", ""])
    return "\n".join(out)


def write_pomdpx(pomdp: TabularPOMDP, path: str | os.PathLike, **options: Any) -> Path:
    """Write :func:`format_pomdpx` of ``pomdp`` to ``path`` atomically; returns the path."""
    return write_text_atomic(path, format_pomdpx(pomdp, **options))
