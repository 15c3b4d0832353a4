"""Analytic triggering rules of the paper as SB3-style policies."""
