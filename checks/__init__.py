"""Posterior predictive checks for factor models (Wang & Blei 2019)."""
