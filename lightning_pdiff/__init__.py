"""lightning_pdiff: distil a Quality-Diversity archive of policies into one generative model."""

__version__ = "0.1.0"
