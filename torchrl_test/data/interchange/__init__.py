"""The offline dataset in other libraries' formats: Minari (both ways) and LeRobot's v3.0 layout.

:func:`export_minari` and :func:`import_minari` round-trip a dataset directory through a Minari
dataset (the same rows and checksums); :func:`minari_replay_buffer` reads any Minari dataset
into a TorchRL replay buffer whose episodes ``SliceSampler(traj_key="episode")`` samples;
:func:`export_lerobot` writes LeRobot's layout and :func:`load_lerobot` reads it back. The
packages are optional extras (``pip install 'torchrl_test[minari,lerobot]'``), imported when a
function needs them. ``python -m recipes.export`` runs the exports from the command line.
"""

from torchrl_test.data.interchange.lerobot import export_lerobot, load_lerobot  # noqa: F401
from torchrl_test.data.interchange.minari import (  # noqa: F401
    MINARI_FORMATS,
    MinariStream,
    check_dataset_id,
    export_minari,
    import_minari,
    minari_key_map,
    minari_replay_buffer,
    minari_to_tensordict,
    open_minari,
)
