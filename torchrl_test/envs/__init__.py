"""The furniture-assembly cell: furniture specs, the MuJoCo scene, the task and its env wrappers."""

import ctypes.util as _ctypes_util
import os as _os

# Headless by default: pick an offscreen OpenGL backend before dm_control chooses one (it would
# try GLFW and warn without a display). Physics never needs one; rendering does.
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY"):
    if _ctypes_util.find_library("EGL"):
        _os.environ["MUJOCO_GL"] = "egl"
    elif _ctypes_util.find_library("OSMesa"):
        _os.environ["MUJOCO_GL"] = "osmesa"
    else:
        _os.environ["MUJOCO_GL"] = "disable"

from torchrl_test.envs.cell import AssemblyCell, CellConfig  # noqa: E402
from torchrl_test.envs.furniture import (  # noqa: E402
    FurnitureSpec,
    Hole,
    furniture_names,
    get_furniture,
    register_furniture,
)
from torchrl_test.envs.safety import SafetyRule  # noqa: E402
from torchrl_test.envs.task import OneLegAssembly, TaskConfig  # noqa: E402
from torchrl_test.envs.torchrl_env import FurnitureEnv  # noqa: E402

__all__ = [
    "AssemblyCell", "CellConfig", "FurnitureEnv", "FurnitureSpec", "Hole", "OneLegAssembly", "SafetyRule",
    "TaskConfig", "furniture_names", "get_furniture", "register_furniture",
]
from torchrl_test.envs.dm_env import FurnitureDmEnv  # noqa: E402
from torchrl_test.envs.gym_env import FurnitureGymEnv, register_gymnasium_envs  # noqa: E402

register_gymnasium_envs()
__all__ += ["FurnitureDmEnv", "FurnitureGymEnv", "register_gymnasium_envs"]
