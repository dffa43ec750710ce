"""The learned localizer: samples, model, matching, training, inference, baseline, evaluation.

See docs/localizer.md. Submodules import torch; this package file imports nothing heavy.
"""
