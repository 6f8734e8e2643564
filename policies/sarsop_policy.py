"""SARSOP's ``.policy`` files (APPL's alpha-vector XML), read as alpha vectors and written from them.

The format, as APPL writes it (``AlphaPlanePoolSet::writeToFile``, ``AlphaPlane::write``) and
reads it (``AlphaVectorPolicy::readFromFile``)::

    <?xml version="1.0" encoding="ISO-8859-1"?>
    <Policy version="0.1" type="value" model="tiger" ...>
    <AlphaVector vectorLength="2" numObsValue="1" numVectors="3">
    <Vector action="0" obsValue="0">-81.5975 28.4025 </Vector>
    <SparseVector action="2" obsValue="0"><Entry>0 28.4025</Entry></SparseVector>
    ...
    </AlphaVector> </Policy>

Each ``Vector`` is one alpha vector (``vectorLength`` numbers, one per unobserved state) with the
action that starts its plan; a ``SparseVector`` lists ``index value`` entries, the rest zero.
SARSOP factors a model into observed and unobserved state variables (a MOMDP):
``obsValue`` is the value of the observed part, and ``numObsValue`` how many there are. A model
read from a ``.pomdp`` file or from POMDPX with no fully observed variable has ``numObsValue``
1, and the vectors are over all states, in the file's order; :func:`read_policy` returns those
as :class:`~ignota.policies.alpha_vectors.AlphaVectors`. (For ``numObsValue > 1`` the vectors of
each observed value are kept in :class:`SarsopPolicy`; mapping them onto a flat state space
needs the model's factorisation, which the policy file does not hold.)

Parsing is safe for untrusted files: the file's size is capped, a document type declaration
(and with it any entity definition, the source of "billion laughs" expansion and external
entity reads) is refused before parsing, and every count the file declares (``vectorLength``,
``numObsValue``, ``numVectors``) is checked against what it holds and against the model.

:func:`write_policy` writes alpha vectors in the same format (with 17 significant digits,
where SARSOP writes 6), so ignota's policies (HSVI's lower bound, exact value iteration) can be
given to ``pomdpsim --policy-file`` and ``pomdpeval --policy-file``. :func:`policy_value`
evaluates a policy in ignota exactly over a horizon (the belief tree of the greedy controller,
reachable beliefs merged); :func:`simulated_value` estimates it by simulation.
"""

from __future__ import annotations

import math
import os
import re
import sys
import xml.etree.ElementTree as ET
from xml.parsers import expat
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from ignota.models.atomic import write_text_atomic
from ignota.models.pomdp import TabularPOMDP, sample_episode

from .alpha_vectors import AlphaVectors

__all__ = ["SarsopPolicy", "read_sarsop_policy", "read_policy", "write_policy", "format_policy", "simulated_value",
           "policy_value", "MAX_POLICY_BYTES"]

#: The largest ``.policy`` file read (bytes); pass ``max_bytes`` to read a larger one.
MAX_POLICY_BYTES = 1 << 30

_DTD = re.compile(rb"<!\s*(DOCTYPE|ENTITY)", re.IGNORECASE)


@dataclass(frozen=True)
class SarsopPolicy:
    """The contents of a ``.policy`` file.

    Attributes
    ----------
    vectors : Tensor, shape ``(K, vectorLength)``, float64
    actions : LongTensor, shape ``(K,)``
    observed_values : LongTensor, shape ``(K,)``: each vector's ``obsValue``
    num_observed_values : int, ``numObsValue``
    model : str, the ``model`` attribute of ``Policy`` (the problem's name; may be empty)
    """

    vectors: Tensor
    actions: Tensor
    observed_values: Tensor
    num_observed_values: int
    model: str = ""

    def alpha_vectors(self, observed_value: int = 0) -> AlphaVectors:
        """The vectors of one observed value as :class:`AlphaVectors` (all of them when the model
        has no fully observed variable)."""
        keep = self.observed_values == observed_value
        if not bool(keep.any()):
            raise ValueError(f"the policy has no vector for obsValue {observed_value} "
                             f"(it has {sorted(set(self.observed_values.tolist()))})")
        return AlphaVectors(self.vectors[keep], self.actions[keep])


