"""Policy evaluation: jitted Brax rollouts (:mod:`.evaluator`) and the metrics computed from them."""
