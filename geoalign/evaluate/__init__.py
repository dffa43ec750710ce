"""Metrics, tables, figures and the ablation benchmark (later issues)."""
