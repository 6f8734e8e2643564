"""Shared test data: a small random single-action HMM and sequences sampled from it."""

from __future__ import annotations

import numpy as np
import torch

from ignota.models.bayes_pomdp import EpisodeBatch


def sample_hmm_batch(seed: int = 0, S: int = 3, O: int = 4, lengths=(30, 45, 20, 50, 38)):
    """(batch, true params dict, X (N, 1) int array, lengths) for hmmlearn."""
    rng = np.random.default_rng(seed)
    pi = rng.dirichlet(np.ones(S))
    T = rng.dirichlet(np.ones(S) * 0.5, size=S) * 0.5 + np.eye(S) * 0.5
    Z = rng.dirichlet(np.ones(O) * 0.5, size=S)
    seqs = []
    for n in lengths:
        s = rng.choice(S, p=pi)
        obs = []
        for t in range(n):
            obs.append(int(rng.choice(O, p=Z[s])))
            s = rng.choice(S, p=T[s])
        seqs.append(obs)
    batch = EpisodeBatch.from_lists(seqs, num_observations=O)
    X = np.concatenate([np.array(s) for s in seqs])[:, None]
    return batch, dict(initial=pi, transition=T, observation=Z), X, np.array(lengths)


def start_params(seed: int, S: int, O: int):
    rng = np.random.default_rng(seed + 100)
    return (rng.dirichlet(np.ones(S)), rng.dirichlet(np.ones(S), size=S), rng.dirichlet(np.ones(O), size=S))


def t(x):
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)
