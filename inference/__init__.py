"""Posteriors over models: forward-backward, Baum-Welch, variational Bayesian EM, the
Bayes-adaptive baseline and the collapsed Gibbs kernels (``ignota.inference``)."""
