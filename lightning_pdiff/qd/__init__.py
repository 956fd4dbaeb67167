"""Quality-Diversity tools: the MAP-Elites archive generator (and, later, the behaviour labeller)."""
