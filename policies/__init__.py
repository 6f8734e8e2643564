"""Acting: planners (value iteration, exact POMDP value iteration, lookahead, HSVI), FSC
modules, rollouts, GAPS and population annealing (``ignota.policies``)."""
