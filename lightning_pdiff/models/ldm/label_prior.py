"""Text through measures: a label prior in front of a measure-conditioned diffusion model.

A text LDM must learn, from one label per elite, which of the many elites sharing a label to generate; a
measure LDM only has to reproduce the elite of the cell it is asked for, and does that far more accurately
(docs/composition.md). :class:`TextViaMeasures` chains the two halves of that problem:

1. :class:`LabelMeasurePrior`, ``p(measures | label)``: the measures of the archive's elites that carry the label
   (the empirical distribution of the training data, the distribution a text model is trained to learn), one
   of them drawn per request;
2. the measure LDM generates a policy for those measures.

The pair is a text-conditioned generator (:class:`~lightning_pdiff.models.protocols.PolicyGenerator`) and a
:class:`~lightning_pdiff.models.protocols.PolicySource`, so ``pdiff evaluate reconstruct`` and ``pdiff evaluate
compose`` score it exactly as they score a text LDM (``--text-via-measures``). It knows only the labels of its
archive: a request for another text is refused with the labels it knows.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from lightning_pdiff.models.protocols import GeneratedPolicies, Policies


class LabelMeasurePrior:
    """``p(measures | label)`` as the measures of the elites carrying each label.

    Args:
        labels: One label per elite.
        measures: ``(N, k)`` the elites' measures.

    Raises:
        ValueError: the two disagree in length, no labels, or non-finite measures.
    """

    def __init__(self, labels: Sequence[str], measures: np.ndarray | torch.Tensor) -> None:
        m = np.asarray(measures.detach().cpu() if isinstance(measures, torch.Tensor) else measures, dtype=np.float32)
        if m.ndim != 2 or len(m) != len(labels):
            raise ValueError(f"{len(labels)} labels for measures of shape {tuple(m.shape)}")
        if not len(labels):
            raise ValueError("a label prior needs at least one labelled elite")
        if not np.isfinite(m).all():
            raise ValueError("the elites' measures hold non-finite values")
        self.measures = m
        names = np.asarray([str(t) for t in labels], dtype=object)
        self.rows: dict[str, np.ndarray] = {t: np.flatnonzero(names == t) for t in sorted(set(names.tolist()))}

    @property
    def labels(self) -> list[str]:
        """The distinct labels it can answer, sorted."""
        return list(self.rows)

    def sample(self, texts: Sequence[str], seed: int | None = 0) -> np.ndarray:
        """``(B, k)`` measures: for each text, those of one elite carrying it, drawn with ``seed``.

        Raises:
            ValueError: a text that no elite carries.
        """
        rng = np.random.default_rng(seed)
        out = np.empty((len(texts), self.measures.shape[1]), dtype=np.float32)
        for i, text in enumerate(texts):
            rows = self.rows.get(str(text))
            if rows is None:
                known = ", ".join(repr(t) for t in self.labels[:4])
                raise ValueError(f"no archive elite has the label {str(text)!r}; the label prior knows "
                                 f"{len(self.rows)} labels, e.g. {known}")
            out[i] = self.measures[rng.choice(rows)]
        return out


class TextViaMeasures:
    """A text-conditioned generator made of a :class:`LabelMeasurePrior` and a measure-conditioned LDM.

    Args:
        model: A :class:`~lightning_pdiff.models.ldm.LatentDiffusionModule` conditioned on measures.
        prior: The label prior (from the archive the model was trained on, or one labelled like it).

    Raises:
        ValueError: the model is not conditioned on measures, or the prior has another number of measures.
    """

    conditioning = "text"

    def __init__(self, model: Any, prior: LabelMeasurePrior) -> None:
        if str(model.hparams.conditioning) != "measures":
            raise ValueError(f"text through measures needs a measure-conditioned model, not a "
                             f"{model.hparams.conditioning}-conditioned one")
        if prior.measures.shape[1] != int(model.hparams.measure_dim):
            raise ValueError(f"the labelled archive has {prior.measures.shape[1]} measures, the model "
                             f"{model.hparams.measure_dim}")
        self.model, self.prior = model, prior

    @property
    def policy_spec(self) -> Any:
        return self.model.policy_spec

    def generate(
        self,
        measures: torch.Tensor | np.ndarray | None = None,
        texts: Sequence[str] | None = None,
        *,
        guidance_scale: float | None = None,
        num_steps: int | None = None,
        sampler: str | None = None,
        seed: int | None = 0,
    ) -> GeneratedPolicies:
        """One policy per text: measures drawn from the prior (with ``seed``), then the measure LDM."""
        if texts is None or measures is not None:
            raise ValueError("text through measures is conditioned on texts only")
        targets = torch.from_numpy(self.prior.sample(texts, seed))
        return self.model.generate(measures=targets, guidance_scale=guidance_scale, num_steps=num_steps,
                                   sampler=sampler, seed=seed)

    def make_policies(self, elites: Mapping[str, Any], seed: int, guidance_scale: float | None = None,
                      num_steps: int | None = None, sampler: str | None = None) -> Policies:
        """One policy per elite, generated from its label (``elites["label"]``)."""
        if "label" not in elites:
            raise ValueError("text through measures needs the elites' labels (pass --labels)")
        out = self.generate(texts=list(elites["label"]), guidance_scale=guidance_scale, num_steps=num_steps,
                            sampler=sampler, seed=seed)
        return out.params, out.obs_mean, out.obs_var
