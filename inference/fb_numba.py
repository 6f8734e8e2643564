"""The compiled (numba) forward-backward and Viterbi kernels (they live in
:mod:`ignota.models.hmm_kernels`, beside the model likelihood that also uses them)."""

from ignota.models.hmm_kernels import forward_backward_kernel, viterbi_kernel

__all__ = ["forward_backward_kernel", "viterbi_kernel"]
