"""The ITM collapsed Gibbs kernel (thesis 7.3.2): its conditional against the plain-Python walk
probability, and its samples against the exact posterior of the joint it targets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ignota.inference.gibbs_itm import ITMGibbs
from ignota.inference.map_gibbs import itm_log_conditional, log_joint_parts, make_data, step
from ignota.models.itm import ITMPrior
from ignota.models.sensors import ObstacleSensor, OdometrySensor, ProductSensor

from .map_exact import exact_partition_posterior, sampled_within_bound, tv


def _sensor():
    return ProductSensor(ObstacleSensor(dims=2), OdometrySensor((0.0, 0.0), 4.0, 1.0))


OBS = (torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0]]),
       torch.tensor([[0.0, 0.0], [2.0, 0.5], [0.2, -0.3], [2.2, 0.1], [0.5, 0.4]]))


@pytest.mark.parametrize("edge_model", ["exact", "thesis"])
@pytest.mark.parametrize("K,T", [(3, 5), (7, 11), (40, 25)])
def test_conditional_equals_joint_differences(edge_model, K, T):
    rng = np.random.default_rng(K * T)
    prior = ITMPrior(0.5, K, edge_model)
    data = make_data(ObstacleSensor(), np.zeros((T, 4)), prior)
    for _ in range(6):
        z = rng.integers(0, min(K, 5), T)
        t = int(rng.integers(0, T))
        zt = z.copy()
        zt[t] = -1
        got = itm_log_conditional(zt, t, data)
        ref = []
        for k in range(K):
            zk = z.copy()
            zk[t] = k
            ref.append(prior.log_walk(zk))
        ref = np.array(ref)
        np.testing.assert_allclose(got - got.max(), ref - ref.max(), atol=1e-10)


@pytest.mark.parametrize("edge_model,update", [("exact", "gibbs"), ("thesis", "gibbs"), ("thesis", "metropolis")])
def test_samples_match_exact_posterior(edge_model, update):
    # 8000 thinned samples; TV bound from map_exact.tv_bound (failure rate 1e-3 per test). The
    # thesis' urn by Metropolis-within-Gibbs (proposals from the exact network's conditional)
    # targets the urn's posterior, not its proposal's: the check against the other model's
    # posterior below is its negative control
    sensor = _sensor()
    kernel = ITMGibbs(sensor, OBS, g=0.5, capacity=3, edge_model=edge_model, seed=5, thesis_update=update)
    exact = exact_partition_posterior(kernel.data, 3)
    n = 8000
    emp, bound = sampled_within_bound(kernel, exact, n)
    # the check has power: the other edge model's posterior is far outside the bound
    other = "thesis" if edge_model == "exact" else "exact"
    wrong = exact_partition_posterior(make_data(sensor, OBS, ITMPrior(0.5, 3, other)), 3)
    assert tv(emp, wrong) > bound


def test_step_is_pure_and_deterministic():
    kernel = ITMGibbs(_sensor(), OBS, g=0.5, capacity=4, seed=1)
    kernel.setup(0)
    s0 = kernel.state
    a = step(s0, kernel.data, torch.Generator().manual_seed(9))
    b = step(s0, kernel.data, torch.Generator().manual_seed(9))
    assert torch.equal(a.assignment, b.assignment) and a.log_joint == b.log_joint
    ll, lp = log_joint_parts(a.assignment, kernel.data)
    assert a.log_joint == pytest.approx(ll + lp) and a.sweeps == 1
    assert bool(a.active[a.assignment].all()) and int(a.active.sum()) == len(set(a.assignment.tolist()))


@pytest.mark.parametrize("model,g", [("exact", 0.5), ("exact", 0.85), ("thesis", 0.5), ("ptm", 0.5)])
def test_compiled_sweep_draws_what_the_generic_sweep_draws(model, g):
    from ignota.inference.gibbs_ptm import PTMGibbs

    gen = torch.Generator().manual_seed(2)
    obs = ((torch.rand(30, 4, generator=gen) < 0.4).double(), torch.randn(30, 2, generator=gen) * 3)
    sensor = ProductSensor(ObstacleSensor(), OdometrySensor((0.0, 0.0), 10.0, 3.0))
    kernel = PTMGibbs(sensor, obs, alpha=2.0) if model == "ptm" else ITMGibbs(sensor, obs, g=g, edge_model=model)
    assert kernel.data.conjugate is not None
    kernel.setup(0)
    a = b = kernel.state
    for i in range(5):
        a = step(a, kernel.data, torch.Generator().manual_seed(i), compiled=True)
        b = step(b, kernel.data, torch.Generator().manual_seed(i), compiled=False)
        assert torch.equal(a.assignment, b.assignment)


def test_compiled_log_likelihood_equals_sensor_marginals():
    from ignota.inference.map_gibbs import MapData

    sensor = _sensor()
    data = make_data(sensor, OBS, ITMPrior(0.5, 4))
    generic = MapData(**{**data.__dict__, "conjugate": None})
    for z in ([0, 1, 0, 1, 2], [3, 3, 3, 3, 3], [0, 1, 2, 3, 0]):
        assert log_joint_parts(np.array(z), data)[0] == pytest.approx(log_joint_parts(np.array(z), generic)[0], rel=1e-12)


def test_runs_under_pyro_mcmc_with_diagnostics():
    from ignota.inference.map_gibbs import run_mcmc

    kernel = ITMGibbs(_sensor(), OBS, g=0.5, capacity=4, seed=0)
    samples, mcmc = run_mcmc(kernel, 40, warmup_steps=5, return_mcmc=True)
    assert samples.shape == (40, 5) and samples.dtype == torch.long
    diag = mcmc.diagnostics()
    assert "log_likelihood" in diag and "n_eff" in diag["log_likelihood"]
    assert torch.allclose(mcmc.get_samples()["log_likelihood"], torch.tensor(kernel.history["log_likelihood"]))


@pytest.mark.slow
def test_split_merge_moves_alone_match_exact_itm_posterior():
    """The ITM's split-merge moves (labels drawn for new places) alone, against the exact
    posterior summed over labelled assignments (capacity 5, g = 0.8: up to four unused labels)."""
    from .map_exact import empirical, tv_bound

    sensor = _sensor()
    kernel = ITMGibbs(sensor, OBS, g=0.8, capacity=5, seed=4)
    exact = exact_partition_posterior(kernel.data, 5)
    g = torch.Generator().manual_seed(12)
    kernel.setup(0)
    state, out = kernel.state, []
    n, thin = 6000, 3
    for i in range(n * thin + 60):
        state = step(state, kernel.data, g, split_merge_moves=2, gibbs=False)
        if i >= 60 and (i - 60) % thin == 0:
            out.append([int(v) for v in state.assignment])
    emp = empirical(torch.tensor(out))
    assert tv(emp, exact) < tv_bound(exact, n)


def test_ffbs_path_probabilities_are_the_hmm_path_probabilities():
    """The blocked move's proposal (forward filtering, backward sampling): the log probability
    it reports for the drawn path and for a given path equals the HMM's path probability by
    brute force over all paths, which sum to one."""
    import itertools

    from ignota.inference.map_gibbs import _ffbs

    rng = np.random.default_rng(3)
    B, n = 4, 3
    emission = rng.normal(size=(B, n))
    log_a = np.log(rng.dirichlet(np.ones(n), size=n))
    entry, exit_ = np.log(rng.dirichlet(np.ones(n))), rng.normal(size=n)

    def score(path):
        s = entry[path[0]] + emission[0, path[0]] + exit_[path[-1]]
        return s + sum(log_a[a, b] + emission[r + 1, b] for r, (a, b) in enumerate(zip(path[:-1], path[1:])))

    paths = list(itertools.product(range(n), repeat=B))
    scores = np.array([score(p) for p in paths])
    log_p = dict(zip(paths, scores - np.logaddexp.reduce(scores)))
    for _ in range(5):
        current = np.array(paths[rng.integers(len(paths))])
        path, log_q, log_back = _ffbs(emission, log_a, entry, exit_, rng.random(B), current)
        assert log_q == pytest.approx(log_p[tuple(path)], abs=1e-10)
        assert log_back == pytest.approx(log_p[tuple(current)], abs=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("edge_model", ["exact", "thesis"])
@pytest.mark.parametrize("length", [2, 4])
def test_blocked_moves_alone_match_exact_itm_posterior(edge_model, length):
    """The blocked FFBS move alone (runs of ``length``, capacity 4, g = 0.8) against the exact
    posterior over labelled assignments (the compiled move; it draws what the generic one draws);
    for the exact network and runs of 4, a generic move that drops the proposal ratio (accepts by
    the joint alone) is rejected by the same bound."""
    import ignota.inference.map_gibbs as mg

    from .map_exact import empirical, move_samples, tv_bound

    kernel = ITMGibbs(_sensor(), OBS, g=0.8, capacity=4, edge_model=edge_model, seed=4)
    exact = exact_partition_posterior(kernel.data, 4)
    n = 4000
    emp = empirical(move_samples(kernel, n, blocked_sweeps=1, block_length=length))
    bound = tv_bound(exact, n)
    assert tv(emp, exact) < bound, (tv(emp, exact), bound)
    if edge_model == "exact" and length == 4:
        real = mg._ffbs

        def no_ratio(*args):
            path, log_q, log_back = real(*args)
            return path, log_q, log_q if log_back > -np.inf else log_back

        mg._ffbs = no_ratio
        try:
            wrong = empirical(move_samples(kernel, n, blocked_sweeps=1, block_length=length, compiled=False))
        finally:
            mg._ffbs = real
        assert tv(wrong, exact) > bound, (tv(wrong, exact), bound)


@pytest.mark.parametrize("model", ["exact", "thesis", "ptm"])
@pytest.mark.parametrize("init", ["random", "one", "all"])
def test_compiled_blocked_sweep_draws_what_the_generic_one_draws(model, init):
    from ignota.inference.gibbs_ptm import PTMGibbs
    from ignota.inference.map_gibbs import blocked_sweep

    gen = torch.Generator().manual_seed(2)
    obs = ((torch.rand(30, 4, generator=gen) < 0.4).double(), torch.randn(30, 2, generator=gen) * 3)
    sensor = ProductSensor(ObstacleSensor(), OdometrySensor((0.0, 0.0), 10.0, 3.0))
    kernel = PTMGibbs(sensor, obs, alpha=2.0, init=init) if model == "ptm" else \
        ITMGibbs(sensor, obs, g=0.85, edge_model=model, init=init)
    kernel.setup(0)
    a = kernel.state.assignment.numpy().copy()
    b, moved = a.copy(), 0
    for i in range(20):
        na = blocked_sweep(a, kernel.data, torch.Generator().manual_seed(i), 5, compiled=True)
        nb = blocked_sweep(b, kernel.data, torch.Generator().manual_seed(i), 5, compiled=False)
        assert na == nb and np.array_equal(a, b), i
        moved += na
    assert moved > 0


def test_capacity_grows_when_the_chain_needs_more_labels():
    """80 observations, each far from every other (each its own place under the posterior): a
    chain with the default capacity (54 labels for g = 0.5 at the start) grows it and reaches 80
    places from a single-place start; a fixed capacity of 54 cannot. Then 400 observations of 30
    places: the capacity stays under T but at least 54 past the highest label in use, and the
    labels past it carry under 1e-15 of an observation's network conditional computed with
    capacity T. A grown chain's state is scored under the grown data."""
    from ignota.inference.map_gibbs import grown_data, itm_log_conditional, run_mcmc
    from ignota.models.sensors import OdometrySensor

    sensor = OdometrySensor((0.0, 0.0), 1e7, 1.0)
    T = 80
    x = np.stack([np.arange(T) * 100.0, np.zeros(T)], 1)
    grown = ITMGibbs(sensor, x, g=0.5, init="one", seed=0)
    assert grown.data.capacity == 54
    run_mcmc(grown, 6)
    assert grown.history["num_places"][-1] == T and grown.data.capacity == T
    ll, lp = log_joint_parts(grown.state.assignment, grown.data)
    assert grown.state.log_joint == pytest.approx(ll + lp)
    fixed = ITMGibbs(sensor, x, g=0.5, capacity=54, init="one", seed=0)
    run_mcmc(fixed, 6)
    assert max(fixed.history["num_places"]) <= 54

    T = 400
    x = np.stack([(np.arange(T) % 30) * 100.0, np.zeros(T)], 1)
    kernel = ITMGibbs(sensor, x, g=0.5, init="one", seed=1)
    full = make_data(sensor, x, ITMPrior(0.5, T))
    kernel.setup(0)
    params = kernel.initial_params
    for _ in range(8):
        params = kernel.sample(params)
        z = kernel.state.assignment.numpy().astype(np.int64)
        K = kernel.data.capacity
        assert z.max() + 1 + 54 <= K < T
        for t in (0, T // 2, T - 1):
            zt = z.copy()
            zt[t] = -1
            cond = itm_log_conditional(zt, t, full)
            assert np.exp(np.logaddexp.reduce(cond[K:]) - np.logaddexp.reduce(cond)) < 1e-15
    assert grown_data(z, kernel.data) is kernel.data


@pytest.mark.parametrize("model", ["exact", "ptm"])
def test_generic_split_merge_draws_what_the_full_joint_draws(model):
    """With a user-written sensor a split-merge move scores only the two places it touches;
    it accepts what the move scored by the whole joint (the conjugate sensor's) accepts."""
    from ignota.inference.gibbs_ptm import PTMGibbs
    from ignota.inference.map_gibbs import MapData, split_merge

    gen = torch.Generator().manual_seed(4)
    obs = ((torch.rand(30, 4, generator=gen) < 0.4).double(), torch.randn(30, 2, generator=gen) * 3)
    sensor = ProductSensor(ObstacleSensor(), OdometrySensor((0.0, 0.0), 10.0, 3.0))
    kernel = PTMGibbs(sensor, obs, alpha=2.0) if model == "ptm" else ITMGibbs(sensor, obs, g=0.85)
    generic = MapData(**{**kernel.data.__dict__, "conjugate": None})
    kernel.setup(0)
    a = kernel.state.assignment.numpy().astype(np.int64).copy()
    b, moved = a.copy(), 0
    for i in range(10):
        na = split_merge(a, kernel.data, torch.Generator().manual_seed(i), 20)
        nb = split_merge(b, generic, torch.Generator().manual_seed(i), 20)
        assert na == nb and np.array_equal(a, b), i
        moved += na
    assert moved > 0


@pytest.mark.slow
@pytest.mark.parametrize("allocation,pairs", [("sequential", False), ("sequential", True), ("joint", False),
                                              ("random", True), ("restricted", False)])
def test_allocated_split_merge_moves_alone_match_exact_posteriors(allocation, pairs):
    """Split-merge moves with sequential allocation (Dahl 2003; by the sensor, or by the whole
    joint) or a restricted Gibbs launch (Jain and Neal 2004) alone, for the ITM (capacity 5,
    g = 0.8, labelled) and the PTM, against the exact posteriors."""
    from dataclasses import replace

    from ignota.inference.gibbs_ptm import PTMGibbs
    from ignota.inference.map_gibbs import pair_weights

    from .map_exact import empirical, move_samples, tv_bound

    n = 15000  # at 6000 samples the bound misses a merge without its reverse-split probability
    for kernel, labels, labelled in ((ITMGibbs(_sensor(), OBS, g=0.8, capacity=5, seed=4), 5, True),
                                     (PTMGibbs(_sensor(), OBS, alpha=1.5, seed=4), 5, False)):
        if pairs:  # pairs drawn partly by similarity (split_merge's pair choice)
            kernel.data = replace(kernel.data, pairs=pair_weights(kernel.data))
        exact = exact_partition_posterior(kernel.data, labels, labelled=labelled)
        emp = empirical(move_samples(kernel, n, thin=3, split_merge_moves=2, allocation=allocation))
        assert tv(emp, exact) < tv_bound(exact, n), (type(kernel).__name__, tv(emp, exact))


def _laser_problem(combine, T=24):
    from ignota.models.laser import LaserSensor

    gen = torch.Generator().manual_seed(3)
    pos = torch.randint(0, 5, (T,), generator=gen)
    e = (pos[:, None] != pos[None, :]).double() * 0.4 + 0.1 * torch.rand(T, T, generator=gen)
    odo = pos[:, None].double() * 2 + torch.randn(T, 2, generator=gen)
    return ProductSensor(LaserSensor(combine=combine), OdometrySensor((0.0, 0.0), 10.0, 3.0)), (e.numpy(), odo.numpy())


@pytest.mark.parametrize("combine", ["mean", "sum"])
@pytest.mark.parametrize("model", ["exact", "thesis", "ptm"])
def test_compiled_laser_moves_draw_what_the_generic_moves_draw(combine, model):
    """The laser sensor's compiled form (match errors read in the compiled sweep, blocked sweep
    and split-merge moves) against the generic path through the sensor object: the same draws,
    and the compiled log-likelihood equals the sensor's marginals (the thesis' "mean" predictive
    in time order)."""
    from ignota.inference.gibbs_ptm import PTMGibbs
    from ignota.inference.map_gibbs import MapData, blocked_sweep, split_merge

    sensor, obs = _laser_problem(combine)
    kernel = PTMGibbs(sensor, obs, alpha=2.0) if model == "ptm" else ITMGibbs(sensor, obs, g=0.85, edge_model=model)
    assert kernel.data.conjugate is not None
    generic = MapData(**{**kernel.data.__dict__, "conjugate": None})
    kernel.setup(0)
    a = b = kernel.state
    for i in range(4):
        a = step(a, kernel.data, torch.Generator().manual_seed(i), compiled=True)
        b = step(b, kernel.data, torch.Generator().manual_seed(i), compiled=False)
        assert torch.equal(a.assignment, b.assignment), i
        assert log_joint_parts(a.assignment, kernel.data)[0] == pytest.approx(log_joint_parts(a.assignment, generic)[0],
                                                                              rel=1e-12)
    za = a.assignment.numpy().astype(np.int64).copy()
    zb, moved = za.copy(), 0
    for i in range(6):
        na = blocked_sweep(za, kernel.data, torch.Generator().manual_seed(i), 5, compiled=True)
        nb = blocked_sweep(zb, kernel.data, torch.Generator().manual_seed(i), 5, compiled=False)
        assert na == nb and np.array_equal(za, zb), i
        for allocation in ("random", "sequential"):
            na = split_merge(za, kernel.data, torch.Generator().manual_seed(i), 10, allocation, compiled=True)
            nb = split_merge(zb, kernel.data, torch.Generator().manual_seed(i), 10, allocation, compiled=False)
            assert na == nb and np.array_equal(za, zb), (i, allocation)
            moved += na
    assert moved > 0


@pytest.mark.parametrize("model", ["exact", "ptm"])
@pytest.mark.parametrize("allocation,pairs", [("random", False), ("sequential", False), ("joint", True)])
def test_compiled_split_merge_draws_what_the_generic_one_draws(model, allocation, pairs):
    from dataclasses import replace

    from ignota.inference.gibbs_ptm import PTMGibbs
    from ignota.inference.map_gibbs import pair_weights, split_merge

    gen = torch.Generator().manual_seed(4)
    obs = ((torch.rand(30, 4, generator=gen) < 0.4).double(), torch.randn(30, 2, generator=gen) * 3)
    sensor = ProductSensor(ObstacleSensor(), OdometrySensor((0.0, 0.0), 10.0, 3.0))
    kernel = PTMGibbs(sensor, obs, alpha=2.0) if model == "ptm" else ITMGibbs(sensor, obs, g=0.85)
    if pairs:
        kernel.data = replace(kernel.data, pairs=pair_weights(kernel.data))
    kernel.setup(0)
    a = kernel.state.assignment.numpy().astype(np.int64).copy()
    b, moved = a.copy(), 0
    for i in range(10):
        na = split_merge(a, kernel.data, torch.Generator().manual_seed(i), 20, allocation, compiled=True)
        nb = split_merge(b, kernel.data, torch.Generator().manual_seed(i), 20, allocation, compiled=False)
        assert na == nb and np.array_equal(a, b), i
        moved += na
    assert moved > 0


@pytest.mark.parametrize("init", ["random", "one"])
def test_urn_metropolis_sweep_compiled_equals_generic_and_moves(init):
    """The thesis' urn by Metropolis-within-Gibbs: the compiled sweep draws what the generic one
    draws, accepts most proposals, and its urn ratio equals the difference of the urn's log
    walk probabilities (plain Python, :meth:`ITMPrior.log_walk`)."""
    from ignota.inference.map_gibbs import _urn_delta, _urn_lists

    gen = torch.Generator().manual_seed(2)
    obs = ((torch.rand(30, 4, generator=gen) < 0.4).double(), torch.randn(30, 2, generator=gen) * 3)
    sensor = ProductSensor(ObstacleSensor(), OdometrySensor((0.0, 0.0), 10.0, 3.0))
    kernel = ITMGibbs(sensor, obs, g=0.85, edge_model="thesis", init=init, thesis_update="metropolis")
    kernel.setup(0)
    a = b = kernel.state
    for i in range(5):
        a = step(a, kernel.data, torch.Generator().manual_seed(i), compiled=True, thesis_update="metropolis")
        b = step(b, kernel.data, torch.Generator().manual_seed(i), compiled=False, thesis_update="metropolis")
        assert torch.equal(a.assignment, b.assignment), i
    assert len(set(a.assignment.tolist())) > 1
    prior = kernel.data.prior
    rng = np.random.default_rng(0)
    z = a.assignment.numpy().astype(np.int64)
    q = kernel.data.q
    for _ in range(20):
        t = int(rng.integers(0, len(z)))
        k, c = (int(v) for v in rng.integers(0, 8, 2))
        zt = z.copy()
        zt[t] = -1
        head, nxt, prv = _urn_lists(np.where(np.arange(len(z)) == t, 0, z), prior.capacity)
        # t's departure is in no list: unlink it from label 0's list, where it was placed
        from ignota.inference.map_gibbs import _urn_unlink

        if t < len(z) - 1:
            _urn_unlink(0, t, head, nxt, prv)
        got = _urn_delta(zt, t, k, c, head, nxt, q, q.sum(), kernel.data.log_start, np.zeros(prior.capacity),
                         np.empty(len(z) + 2, np.int64))
        zk, zc = z.copy(), z.copy()
        zk[t], zc[t] = k, c
        assert got == pytest.approx(prior.log_walk(zk) - prior.log_walk(zc), abs=1e-9)


def _same_run(a, b) -> None:
    """Two kernels left in the same place by two runs: traces, state, data and generator."""
    assert a.history == b.history
    for f in ("assignment", "active"):
        assert torch.equal(getattr(a.state, f), getattr(b.state, f)), f
    assert (a.state.log_likelihood, a.state.log_joint, a.state.sweeps) == \
        (b.state.log_likelihood, b.state.log_joint, b.state.sweeps)
    assert a.data.capacity == b.data.capacity
    assert torch.equal(a.generator.get_state(), b.generator.get_state())


def _two_squares():
    from ignota.experiments.topological_maps import load_problem

    p = load_problem("two-squares", seed=1)
    return p.sensor, p.sensor.prepare(p.observations)


BATCHED = {
    "itm": dict(),
    "itm default moves": dict(split_merge=40, allocation="sequential", pair_temperature=3.0),
    "itm random moves": dict(split_merge=6),
    "itm joint moves": dict(split_merge=2, allocation="joint", pair_temperature=1.0),
    "itm fixed capacity": dict(capacity=9, split_merge=4, allocation="sequential"),
    "urn": dict(edge_model="thesis", split_merge=3),
    "urn metropolis": dict(edge_model="thesis", thesis_update="metropolis"),
    "ptm": dict(model="ptm"),
    "ptm moves": dict(model="ptm", split_merge=5, allocation="sequential", pair_temperature=3.0),
}


def _kernel(sensor, data, seed=3, model="itm", **kw):
    from ignota.inference.gibbs_ptm import PTMGibbs

    if model == "ptm":
        return PTMGibbs(sensor, data, alpha=5.0, seed=seed, prepared=True, **kw)
    return ITMGibbs(sensor, data, seed=seed, prepared=True, **kw)


@pytest.mark.parametrize("name", list(BATCHED))
def test_batched_run_equals_pyro_mcmc(name, monkeypatch):
    """run_mcmc's batched path (many sweeps per compiled call) against pyro.infer.MCMC over
    kernel.sample: the same samples, traces (log joints bit for bit), final state, capacity and
    generator state; in chunks of 7 sweeps that read the generator 300 uniforms at a time
    (every chunk and refill boundary), and at the default sizes."""
    from ignota.inference import map_gibbs
    from ignota.inference.map_gibbs import batched, run_mcmc

    sensor, data = _two_squares()
    ref = _kernel(sensor, data, **BATCHED[name])
    assert batched(ref)
    want = run_mcmc(ref, 40, warmup_steps=5, batch=False)
    for chunk, draw in ((7, 300), (map_gibbs.BATCH_SWEEPS, map_gibbs._DRAW)):
        monkeypatch.setattr(map_gibbs, "BATCH_SWEEPS", chunk)
        monkeypatch.setattr(map_gibbs, "_DRAW", draw)
        got = _kernel(sensor, data, **BATCHED[name])
        assert torch.equal(run_mcmc(got, 40, warmup_steps=5), want)
        _same_run(got, ref)
    assert len(ref.history["log_joint"]) == 40 and ref.state.sweeps == 45


@pytest.mark.parametrize("combine", ["mean", "sum"])
@pytest.mark.parametrize("model", ["exact", "ptm"])
def test_batched_laser_run_equals_pyro_mcmc(combine, model, monkeypatch):
    from ignota.inference import map_gibbs
    from ignota.inference.map_gibbs import run_mcmc

    monkeypatch.setattr(map_gibbs, "BATCH_SWEEPS", 6)
    sensor, obs = _laser_problem(combine)
    data = sensor.prepare(obs)
    kw = dict(model="ptm") if model == "ptm" else dict(g=0.85)
    kw.update(split_merge=8, allocation="sequential", pair_temperature=3.0)
    a, b = _kernel(sensor, data, **kw), _kernel(sensor, data, **kw)
    assert torch.equal(run_mcmc(a, 20, warmup_steps=2), run_mcmc(b, 20, warmup_steps=2, batch=False))
    _same_run(a, b)


def test_batched_run_grows_the_capacity_as_pyro_mcmc(monkeypatch):
    """80 observations far apart from a single-place start (the capacity grows from 54 to 80
    within the first sweeps), and 400 of 30 places (it grows across chunk boundaries): the
    batched run stops a chunk at the sweep that needs more labels, as sample() grows the data
    after it, and records that sweep under the grown data."""
    from ignota.inference import map_gibbs
    from ignota.inference.map_gibbs import run_mcmc
    from ignota.models.sensors import OdometrySensor

    sensor = OdometrySensor((0.0, 0.0), 1e7, 1.0)
    for T, places, chunk in ((80, 80, 256), (400, 30, 3)):
        monkeypatch.setattr(map_gibbs, "BATCH_SWEEPS", chunk)
        x = np.stack([(np.arange(T) % places) * 100.0, np.zeros(T)], 1)
        a = ITMGibbs(sensor, x, g=0.5, init="one", seed=1, split_merge=3)
        b = ITMGibbs(sensor, x, g=0.5, init="one", seed=1, split_merge=3)
        assert torch.equal(run_mcmc(a, 8), run_mcmc(b, 8, batch=False))
        _same_run(a, b)
        assert a.data.capacity > 54


def test_advance_in_pieces_equals_one_run(monkeypatch):
    """advance (the batched sweeps from the kernel's state, as a checkpointing driver would call
    it between checkpoints) in pieces of 1, 6 and 13 sweeps, across the warmup's end, equals one
    run_mcmc call; a kernel that does not run batched is refused."""
    from ignota.inference.map_gibbs import advance, run_mcmc

    sensor, data = _two_squares()
    kw = dict(split_merge=5, allocation="sequential")
    whole = _kernel(sensor, data, **kw)
    want = run_mcmc(whole, 16, warmup_steps=4)
    piece = _kernel(sensor, data, **kw)
    piece.setup(4)
    got = torch.cat([advance(piece, n) for n in (1, 6, 13)])
    assert torch.equal(got, want)
    _same_run(piece, whole)
    with pytest.raises(ValueError, match="batched"):
        advance(_kernel(sensor, data, blocked=1), 3)


@pytest.mark.parametrize("edge_model", ["exact", "thesis"])
def test_label_swaps_accept_what_the_whole_prior_accepts(edge_model):
    """The compiled label swaps score a swap from the places it touches (with each label's
    factor cached between swaps); a reference loop that recomputes the whole ITM log prior for
    every proposal, with the same uniforms, must end at the same assignment after every call, on
    random assignments of 40 observations to up to 12 places (a stale cache or a missed
    predecessor shows as a different acceptance)."""
    import math

    from ignota.inference.map_gibbs import _itm_log_prior, _label_swaps_compiled

    rng = np.random.default_rng(7)
    T, K = 40, 16
    data = make_data(_sensor(), (torch.zeros(T, 2), torch.zeros(T, 2)), ITMPrior(g=0.6, capacity=K,
                                                                               edge_model=edge_model))
    exact = edge_model == "exact"
    args = (data.q, data.log_q, data.log_start, data.pb, exact)
    accepted = 0
    for trial in range(60):
        z = rng.integers(0, int(rng.integers(2, 13)), T).astype(np.int64)
        z = np.where(rng.random(T) < 0.5, z, np.repeat(z[::4], 4)[:T])  # runs: repeated successors
        ref = z.copy()
        for _ in range(3):  # several calls on the evolving state
            occupied = len(np.unique(ref))
            u = rng.random(3 * occupied)
            got = _label_swaps_compiled(z, u, K, *args)
            assert got == occupied
            current = _itm_log_prior(ref, *args)
            for r in range(occupied):
                used = np.flatnonzero(np.bincount(ref, minlength=K))
                i = int(used[min(int(u[3 * r] * len(used)), len(used) - 1)])
                j = min(int(u[3 * r + 1] * (K - 1)), K - 2)
                j += j >= i
                proposal = np.where(ref == i, j, np.where(ref == j, i, ref))
                new = _itm_log_prior(proposal, *args)
                if math.log(max(u[3 * r + 2], 1e-300)) < new - current:
                    ref, current = proposal, new
                    accepted += 1
            np.testing.assert_array_equal(z, ref)
    assert accepted > 50  # the test sees accepted swaps, not only refusals
