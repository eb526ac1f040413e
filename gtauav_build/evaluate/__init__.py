"""Evaluation: retrieval and metre-level localization metrics, reports and plots."""
