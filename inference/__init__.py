"""Posteriors over models: forward-backward, Baum-Welch, variational Bayesian EM, the
Bayes-adaptive baseline and the collapsed Gibbs kernels (``ignota.inference``).

The public names of the submodules are importable from here, loaded on first use (so that
``import ignota.inference`` stays cheap): ``from ignota.inference import ...``. A function named like its
submodule (``vbem``, ``hsvi``, ...) is not among them, since Python binds the submodule to that
name once it is imported: use ``from ignota.inference.vbem import vbem`` for those.
"""

from ignota._lazy import lazy_exports

#: public name -> submodule that defines it (checked against the submodules' ``__all__`` by
#: ``tests/test_package.py``)
_EXPORTS = {
    # bapomdp
    "HyperBelief": "bapomdp",
    "BayesAdaptivePOMDP": "bapomdp",
    "BAPOMDPAgent": "bapomdp",
    "dirichlet_multinomial_log_prob": "bapomdp",
    # baum_welch
    "BoundDecreasedError": "baum_welch",
    "ConvergenceMonitor": "baum_welch",
    "EMResult": "baum_welch",
    "e_step": "baum_welch",
    "m_step": "baum_welch",
    "REWARD_TREATMENTS": "baum_welch",
    "prepare_rewards": "baum_welch",
    "with_known": "baum_welch",
    # conjugate
    "NonConjugateError": "conjugate",
    "DirichletSite": "conjugate",
    "TableRows": "conjugate",
    "ConjugateStructure": "conjugate",
    "read_structure": "conjugate",
    # estep
    "learned_reward": "estep",
    # forward_backward
    "ForwardBackwardResult": "forward_backward",
    "expected_counts": "forward_backward",
    "transition_counts": "forward_backward",
    "check_episode_tensors": "forward_backward",
    "log_likelihood": "forward_backward",
    "choose_method": "forward_backward",
    "METHODS": "forward_backward",
    # viterbi
    "decode": "viterbi",
    # fb_numba
    "forward_backward_kernel": "fb_numba",
    "viterbi_kernel": "fb_numba",
    # fb_scan
    "log_matmul": "fb_scan",
    "scan_log_likelihood": "fb_scan",
    "scan_forward_backward": "fb_scan",
    "step_matrices": "fb_scan",
    # fully_observable
    "observed_counts": "fully_observable",
    "maximum_likelihood": "fully_observable",
    "add_one": "fully_observable",
    "dirichlet_posterior": "fully_observable",
    # gibbs_itm
    "ITMGibbs": "gibbs_itm",
    # gibbs_ptm
    "PTMGibbs": "gibbs_ptm",
    # io
    "save_vbem": "io",
    "load_vbem": "io",
    "save_em": "io",
    "load_em": "io",
    "save_dirichlet": "io",
    "load_dirichlet": "io",
    "save_parameters": "io",
    "load_parameters": "io",
    "save_hyperbelief": "io",
    "load_hyperbelief": "io",
    "save_map_samples": "io",
    "load_map_samples": "io",
    # resumable
    "resumable_vbem": "resumable",
    "resumable_baum_welch": "resumable",
    "data_fingerprint": "resumable",
    # map_gibbs
    "MapData": "map_gibbs",
    "MapState": "map_gibbs",
    "make_data": "map_gibbs",
    "initial_state": "map_gibbs",
    "step": "map_gibbs",
    "log_joint_parts": "map_gibbs",
    "itm_log_conditional": "map_gibbs",
    "MapGibbsKernel": "map_gibbs",
    "run_mcmc": "map_gibbs",
    "blocked_sweep": "map_gibbs",
    "grown_data": "map_gibbs",
    "pair_weights": "map_gibbs",
    "ALLOCATIONS": "map_gibbs",
    "split_merge": "map_gibbs",
    "batched": "map_gibbs",
    "advance": "map_gibbs",
    "BATCH_SWEEPS": "map_gibbs",
    # map_resumable
    "resumable_fit_map": "map_resumable",
    # map_summary
    "MapSummary": "map_summary",
    "adjusted_rand_index": "map_summary",
    "variation_of_information": "map_summary",
    "edge_probabilities": "map_summary",
    "summarise_samples": "map_summary",
    "fit_map": "map_summary",
    "default_split_merge": "map_summary",
    "chain_diagnostics": "map_summary",
    "chain_kernel": "map_summary",
    "map_graph": "map_summary",
    "write_graphml": "map_summary",
    # vbem
    "VBEMResult": "vbem",
    "vb_e_step": "vbem",
    "vb_m_step": "vbem",
    "lower_bound": "vbem",
    "VariationalPosterior": "vbem",
    "model_and_guide": "vbem",
    "DirichletGuide": "vbem",
    "ModelVBEMResult": "vbem",
    "vbem_model": "vbem",
}

__all__ = list(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
