"""Evaluation: localization and trajectory metrics, truth evaluation of every stage (``truth/``), the localizer evaluation and the ablation benchmark."""
