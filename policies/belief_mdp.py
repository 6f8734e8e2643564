"""The belief-state MDP of a tabular POMDP in the form the planners use (thesis 2.6.1-2.6.2).

Every planner in :mod:`ignota.policies` backs values up through the same two tensors:

- ``reward[a, s]``: the expected immediate reward R[a, s] (thesis rho(s, a), eq. 2.20);
- ``dynamics[a, o, s, s']`` = T[a, s, s'] O[a, s', o]: so that the *unnormalised* successor of a
  belief ``b`` is ``tau = b @ dynamics[a, o]``, ``P(o | b, a) = tau.sum()`` and
  ``SE(b, a, o) = tau / tau.sum()`` (eq. 2.17; the thesis' eq. 2.24 writes ``P(o | b, a)`` as
  ``sum_s Z(s, o) b(s)``, which omits the transition: see docs/deviations.md).

Terminal states (``pomdp.terminal``) end the episode on entry: the reward of the step that
enters one is kept, but everything after it is zero. Here that is done by zeroing the rows of
``reward`` and ``dynamics`` *from* a terminal state and the columns *into* one, so that
successor beliefs never carry terminal mass and ``tau.sum()`` is the probability of observing
``o`` *and* continuing. Value functions are then only ever evaluated on live states, and an
alpha vector backed up here is zero on terminal states.

Two forms, chosen by the model (:attr:`TabularPOMDP.is_sparse`):

- **dense** (small problems): ``dynamics`` ``(A, O, S, S)`` is formed, and kept in two more
  layouts (``successor_matrix``, ``backup_matrix``) so that the successors of a batch of
  beliefs and the alpha backup are one matmul each;
- **sparse**: ``dynamics`` is never formed. The live transition is kept as two scipy CSR
  matrices (``T_a`` transposed and stacked, ``(A S, S)``, for the successors; ``T_a`` block
  diagonal, ``(A S, A S)``, for backups) and the observation as a dense ``(A, O, S)`` factor:
  ``tau[a, o] = O[a, :, o] * (T_a^T b)`` and ``sum_{o, s'} T[a, s, s'] O[a, s', o] x[a, o, s']
  = T_a (sum_o O[a, :, o] x[a, o, :])``. Memory is ``nnz(T)`` plus ``A O S``; the work per
  belief is ``nnz(T) + A O S`` instead of ``A O S^2``. The sparse form computes on the CPU
  (scipy); tensors in and out are on the model's device.

Both forms answer the same methods (:meth:`BeliefMDP.successors`, :meth:`~BeliefMDP.backup_chosen`,
:meth:`~BeliefMDP.backup_vectors`, and their numpy twins :meth:`~BeliefMDP.successors_numpy`,
:meth:`~BeliefMDP.backup_numpy` for the solvers' CPU working copies); planners call these
rather than the dense attributes, which are ``None`` in the sparse form.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ignota.models import TabularPOMDP

__all__ = ["BeliefMDP", "live_belief"]


def _numpy(t: Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def _successors_sparse_kernel(indptr, indices, data, factor, index, values, acc):  # pragma: no cover (compiled)
    """The body of :meth:`BeliefMDP.successors_sparse` (compiled by numba on first use): ``acc``
    is a zeroed scratch of ``A S`` entries, left zeroed."""
    n_a, n_o, n_s = factor.shape
    count = 0
    for k in range(index.shape[0]):
        count += indptr[index[k] + 1] - indptr[index[k]]
    touched = np.empty(count, np.int64)
    m = 0
    for k in range(index.shape[0]):
        s, v = index[k], values[k]
        if not v > 0.0:  # (entries are positive: a zero sum marks an untouched column)
            continue
        for j in range(indptr[s], indptr[s + 1]):
            col = indices[j]
            if not data[j] > 0.0:
                continue
            if acc[col] == 0.0:
                touched[m] = col
                m += 1
            acc[col] += v * data[j]
    touched = np.sort(touched[:m])
    counts = np.zeros(n_a * n_o, np.int64)
    for t in range(m):
        a, s2 = touched[t] // n_s, touched[t] % n_s
        for o in range(n_o):
            if acc[touched[t]] * factor[a, o, s2] != 0.0:
                counts[a * n_o + o] += 1
    pointer = np.zeros(n_a * n_o + 1, np.int64)
    for r in range(n_a * n_o):
        pointer[r + 1] = pointer[r] + counts[r]
    states = np.empty(pointer[-1], np.int64)
    probs = np.empty(pointer[-1], factor.dtype)
    fill = pointer[:-1].copy()
    for t in range(m):  # sorted by (a, s'): each (a, o) row is filled in increasing s'
        col = touched[t]
        a, s2 = col // n_s, col % n_s
        for o in range(n_o):
            p = acc[col] * factor[a, o, s2]
            if p != 0.0:
                r = a * n_o + o
                states[fill[r]] = s2
                probs[fill[r]] = p
                fill[r] += 1
        acc[col] = 0.0
    return pointer, states, probs


_compiled: dict = {}


def _kernel():
    if "successors_sparse" not in _compiled:
        from numba import njit

        _compiled["successors_sparse"] = njit(cache=True)(_successors_sparse_kernel)
    return _compiled["successors_sparse"]


@dataclass(frozen=True, eq=False)
class BeliefMDP:
    """Backup tensors of a POMDP (see the module docstring).

    Attributes
    ----------
    reward : Tensor, shape ``(A, S)``, zero on terminal states
    dynamics : Tensor, shape ``(A, O, S, S)``, ``T[a, s, s'] O[a, s', o]`` with terminal rows and
        columns zeroed (dense form; ``None`` when sparse)
    discount : float
    live : Tensor of bool, shape ``(S,)``, the non-terminal states
    live_transition : Tensor, shape ``(A, S, S)``, ``T`` with terminal rows and columns zeroed
        (a sparse COO tensor in the sparse form)
    successor_matrix : Tensor, shape ``(S, A O S)``, ``dynamics`` as one matrix (dense form only)
    backup_matrix : Tensor, shape ``(A, S, O S)``, ``dynamics`` arranged for the alpha backup
        (dense form only)
    observation_factor : Tensor, shape ``(A, O, S)``, ``O[a, s', o]`` transposed (sparse form
        only; zero on terminal states)
    sparse : bool, which form
    """

    reward: Tensor
    dynamics: Tensor | None
    discount: float
    live: Tensor
    live_transition: Tensor
    successor_matrix: Tensor | None
    backup_matrix: Tensor | None
    observation_factor: Tensor | None = None
    sparse: bool = False
    shape: tuple[int, int, int] = (0, 0, 0)
    _work: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_pomdp(cls, pomdp: TabularPOMDP, sparse: bool | None = None) -> "BeliefMDP":
        """The backup tensors of ``pomdp``; ``sparse`` picks the form (default: sparse for a
        sparse model, and for a dense one whose ``(A, O, S, S)`` tensor would be large and
        sparse, by :func:`ignota.models.pomdp.choose_sparse` on ``A O S^2`` entries and at most
        ``O nnz(T)`` non-zeros). The memory estimate of that form is checked first
        (:func:`ignota.models.limits.check_planner_memory`)."""
        from ignota.models.limits import check_planner_memory
        from ignota.models.pomdp import choose_sparse

        if sparse is None:
            t = pomdp.transition
            sparse = any(x.layout != torch.strided for x in (t, pomdp.observation))
            n_a, n_s, n_o = pomdp.num_actions, pomdp.num_states, pomdp.num_observations
            entries = n_a * n_o * n_s * n_s
            if not sparse and entries > 0 and t.numel() == n_a * n_s * n_s:  # (stand-ins have no tables)
                sparse = choose_sparse(entries, n_o * int(torch.count_nonzero(t)))
        check_planner_memory(pomdp, sparse=sparse)  # one line naming the sizes, before allocating
        if sparse:
            return cls._sparse(pomdp)
        if pomdp.is_sparse:
            pomdp = pomdp.to_dense()
        live = ~pomdp.terminal
        mask = live.to(pomdp.dtype)
        reward = pomdp.expected_reward * mask
        live_t = pomdp.transition * mask[:, None] * mask[None, :]
        dynamics = torch.einsum("ast,ato->aost", live_t, pomdp.observation)
        n_a, n_o, n_s = dynamics.shape[0], dynamics.shape[1], dynamics.shape[2]
        successor = dynamics.permute(2, 0, 1, 3).reshape(n_s, n_a * n_o * n_s).contiguous()
        backup = dynamics.permute(0, 2, 1, 3).reshape(n_a, n_s, n_o * n_s).contiguous()
        return cls(reward.contiguous(), dynamics.contiguous(), float(pomdp.discount), live,
                   live_t.contiguous(), successor, backup, shape=(n_a, n_o, n_s))

    @classmethod
    def _sparse(cls, pomdp: TabularPOMDP) -> "BeliefMDP":
        import scipy.sparse as sp

        from ignota.models.pomdp import sparse_tensor

        n_a, n_s, n_o = pomdp.num_actions, pomdp.num_states, pomdp.num_observations
        live = ~pomdp.terminal
        mask = live.to(pomdp.dtype)
        reward = (pomdp.expected_reward * mask).contiguous()
        t = sparse_tensor(pomdp.transition)
        index, values = t.indices(), t.values()
        keep = live[index[1]] & live[index[2]]
        index, values = index[:, keep], values[keep]
        live_t = torch.sparse_coo_tensor(index, values, (n_a, n_s, n_s), check_invariants=True).coalesce()
        obs = pomdp.observation
        obs = obs.to_dense() if obs.layout != torch.strided else obs
        factor = (obs * mask[None, :, None]).permute(0, 2, 1).contiguous()  # (A, O, S)
        a, s, s2 = (_numpy(x) for x in index)
        v = _numpy(values)
        # forward[(a, s'), s] = T[a, s, s']: successors T_a^T b of every action in one product
        forward = sp.csr_matrix((v, (a * n_s + s2, s)), shape=(n_a * n_s, n_s))
        # block[(a, s), (a, s')] = T[a, s, s']: T_a x_a of every action in one product
        block = sp.csr_matrix((v, (a * n_s + s, a * n_s + s2)), shape=(n_a * n_s, n_a * n_s))
        work = {"forward": forward, "block": block, "factor": _numpy(factor)}
        return cls(reward, None, float(pomdp.discount), live, live_t, None, None, factor, True,
                   (n_a, n_o, n_s), work)

    @property
    def num_actions(self) -> int:
        return self.shape[0]

    @property
    def num_observations(self) -> int:
        return self.shape[1]

    @property
    def num_states(self) -> int:
        return self.shape[2]

    @property
    def dtype(self) -> torch.dtype:
        return self.reward.dtype

    @property
    def device(self) -> torch.device:
        return self.reward.device

    def _np(self, name: str) -> Any:
        """A cached CPU numpy copy (a view on CPU) of a dense attribute."""
        if name not in self._work:
            self._work[name] = _numpy(getattr(self, name))
        return self._work[name]

    def _torch(self, x: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(x)).to(self.device)

    # ------------------------------------------------------------------ numpy (CPU) forms
    def successors_numpy(self, beliefs: np.ndarray) -> np.ndarray:
        """:meth:`successors` on a numpy array ``beliefs`` ``(S,)`` or ``(N, S)``; returns
        ``(A, O, S)`` or ``(N, A, O, S)``."""
        n_a, n_o, n_s = self.shape
        if not self.sparse:
            out = beliefs @ self._np("successor_matrix")
            return out.reshape(beliefs.shape[:-1] + (n_a, n_o, n_s))
        single = beliefs.ndim == 1
        b = beliefs.reshape(-1, n_s)
        predicted = (self._work["forward"] @ b.T).T.reshape(-1, n_a, 1, n_s)  # (N, A, 1, S)
        out = predicted * self._work["factor"][None]
        return out[0] if single else out

    def successors_sparse(self, index: np.ndarray, values: np.ndarray,
                          compiled: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`successors_numpy` of a sparse belief, in sparse form: the belief is ``values``
        at the states ``index``; returns ``(pointer, states, probabilities)`` with the non-zero
        entries of ``tau[a, o]`` in ``states[pointer[a O + o]:pointer[a O + o + 1]]`` (sorted)
        and ``probabilities`` likewise. The work is proportional to the non-zeros reached, not
        to ``A O S`` (RockSample[7,8]: a belief has at most 256 of 12,800 states). ``compiled``
        (sparse form): a numba kernel (the plain numpy path otherwise; tested equal)."""
        n_a, n_o, n_s = self.shape
        index = np.asarray(index, dtype=np.int64)
        values = np.asarray(values, dtype=self._work["factor"].dtype if self.sparse else np.float64)
        if not self.sparse:
            b = np.zeros(n_s)
            b[index] = values
            tau = self.successors_numpy(b).reshape(n_a * n_o, n_s)
            rows, states = np.nonzero(tau)
            pointer = np.zeros(n_a * n_o + 1, dtype=np.int64)
            pointer[1:] = np.cumsum(np.bincount(rows, minlength=n_a * n_o))
            return pointer, states, tau[rows, states]
        if "rows" not in self._work:  # rows[s, (a, s')] = T[a, s, s']
            rows = self._work["forward"].T.tocsr()
            rows.sort_indices()
            self._work["rows"] = rows
            self._work["rows64"] = (rows.indptr.astype(np.int64), rows.indices.astype(np.int64))
            self._work["acc"] = np.zeros(n_a * n_s, values.dtype)
        rows = self._work["rows"]
        if compiled:
            indptr, indices = self._work["rows64"]
            return _kernel()(indptr, indices, rows.data, self._work["factor"], index, values, self._work["acc"])
        sub = rows[index]  # (k, A S)
        weights = sub.data * np.repeat(values, np.diff(sub.indptr))
        cols, where = np.unique(sub.indices, return_inverse=True)  # (a, s') reached
        pred = np.bincount(where, weights=weights, minlength=cols.shape[0])
        a, s2 = np.divmod(cols, n_s)
        joint = pred[:, None] * self._work["factor"][a, :, s2]  # (n, O)
        entry, o = np.nonzero(joint)
        key = (a[entry] * n_o + o) * n_s + s2[entry]
        order = np.argsort(key, kind="stable")
        key, probabilities = key[order], joint[entry, o][order]
        rows, states = np.divmod(key, n_s)
        pointer = np.zeros(n_a * n_o + 1, dtype=np.int64)
        pointer[1:] = np.cumsum(np.bincount(rows, minlength=n_a * n_o))
        return pointer, states, probabilities

    def backup_numpy(self, chosen: np.ndarray) -> np.ndarray:
        """:meth:`backup_chosen` on a numpy array ``chosen`` ``(A, O, S)`` or ``(N, A, O, S)``
        (batched over beliefs); returns ``(A, S)`` or ``(N, A, S)``."""
        n_a, n_o, n_s = self.shape
        if not self.sparse:
            backup = self._np("backup_matrix")
            if chosen.ndim == 3:
                return np.matmul(backup, chosen.reshape(n_a, n_o * n_s, 1))[..., 0]
            # torch's einsum is one batched product here; numpy's matmul loops over (N, A) gemvs
            return torch.einsum("asx,nax->nas", torch.from_numpy(backup),
                                torch.from_numpy(np.ascontiguousarray(chosen)).reshape(-1, n_a, n_o * n_s)).numpy()
        single = chosen.ndim == 3
        weighted = np.einsum("naos,aos->nas", chosen.reshape(-1, n_a, n_o, n_s), self._work["factor"])  # (N, A, S)
        out = (self._work["block"] @ weighted.reshape(-1, n_a * n_s).T).T.reshape(-1, n_a, n_s)
        return out[0] if single else out

    def backup_action_numpy(self, action: int, chosen: np.ndarray) -> np.ndarray:
        """Row ``action`` of :meth:`backup_numpy`: ``sum_{o, s'} T[a, s, s'] O[a, s', o]
        chosen[o, s']`` for ``chosen`` ``(O, S)``; returns ``(S,)``. A point-based backup needs
        only the best action's vector, and its value at the belief is known beforehand."""
        n_a, n_o, n_s = self.shape
        if not self.sparse:
            return self._np("backup_matrix")[action] @ chosen.reshape(n_o * n_s)
        key = ("t", action)
        if key not in self._work:  # T_a with terminal rows and columns zeroed, (S, S) CSR
            block = self._work["block"]
            self._work[key] = block[action * n_s:(action + 1) * n_s, action * n_s:(action + 1) * n_s].tocsr()
        weighted = np.einsum("os,os->s", chosen, self._work["factor"][action])
        return self._work[key] @ weighted

    def backup_vectors_numpy(self, vectors: np.ndarray) -> np.ndarray:
        """:meth:`backup_vectors` on a numpy array ``vectors`` ``(K, S)``; returns ``(A, O, K, S)``."""
        n_a, n_o, n_s = self.shape
        k = vectors.shape[0]
        if not self.sparse:
            return np.einsum("aost,kt->aoks", self._np("dynamics"), vectors)
        # x[a, s', o, k] = O[a, s', o] alpha_k(s'), then T_a x_a for every action in one product
        x = self._work["factor"].transpose(0, 2, 1)[..., None] * vectors.T[None, :, None, :]  # (A, S, O, K)
        out = (self._work["block"] @ x.reshape(n_a * n_s, n_o * k)).reshape(n_a, n_s, n_o, k)
        return out.transpose(0, 2, 3, 1)

    # ------------------------------------------------------------------ torch forms
    def successors(self, beliefs: Tensor) -> Tensor:
        """Unnormalised successors ``tau[..., a, o, s'] = sum_s b(s) T[a, s, s'] O[a, s', o]``.

        Parameters
        ----------
        beliefs : Tensor, shape ``batch_shape + (S,)``

        Returns
        -------
        Tensor, shape ``batch_shape + (A, O, S)``; ``tau.sum(-1)`` is ``P(o, continue | b, a)``.
        """
        shape = beliefs.shape[:-1]
        if not self.sparse:
            out = beliefs.reshape(-1, self.num_states) @ self.successor_matrix
        else:
            out = self._torch(self.successors_numpy(_numpy(beliefs.to(self.dtype)).reshape(-1, self.num_states)))
        return out.reshape(*shape, self.num_actions, self.num_observations, self.num_states)

    def immediate_reward(self, beliefs: Tensor) -> Tensor:
        """``rho(b, a) = sum_s b(s) R[a, s]`` (eq. 2.20), shape ``batch_shape + (A,)``."""
        return beliefs @ self.reward.T

    def backup_chosen(self, chosen: Tensor) -> Tensor:
        """``sum_{o, s'} T[a, s, s'] O[a, s', o] chosen[a, o, s']`` for ``chosen`` ``(A, O, S)``
        (one alpha vector per action and observation), shape ``(A, S)``."""
        if not self.sparse:
            return torch.bmm(self.backup_matrix, chosen.reshape(self.num_actions, -1, 1)).squeeze(-1)
        return self._torch(self.backup_numpy(_numpy(chosen.to(self.dtype))))

    def backup_vectors(self, vectors: Tensor) -> Tensor:
        """``g[a, o, k, s] = sum_{s'} T[a, s, s'] O[a, s', o] alpha_k(s')`` for alpha vectors
        ``vectors`` of shape ``(K, S)``; returns shape ``(A, O, K, S)`` (the future part of
        eq. 2.35, before the discount and the reward)."""
        if not self.sparse:
            return torch.einsum("aost,kt->aoks", self.dynamics, vectors)
        return self._torch(self.backup_vectors_numpy(_numpy(vectors.to(self.dtype))))

    def continue_probability(self, beliefs: Tensor) -> Tensor:
        """``sum_{s, s'} b(s) T[a, s, s']`` over live ``s'`` (the probability of not entering a
        terminal state), shape ``batch_shape + (A,)``."""
        if not self.sparse:
            return torch.einsum("...s,ast->...a", beliefs, self.live_transition)
        b = _numpy(beliefs.to(self.dtype)).reshape(-1, self.num_states)
        pred = (self._work["forward"] @ b.T).T.reshape(-1, self.num_actions, self.num_states)
        return self._torch(pred.sum(-1)).reshape(*beliefs.shape[:-1], self.num_actions)

    def transition_solve(self, action: int, rhs: Tensor) -> Tensor:
        """``x`` with ``(I - gamma T_a) x = rhs`` (``rhs`` ``(S,)``): the value of always taking
        ``action``; a sparse LU solve in the sparse form."""
        if not self.sparse:
            eye = torch.eye(self.num_states, dtype=self.dtype, device=self.device)
            return torch.linalg.solve(eye - self.discount * self.live_transition[action], rhs)
        import scipy.sparse as sp
        from scipy.sparse.linalg import spsolve

        n_s = self.num_states
        t_a = self._work["block"][action * n_s:(action + 1) * n_s, action * n_s:(action + 1) * n_s]
        system = (sp.identity(n_s, format="csc") - self.discount * t_a).tocsc()
        return self._torch(spsolve(system, _numpy(rhs.to(self.dtype))))


def live_belief(pomdp: TabularPOMDP, belief: Tensor) -> Tensor:
    """``belief`` with terminal mass removed and renormalised (a running episode is never in a
    terminal state); shape ``(..., S)``. Raises ``ValueError`` when all mass is terminal."""
    belief = torch.as_tensor(belief, dtype=pomdp.dtype, device=pomdp.device)
    if not bool(pomdp.terminal.any()):
        return belief
    b = belief * (~pomdp.terminal).to(belief.dtype)
    total = b.sum(-1, keepdim=True)
    if bool((total <= 0).any()):
        raise ValueError("belief puts all its mass on terminal states: the episode is over")
    return b / total
