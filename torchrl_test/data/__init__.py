"""Demonstrations, the offline dataset and its samplers."""

from torchrl_test.data.collect import collect_dataset  # noqa: E402, F401
from torchrl_test.data.dataset import (  # noqa: E402, F401
    DatasetError,
    DatasetWriter,
    dataset_checksum,
    furniture_id,
    load_dataset,
    read_manifest,
)
from torchrl_test.data.episodes import EpisodeRunner, label_episode, task_config  # noqa: E402, F401
from torchrl_test.data.samplers import (  # noqa: E402, F401
    ContextWindowSampler,
    as_windows,
    every_window,
    window_replay_buffer,
)
