"""Lightning callbacks of lightning_pdiff (installed as the top-level ``callbacks`` package)."""

from callbacks.rollout import RolloutEvaluation, RolloutPolicySource, elite_batch

__all__ = ["RolloutEvaluation", "RolloutPolicySource", "elite_batch"]
