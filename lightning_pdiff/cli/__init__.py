"""The ``pdiff`` command line."""