def _int_attribute(element: ET.Element, name: str, where: str) -> int:
    value = element.get(name)
    if value is None:
        raise ValueError(f"{where}: <{element.tag}> has no {name} attribute")
    try:
        number = int(value.strip())
    except ValueError:
        raise ValueError(f"{where}: <{element.tag}> {name}={value!r} is not an integer") from None
    if number < 0:
        raise ValueError(f"{where}: <{element.tag}> {name}={number} is negative")
    return number


def _floats(text: str | None, where: str) -> list[float]:
    try:
        values = [float(t) for t in (text or "").split()]
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{where}: non-finite number in an alpha vector")
    return values


def _refuse_declarations(data: bytes, path: Path) -> None:
    """A first pass with expat that stops at any document type or entity declaration, whatever the
    file's encoding (the byte scan above only sees ASCII-compatible ones)."""
    parser = expat.ParserCreate()

    def refuse(*_args) -> None:
        raise ValueError(f"{path}: a document type or entity declaration, which a .policy file never has")

    parser.StartDoctypeDeclHandler = refuse
    parser.EntityDeclHandler = refuse
    try:
        parser.Parse(data, True)
    except expat.ExpatError as error:
        raise ValueError(f"{path}: not well-formed XML ({error})") from None


def read_sarsop_policy(path: str | os.PathLike, *, max_bytes: int = MAX_POLICY_BYTES) -> SarsopPolicy:
    """Read a SARSOP ``.policy`` file (see the module docstring). Raises ``ValueError`` naming
    the file (and the vector) for anything malformed or oversized."""
    path = Path(path)
    size = path.stat().st_size
    if size > max_bytes:
        raise ValueError(f"{path}: {size} bytes, more than max_bytes={max_bytes}")
    data = path.read_bytes()
    if _DTD.search(data):
        raise ValueError(f"{path}: a document type or entity declaration, which a .policy file never has "
                         f"(refused: entities can expand without bound or read other files)")
    if data.lstrip()[:1] in (b"#", b"{"):
        raise ValueError(f"{path}: SARSOP's older text policy format (policyType => ...); re-run pomdpsol, which "
                         f"writes the XML format, or convert it")
    _refuse_declarations(data, path)
    try:
        root = ET.fromstring(data)
    except ET.ParseError as error:
        raise ValueError(f"{path}: not well-formed XML ({error})") from None
    if root.tag != "Policy":
        raise ValueError(f"{path}: the root element is <{root.tag}>, expected <Policy>")
    if root.get("type", "value") != "value":
        raise ValueError(f"{path}: policy type {root.get('type')!r}; only type=\"value\" (alpha vectors) is read")
    blocks = root.findall("AlphaVector")
    if len(blocks) != 1:
        raise ValueError(f"{path}: {len(blocks)} <AlphaVector> elements, expected one")
    block = blocks[0]
    length = _int_attribute(block, "vectorLength", str(path))
    num_obs = int(block.get("numObsValue", "1"))
    declared = block.get("numVectors")
    if length < 1 or num_obs < 1:
        raise ValueError(f"{path}: vectorLength={length} and numObsValue={num_obs} must be positive")
    vectors: list[list[float]] = []
    actions: list[int] = []
    observed: list[int] = []
    for k, element in enumerate(block):
        where = f"{path}: vector {k}"
        if element.tag not in ("Vector", "SparseVector"):
            raise ValueError(f"{where}: unexpected <{element.tag}> in <AlphaVector>")
        action = _int_attribute(element, "action", where)
        obs_value = _int_attribute(element, "obsValue", where)
        if obs_value >= num_obs:
            raise ValueError(f"{where}: obsValue={obs_value}, but numObsValue={num_obs}")
        if element.tag == "Vector":
            values = _floats(element.text, where)
            if len(values) != length:
                raise ValueError(f"{where}: {len(values)} numbers, vectorLength={length}")
        else:
            values = [0.0] * length
            for entry in element:
                if entry.tag != "Entry":
                    raise ValueError(f"{where}: unexpected <{entry.tag}> in <SparseVector>")
                parts = (entry.text or "").split()
                if len(parts) != 2:
                    raise ValueError(f"{where}: <Entry> must hold 'index value', got {entry.text!r}")
                try:
                    index = int(parts[0])
                except ValueError:
                    raise ValueError(f"{where}: <Entry> index {parts[0]!r} is not an integer") from None
                if not 0 <= index < length:
                    raise ValueError(f"{where}: <Entry> index {index} outside 0..{length - 1}")
                values[index] = _floats(parts[1], where)[0]
        vectors.append(values)
        actions.append(action)
        observed.append(obs_value)
    if not vectors:
        raise ValueError(f"{path}: no alpha vectors")
    if declared is not None and declared.strip().isdigit() and int(declared) != len(vectors):
        raise ValueError(f"{path}: numVectors={declared}, but the file holds {len(vectors)} vectors")
    return SarsopPolicy(torch.tensor(vectors, dtype=torch.float64), torch.tensor(actions, dtype=torch.long),
                        torch.tensor(observed, dtype=torch.long), num_obs, root.get("model", ""))


