"""Batch keys and fixed sizes shared by the data side and the policies.

A batch served by `DemoDataModule` is a dict with these keys (B: batch, T_o: observation horizon,
T_a: action horizon, S: the policy's image size):

- ``IMAGES``: dict camera -> uint8 (B, T_o, 3, S, S), RGB, augmented during training.
- ``DEPTH``: dict camera -> float32 (B, T_o, H, W), metres, full resolution (only when requested).
- ``INTRINSICS``: dict camera -> float32 (B, 3, 3) (only with depth).
- ``EXTRINSICS``: dict camera -> float32 (B, 4, 4) camera-to-robot-base (depth cameras and the action
  frame, when known).
- ``PROPRIO``: float32 (B, T_o, 10), normalized like the actions.
- ``ACTION``: float32 (B, T_a, 10), normalized (cage.data.actions.ActionCodec).
- ``ACTION_IS_PAD``: bool (B, T_a), True where the window ran past the episode end.
- ``REFERENCE_POSE``: float32 (B, 4, 4), absolute TCP pose at the last observation step, in the robot
  frame, or in the camera frame named by the policy's ``DataSpec.action_frame`` (as proprio and actions).
- ``EPISODE_INDEX``, ``FRAME_INDEX``: int64 (B,), where the window's last observation comes from.

With augmentation after the transfer to the device (``DemoDataModule(augment_on="device")``), a training
batch leaves the loader with ``IMAGES`` at the stored side R (B, T_o, 3, R, R) and ``AUGMENT_SEED``, a list
of B Python ints; `DemoDataModule.on_after_batch_transfer` augments and crops them to S and drops the key.
"""

from typing import Literal

IMAGES = "images"
DEPTH = "depth"
INTRINSICS = "intrinsics"
EXTRINSICS = "extrinsics"
PROPRIO = "proprio"
ACTION = "action"
ACTION_IS_PAD = "action_is_pad"
REFERENCE_POSE = "reference_pose"
EPISODE_INDEX = "episode_index"
FRAME_INDEX = "frame_index"
AUGMENT_SEED = "augment_seed"

# xyz (3) + rot6d (6) + gripper width (1), for both actions and proprioception.
ACTION_DIM = 10
PROPRIO_DIM = 10

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# The resolved training config of a run, in its run folder and in every policy folder exported from it.
CONFIG_FILENAME = "config.yaml"

# The official evaluation's schedule (eval.py + eval-cage.yaml): a prediction every 4 control steps, the
# first 12 steps of each chunk in the temporal ensemble, with these coefficients (translation, rotation,
# width).
INFERENCE_INTERVAL = 4
ENSEMBLE_HORIZON = 12
ENSEMBLE_K = (0.05, 0.05, -0.1)
# One coefficient for all three groups, or one per group (None: no averaging there, the newest chunk's).
EnsembleK = float | tuple[float | None, float | None, float | None]

# The simulated benchmark's physics (cage.sim), recorded in every simulated evaluation's settings and part
# of a study member's fingerprint: success rates of two revisions are not comparable. 2: the fingers'
# travel limits are stiff (`cage.sim.scene.FINGER_LIMIT_SOLREF`); under 1 a policy could drag them off the
# palm and hook the cup on one.
SIMULATOR_REVISION = 2
# The `source.generator` of the shard sets `cage data generate` writes from the simulator's experts.
SIM_GENERATOR = "cage.sim"

# The official deployment's ready pose: xyz (0.4, 0, 0.22) m in the robot base frame, the tool pointing
# down (R = diag(-1, 1, -1), as rot6d), the gripper open 8 cm.
READY_POSE = (0.4, 0.0, 0.22, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
READY_WIDTH = 0.08

# The precisions a prediction runs in, by Lightning's names (``trainer.precision``): float32, bf16 autocast.
InferencePrecision = Literal["32-true", "bf16-mixed"]
