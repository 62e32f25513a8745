"""Experiments over many runs: grouped cross-validation and paired comparison of two of them."""
