"""The simulated tabletop benchmark on MuJoCo: scene, tasks, scripted experts, generalization levels.

Modules: `scene` (MJCF templates), `physics` (the compiled scene at run time), `render` (headless
rendering), `env` (`TabletopEnv`, the API of docs/sim-contract.md), `tasks` (one module per task),
`experts` (scripted experts), `levels` + ``levels/default.yaml`` (appearance per level as data),
`textures` (procedural table textures), `geometry` (pose helpers).

Importing ``cage.sim`` sets ``MUJOCO_GL`` to a headless backend unless the user has set it.
"""

from cage.sim.render import select_gl_backend

select_gl_backend()

from cage.sim.env import CAMERAS, TabletopEnv  # noqa: E402  (the backend must be chosen first)
from cage.sim.experts import expert_path  # noqa: E402
from cage.sim.levels import Level, load_levels  # noqa: E402
from cage.sim.tasks import TASKS, TaskSpec, sample_init, task_spec  # noqa: E402

__all__ = [
    "CAMERAS",
    "TASKS",
    "Level",
    "TabletopEnv",
    "TaskSpec",
    "expert_path",
    "load_levels",
    "sample_init",
    "task_spec",
]
