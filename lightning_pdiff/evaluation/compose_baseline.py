"""The archive baseline: composition answered by the archive's own elites (:class:`ArchiveBaseline`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

    from lightning_pdiff.archive import Archive
    from lightning_pdiff.models.protocols import GeneratedPolicies


class ArchiveBaseline:
    """A :class:`~lightning_pdiff.models.protocols.PolicyGenerator` that answers with the archive's own elites.

    For requested measures it returns the elite nearest in measure space (L2); for a label, an elite carrying
    that label (drawn with the ``seed``, so a repeated label need not give the same elite). Composition on it
    measures what switching between the archive's policies costs, with no model error at all.

    Args:
        archive: The archive (its parameters, normalisers, measures and, for text, labels).
    """

    def __init__(self, archive: Archive) -> None:
        self.archive = archive
        self._measures = np.asarray(archive.measures, dtype=np.float64)
        self._by_label: dict[str, np.ndarray] = {}
        if archive.labels is not None:
            labels = np.asarray(archive.labels, dtype=object)
            for text in set(labels.tolist()):
                self._by_label[text] = np.flatnonzero(labels == text)

    def rows_for(self, measures: np.ndarray | None = None, texts: Sequence[str] | None = None,
                 seed: int | None = 0) -> np.ndarray:
        """Archive rows answering each condition."""
        if measures is not None:
            m = np.asarray(measures, dtype=np.float64).reshape(len(measures), -1)
            dist = ((m[:, None, :] - self._measures[None, :, :]) ** 2).sum(-1)
            return dist.argmin(axis=1)
        if texts is None:
            raise ValueError("ArchiveBaseline.generate needs measures or texts")
        rng = np.random.default_rng(seed)
        rows = []
        for text in texts:
            if text not in self._by_label:
                raise ValueError(f"no archive elite has the label {text!r}")
            rows.append(rng.choice(self._by_label[text]))
        return np.asarray(rows, dtype=np.int64)

    def generate(self, measures: np.ndarray | torch.Tensor | None = None, texts: Sequence[str] | None = None,
                 guidance_scale: float | None = None, num_steps: int | None = None, sampler: str | None = None,
                 seed: int | None = 0) -> GeneratedPolicies:
        import torch

        from lightning_pdiff.models.protocols import GeneratedPolicies

        if measures is not None and hasattr(measures, "detach"):
            measures = measures.detach().cpu().numpy()
        rows = self.rows_for(measures, texts, seed)
        take = lambda a: torch.from_numpy(np.ascontiguousarray(np.asarray(a)[rows], dtype=np.float32))  # noqa: E731
        return GeneratedPolicies(take(self.archive.params), take(self.archive.obs_mean), take(self.archive.obs_var))
