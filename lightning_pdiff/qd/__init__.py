"""Quality-Diversity tools: the archive generator (CMA-MAE or MAP-Elites Iso+LineDD) and the behaviour labeller."""
