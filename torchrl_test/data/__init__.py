"""Demonstrations, the offline dataset and its samplers."""

from torchrl_test.data.samplers import ContextWindowSampler, as_windows  # noqa: E402, F401
