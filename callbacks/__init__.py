"""Evaluation callbacks run each validation epoch."""
