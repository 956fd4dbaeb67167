"""Lightning callbacks of lightning_pdiff (installed as the top-level ``callbacks`` package)."""
