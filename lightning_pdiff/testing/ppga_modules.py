"""Stand-ins with the same module structure as PPGA's ``NormalizeObservation`` (for fixtures only).

Their state dicts have the keys PPGA's pickles hold (``obs_rms.mean``, ``obs_rms.var``), so the readers are
tested against the real layout without depending on PPGA.
"""

from __future__ import annotations

import torch


class RunningMeanStd(torch.nn.Module):
    def __init__(self, shape: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape))
        self.register_buffer("var", torch.ones(shape))
        self.count = 1e-4


class NormalizeObservation(torch.nn.Module):
    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.obs_rms = RunningMeanStd(obs_dim)
