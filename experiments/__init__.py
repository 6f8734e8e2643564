"""Each thesis table or figure as a typed config plus a function (``ignota.experiments``)."""
