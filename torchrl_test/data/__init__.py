"""Demonstrations, the offline dataset and its samplers."""