def read_policy(path: str | os.PathLike, pomdp: TabularPOMDP | None = None, *,
                max_bytes: int = MAX_POLICY_BYTES) -> AlphaVectors:
    """A ``.policy`` file of a model with no fully observed variable (``numObsValue`` 1) as
    :class:`AlphaVectors`; with ``pomdp``, its vectors' length and actions are checked against it
    (same state and action order as the ``.pomdp``/POMDPX file SARSOP solved)."""
    policy = read_sarsop_policy(path, max_bytes=max_bytes)
    if policy.num_observed_values != 1:
        raise ValueError(f"{path}: numObsValue={policy.num_observed_values} (a model with fully observed state "
                         f"variables); use read_sarsop_policy and map each observed value's vectors yourself")
    alpha = policy.alpha_vectors(0)
    if pomdp is not None:
        if alpha.num_states != pomdp.num_states:
            raise ValueError(f"{path}: vectors of length {alpha.num_states}, but {pomdp.name!r} has "
                             f"{pomdp.num_states} states")
        bad = alpha.actions >= pomdp.num_actions
        if bool(bad.any()):
            raise ValueError(f"{path}: action {int(alpha.actions[bad][0])} in the policy, but {pomdp.name!r} has "
                             f"{pomdp.num_actions} actions")
        alpha = alpha.to(dtype=pomdp.dtype)
    return alpha


def format_policy(alpha: AlphaVectors, model: str = "ignota") -> str:
    """The text of a ``.policy`` file holding ``alpha`` (one observed value, dense vectors)."""
    v = alpha.vectors.detach().to("cpu", torch.float64)
    lines = ['<?xml version="1.0" encoding="ISO-8859-1"?>',
             f'<Policy version="0.1" type="value" model="{_attribute(model)}" '
             'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="policyx.xsd">',
             f'<AlphaVector vectorLength="{alpha.num_states}" numObsValue="1" numVectors="{len(alpha)}">']
    for row, action in zip(v.tolist(), alpha.actions.tolist()):
        lines.append(f'<Vector action="{int(action)}" obsValue="0">' + " ".join(repr(float(x)) for x in row)
                     + " </Vector>")
    lines.append("</AlphaVector> </Policy>")
    return "\n".join(lines) + "\n"


