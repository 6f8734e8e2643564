"""ignota: learning and acting in unknown, partially observable worlds.

The library installs as one import package with four subpackages, in the order
imports flow: ``ignota.models`` (worlds and priors) <- ``ignota.inference``
(posteriors) <- ``ignota.policies`` (acting) <- ``ignota.experiments`` (the
thesis' tables and figures).
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
