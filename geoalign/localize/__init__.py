"""The learned localizer: samples, model, matching, training, inference, NCC baseline.

See docs/localizer.md. Submodules import torch; this package file imports nothing heavy.
"""