def _attribute(text: str) -> str:
    return (str(text).replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;").replace(">", "&gt;"))


def write_policy(alpha: AlphaVectors, path: str | os.PathLike, model: str = "ignota") -> Path:
    """Write ``alpha`` as a SARSOP ``.policy`` file (atomically); returns the path."""
    return write_text_atomic(path, format_policy(alpha, model))


def simulated_value(pomdp: TabularPOMDP, alpha: AlphaVectors, episodes: int, generator: torch.Generator,
                    max_steps: int = 200) -> tuple[float, float]:
    """Mean discounted return of acting greedily on ``alpha`` (the action of the maximising vector
    at the tracked belief), over ``episodes`` simulated episodes of at most ``max_steps`` steps,
    and its standard error. (The greedy controller of a lower bound built by point-based backups
    earns at least ``alpha.values(b0)`` in expectation, up to the truncation at ``max_steps``.)"""
    from ignota.models.agents import BeliefAgent

    if episodes < 2:
        raise ValueError(f"simulated_value needs at least 2 episodes, got {episodes}")
    agent = BeliefAgent(pomdp, alpha.action)
    returns = torch.tensor([sample_episode(pomdp, agent, generator, max_steps=max_steps).discounted_return(
        pomdp.discount) for _ in range(episodes)], dtype=torch.float64)
    return float(returns.mean()), float(returns.std() / math.sqrt(episodes))


def policy_value(pomdp: TabularPOMDP, alpha: AlphaVectors, horizon: int, belief: Tensor | None = None, *,
                 max_beliefs: int = 100_000, decimals: int = 12) -> float:
    """The expected discounted return of ``horizon`` steps of the greedy controller of ``alpha``
    (act ``alpha.action(b)``, update ``b`` by Bayes' rule) from ``belief`` (default: the initial
    belief, conditioned on the first observation drawn from ``initial_observation``, as
    :func:`~ignota.models.pomdp.sample_episode` does), computed exactly over the tree of observations; beliefs equal to ``decimals``
    decimals are merged, so a policy that reaches few beliefs (Tiger's) costs little. Entering a
    terminal state ends the episode (the step's reward counts, nothing after it). Raises
    ``ValueError`` when more than ``max_beliefs`` distinct (belief, steps left) pairs are reached.

    The infinite-horizon value differs from it by at most ``discount**horizon * max |V|``."""
    if horizon < 0:
        raise ValueError(f"horizon must be non-negative, got {horizon}")
    cpu = pomdp.to("cpu", torch.float64)
    T, Z, R = cpu.transition, cpu.observation, cpu.expected_reward
    live = (~cpu.terminal).to(torch.float64)
    gamma = float(cpu.discount)
    vectors, actions = alpha.vectors.detach().to("cpu", torch.float64), alpha.actions.cpu()
    memo: dict[tuple, float] = {}

    def value(b: Tensor, steps: int) -> float:
        if steps == 0:
            return 0.0
        key = (steps, tuple(torch.round(b, decimals=decimals).tolist()))
        hit = memo.get(key)
        if hit is not None:
            return hit
        if len(memo) >= max_beliefs:
            raise ValueError(f"policy_value: more than max_beliefs={max_beliefs} distinct beliefs reached; "
                             f"lower the horizon or use simulated_value")
        a = int(actions[int(torch.argmax(vectors @ b))])
        total = float(b @ R[a])
        after = (b @ T[a]) * live  # next-state mass that goes on
        joint = after[:, None] * Z[a]  # (S', O)
        for o in range(joint.shape[1]):
            p = float(joint[:, o].sum())
            if p > 0:
                total += gamma * p * value(joint[:, o] / p, steps - 1)
        memo[key] = total
        return total

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 4 * horizon + 100))
    try:
        if belief is not None:
            return value(torch.as_tensor(belief, dtype=torch.float64), horizon)
        first = cpu.initial_belief[:, None] * cpu.initial_observation  # (S, O): P(s_1, o_1)
        total = 0.0
        for o in range(first.shape[1]):
            p = float(first[:, o].sum())
            if p > 0:
                total += p * value(first[:, o] / p, horizon)
        return total
    finally:
        sys.setrecursionlimit(limit)
