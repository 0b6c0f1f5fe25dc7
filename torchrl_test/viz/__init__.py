"""The episode viewer: one episode of a dataset or of a policy's rollout as a Rerun recording.

``python -m torchrl_test.viz SOURCE [options]`` writes an ``.rrd`` file that Rerun's viewer
opens (``rerun episode.rrd``): the camera frames, each tactile pad's taxel images, the tool pose
and the camera's hole estimate in 3D, the skill timeline, the actions, the reward and the
return-to-go, on a ``step`` timeline (and a ``sim_time`` one for a rollout).

- :mod:`~torchrl_test.viz.recording`: what is logged under which entity path
  (:func:`log_episode`, :func:`write_recording`, :data:`ENTITY_PATHS`) and the rows of a
  recording read back (:func:`read_recording`);
- :mod:`~torchrl_test.viz.sources`: the episode of a dataset (:func:`dataset_episode`) or of a
  policy rolled out on a seeded initial state (:func:`policy_episode`);
- :mod:`~torchrl_test.viz.cli`: the command line.

It needs the Rerun SDK, an optional dependency: ``pip install torchrl_test[rerun]``.
"""

try:
    import rerun as _rerun  # noqa: F401
except ImportError as _err:
    raise ImportError("torchrl_test.viz needs the Rerun SDK (rerun-sdk): pip install torchrl_test[rerun]") from _err

from torchrl_test.viz.recording import (  # noqa: E402
    ACTION_NAMES,
    APPLICATION_ID,
    ENTITY_PATHS,
    PAD_NAMES,
    SKILL_COLORS,
    episode_blueprint,
    log_episode,
    read_recording,
    write_recording,
)
from torchrl_test.viz.sources import (  # noqa: E402
    RecordedEpisode,
    dataset_episode,
    policy_episode,
    rollout_episode,
)

__all__ = ["ACTION_NAMES", "APPLICATION_ID", "ENTITY_PATHS", "PAD_NAMES", "SKILL_COLORS", "RecordedEpisode",
           "dataset_episode", "episode_blueprint", "log_episode", "policy_episode", "read_recording", "rollout_episode",
           "write_recording"]
