"""Acting: planners (value iteration, exact POMDP value iteration, lookahead, HSVI), FSC
modules, rollouts, GAPS and population annealing (``ignota.policies``).

The public names of the submodules are importable from here, loaded on first use (so that
``import ignota.policies`` stays cheap): ``from ignota.policies import ...``. A function named like its
submodule (``hsvi``, ``gaps``, ``lookahead``, ...) is not among them, since Python binds the
submodule to that name once it is imported: use ``from ignota.policies.hsvi import hsvi`` for those.
"""

from ignota._lazy import lazy_exports

#: public name -> submodule that defines it (checked against the submodules' ``__all__`` by
#: ``tests/test_package.py``)
_EXPORTS = {
    # alpha_vectors
    "AlphaVectors": "alpha_vectors",
    "PruneInterrupted": "alpha_vectors",
    "pointwise_dominated": "alpha_vectors",
    "pair_dominated": "alpha_vectors",
    "prune": "alpha_vectors",
    "find_witness": "alpha_vectors",
    "read_alpha": "alpha_vectors",
    "write_alpha": "alpha_vectors",
    # annealing
    "AnnealingConfig": "annealing",
    "AnnealingResult": "annealing",
    "population_annealing": "annealing",
    "cloning_weights": "annealing",
    "OPERATORS": "annealing",
    # bapomdp_lookahead
    "BAPOMDPLookahead": "bapomdp_lookahead",
    # belief_mdp
    "BeliefMDP": "belief_mdp",
    "live_belief": "belief_mdp",
    # exact_value_iteration
    "ExactResult": "exact_value_iteration",
    "exact_backup": "exact_value_iteration",
    # exact_checkpoint
    "resumable_exact_value_iteration": "exact_checkpoint",
    "model_fingerprint": "exact_checkpoint",
    # hsvi_checkpoint
    "resumable_hsvi": "hsvi_checkpoint",
    "hsvi_state": "hsvi_checkpoint",
    "load_hsvi_state": "hsvi_checkpoint",
    # fsc
    "FSC": "fsc",
    "FSCAgent": "fsc",
    "FSCPopulation": "fsc",
    "write_pg": "fsc",
    # fsc_evaluation
    "chain_matrices": "fsc_evaluation",
    "fsc_state_values": "fsc_evaluation",
    "never_ending": "fsc_evaluation",
    "fsc_value": "fsc_evaluation",
    "population_values": "fsc_evaluation",
    # gaps
    "GAPSEstimate": "gaps",
    "gaps_gradient": "gaps",
    "gaps_step": "gaps",
    "gaps_backward": "gaps",
    "gaps_surrogate": "gaps",
    # io
    "save_population": "io",
    "load_population": "io",
    "save_annealing_result": "io",
    "load_annealing_result": "io",
    # hsvi
    "HSVI": "hsvi",
    "HSVIResult": "hsvi",
    "blind_lower_bound": "hsvi",
    "fast_informed_bound": "hsvi",
    "SawtoothUpperBound": "hsvi",
    # lookahead
    "LookaheadPolicy": "lookahead",
    "Leaf": "lookahead",
    # policy_files
    "load_policy": "policy_files",
    "read_fsc": "policy_files",
    "write_fsc": "policy_files",
    "read_pg": "policy_files",
    # pomcp
    "POMCP": "pomcp",
    "GenerativeModel": "pomcp",
    "HistoryRollout": "pomcp",
    "TabularGenerative": "pomcp",
    "POMCPStats": "pomcp",
    "CompiledTabularSearch": "pomcp",
    # rollout
    "WorldTables": "rollout",
    "world_tables": "rollout",
    "RolloutResult": "rollout",
    "rollout_python": "rollout",
    "rollout_torch": "rollout",
    "rollout_env": "rollout",
    "tabular_model": "rollout",
    "seed_streams": "rollout",
    "policy_arrays": "rollout",
    # sarsop_policy
    "SarsopPolicy": "sarsop_policy",
    "read_sarsop_policy": "sarsop_policy",
    "read_policy": "sarsop_policy",
    "write_policy": "sarsop_policy",
    "format_policy": "sarsop_policy",
    "simulated_value": "sarsop_policy",
    "policy_value": "sarsop_policy",
    "MAX_POLICY_BYTES": "sarsop_policy",
    # value_iteration
    "ValueIterationResult": "value_iteration",
    "NotConvergedError": "value_iteration",
    "one_value_iteration": "value_iteration",
    "policy_iteration": "value_iteration",
    "mdp_upper_margin": "value_iteration",
    "evaluate_policy": "value_iteration",
    "expected_return": "value_iteration",
    "qmdp_action": "value_iteration",
    "QMDPPolicy": "value_iteration",
    "StatePolicyAgent": "value_iteration",
    "OracleRollouts": "value_iteration",
    "simulate_state_policy": "value_iteration",
}

__all__ = list(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
