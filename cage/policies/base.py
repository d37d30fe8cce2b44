"""DiffusionPolicy: the LightningModule every policy subclasses.

It owns what is the same for CAGE, DP and RISE-lite: the DDIM noise schedule, the epsilon loss, the
denoising loop, the action codec (normalization restored from the checkpoint), optimizers and
schedules, `predict_action` in the robot frame, and `save_pretrained` / `from_pretrained` (the folder
format lives in `cage.policies.folder`; the deployment speed-ups in `cage.policies.inference`).
A subclass says what it observes (`data_spec`), how it encodes observations and how it predicts noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, get_args

import lightning.pytorch as pl
import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler
from diffusers.optimization import get_cosine_schedule_with_warmup
from torch import nn
from torchmetrics import MeanMetric

from cage import constants as K
from cage.data.actions import ActionCodec, Representation, change_frame, invert_pose, pose10_to_matrix
from cage.data.augment import FrameResize
from cage.data.observation import camera_extrinsics, observation_batch
from cage.data.spec import DataSpec
from cage.policies.folder import jsonable_config, load_policy, per_axis_reach, save_policy
from cage.policies.inference import InferenceSpeedups
from cage.policies.metrics import ACTION_ERRORS, pose_errors
from cage.policies.optim import WeightDecayRule, parameter_groups

CHECKPOINT_MANIFEST_KEY = "cage_data_manifest"  # the training data's manifest inside a checkpoint


class DiffusionPolicy(InferenceSpeedups, pl.LightningModule):
    """Shared training, sampling and export logic of the diffusion policies.

    Args:
        cameras: cameras the policy observes, in encoding order.
        obs_horizon: T_o, observation steps per prediction.
        action_horizon: T_a, predicted action steps.
        action_representation: "relative" to the last observed TCP pose, "absolute", or
            "relative_normalized" (the official code's, for imported checkpoints: `ActionCodec`).
        image_size: side of the square image crop the encoder sees.
        resize_size: side frames are resized to before cropping (256 for a 224 crop).
        frame_resize: how `predict_action` turns raw frames into the crop: "square_first" (as in
            training) or "shorter_side" (the official CAGE inference; for imported checkpoints).
        num_train_timesteps: diffusion steps in training (official CAGE: 100).
        num_inference_steps: DDIM steps when sampling actions (official CAGE evaluation: 16).
        beta_schedule: diffusers beta schedule (official: "squaredcos_cap_v2").
        lr: peak learning rate of AdamW.
        weight_decay: AdamW weight decay of the parameters that ``weight_decay_rule`` picks.
        weight_decay_rule: "matrices": the Linear and convolution weight matrices only, no norms, biases
            or embeddings; "all": every trainable parameter, as the official CAGE code (`parameter_groups`).
        betas: AdamW betas.
        warmup_steps: linear warm-up steps of the cosine schedule.
        encoder_lr_ratio: learning-rate factor for the image encoder's trainable weights.
    """

    def __init__(
        self,
        cameras: Sequence[str] = ("fixed", "in_hand"),
        obs_horizon: int = 4,
        action_horizon: int = 20,
        action_representation: Representation = "relative",
        image_size: int = 224,
        resize_size: int = 256,
        frame_resize: FrameResize = "square_first",
        num_train_timesteps: int = 100,
        num_inference_steps: int = 16,
        beta_schedule: str = "squaredcos_cap_v2",
        lr: float = 1e-4,
        weight_decay: float = 1e-2,
        weight_decay_rule: WeightDecayRule = "matrices",
        betas: tuple[float, float] = (0.9, 0.999),
        warmup_steps: int = 500,
        encoder_lr_ratio: float = 1.0,
    ) -> None:
        super().__init__()
        if num_inference_steps < 1 or num_inference_steps > num_train_timesteps:
            raise ValueError(
                f"need 1 <= num_inference_steps <= num_train_timesteps, got {num_inference_steps=}"
            )
        if weight_decay_rule not in get_args(WeightDecayRule):
            raise ValueError(
                f"weight_decay_rule must be one of {get_args(WeightDecayRule)}, got {weight_decay_rule!r}"
            )
        self.cameras = tuple(cameras)
        self.obs_horizon = obs_horizon
        self.action_horizon = action_horizon
        self.image_size = image_size
        self.resize_size = resize_size
        self.frame_resize = frame_resize
        self.num_inference_steps = num_inference_steps
        self.lr, self.weight_decay, self.betas = lr, weight_decay, tuple(betas)
        self.weight_decay_rule = weight_decay_rule
        self.warmup_steps, self.encoder_lr_ratio = warmup_steps, encoder_lr_ratio
        # Values from the official CAGE code; the other arguments stay diffusers defaults
        # (clip_sample=True, set_alpha_to_one=True), as there. Never rely on diffusers' own defaults
        # (1000 steps, linear): they are not the paper's.
        self.noise_scheduler = DDIMScheduler(
            num_train_timesteps=num_train_timesteps,
            beta_start=1e-4,
            beta_end=0.02,
            beta_schedule=beta_schedule,
            prediction_type="epsilon",
        )
        # Sampling's own copy: set_timesteps changes a scheduler's state, training's must stay as is.
        self.sampling_scheduler = DDIMScheduler.from_config(self.noise_scheduler.config)
        self.action_codec = ActionCodec(action_representation)
        self.data_manifest: dict[str, Any] | None = None
        self.init_speedups()
        # Means over every validation / test sample of all ranks (torchmetrics syncs them under DDP); their
        # states are not persistent, so weights and checkpoints are unchanged.
        self.val_errors = nn.ModuleDict({name: MeanMetric() for name in ACTION_ERRORS})
        self.test_errors = nn.ModuleDict({name: MeanMetric() for name in ACTION_ERRORS})

    # ----------------------------------------------------------------------------------------------
    # What a subclass provides
    # ----------------------------------------------------------------------------------------------

    @property
    def data_spec(self) -> DataSpec:
        """What this policy consumes; the data module serves exactly this."""
        return DataSpec(
            cameras=self.cameras,
            obs_horizon=self.obs_horizon,
            action_horizon=self.action_horizon,
            image_size=self.image_size,
            resize_size=self.resize_size,
            action_representation=self.action_codec.representation,
            frame_resize=self.frame_resize,
        )

    def encode_observations(self, batch: dict[str, Any]) -> torch.Tensor:
        """Observation batch -> the condition of the noise predictor."""
        raise NotImplementedError

    def predict_noise(
        self, noisy_actions: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor, batch: dict[str, Any]
    ) -> torch.Tensor:
        """(B, T_a, 10) noisy actions, (B,) diffusion steps -> (B, T_a, 10) predicted noise."""
        raise NotImplementedError

    def fix_condition(self, cond: torch.Tensor) -> Any:
        """The condition as the denoiser takes it at every step of one prediction (`sample_actions`): the
        noise predictor's ``fix_condition`` where it has one, which computes once what is the same at all
        the steps (the Attn-UNet's cross-attention keys and values, the FiLM UNet's projections of the
        observation features); else the condition itself."""
        fix = getattr(getattr(self, "noise_predictor", None), "fix_condition", None)
        return cond if fix is None else fix(cond)

    def encoder_parameters(self) -> list[nn.Parameter]:
        """Trainable parameters of the image encoder (they get `encoder_lr_ratio`)."""
        return []

    def referenced_state_keys(self) -> set[str]:
        """State-dict keys of frozen pretrained weights that are referenced by name, never saved."""
        return set()

    # ----------------------------------------------------------------------------------------------
    # Diffusion
    # ----------------------------------------------------------------------------------------------

    def compute_loss(
        self, batch: dict[str, Any], noise: torch.Tensor | None = None, timesteps: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Epsilon-prediction MSE on the T_a action steps.

        Args:
            batch: ``ACTION`` (B, T_a, 10) normalized actions plus the observations the policy reads.
            noise: (B, T_a, 10) noise to add; None draws it (given, losses of two batches pair up).
            timesteps: (B,) diffusion steps; None draws them uniformly.
        """
        actions = batch[K.ACTION]
        cond = self.encode_observations(batch)
        if noise is None:
            noise = torch.randn_like(actions)
        if timesteps is None:
            timesteps = torch.randint(
                0, self.noise_scheduler.config.num_train_timesteps, (actions.shape[0],), device=actions.device
            )
        noisy_actions = self.noise_scheduler.add_noise(actions, noise, timesteps)
        return F.mse_loss(self.predict_noise(noisy_actions, timesteps, cond, batch), noise)

    @torch.no_grad()
    def sample_actions(
        self,
        batch: dict[str, Any],
        num_inference_steps: int | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """DDIM sampling of normalized actions (B, T_a, 10) given an observation batch.

        Args:
            batch: the observations the policy reads.
            num_inference_steps: DDIM steps (default: the policy's ``num_inference_steps``).
            noise: (B, T_a, 10) the initial sample; None draws it (given: reproducible predictions).
        """
        cond = self.encode_observations(batch)
        batch_size, device = cond.shape[0], cond.device
        cond = self.fix_condition(cond)
        shape = (batch_size, self.action_horizon, K.ACTION_DIM)
        if noise is not None and tuple(noise.shape) != shape:
            raise ValueError(f"noise must have shape {shape} (B, T_a, 10), got {tuple(noise.shape)}")
        scheduler = self.sampling_scheduler
        steps = num_inference_steps or self.num_inference_steps
        if scheduler.num_inference_steps != steps:
            scheduler.set_timesteps(steps)
        # The sample stays float32 under bf16 autocast: DDIM updates are small differences.
        if noise is None:
            actions = torch.randn(shape, device=device)
        else:
            actions = noise.to(device=device, dtype=torch.float32)
        actions = actions * scheduler.init_noise_sigma
        for t in scheduler.timesteps:
            timesteps = torch.full((batch_size,), int(t), device=device, dtype=torch.long)
            predicted = (self.compiled_denoiser or self.predict_noise)(actions, timesteps, cond, batch)
            predicted = predicted.float()
            actions = scheduler.step(predicted, t, actions).prev_sample
        return actions

    @torch.no_grad()
    def predict_action(self, obs: dict[str, Any], noise: torch.Tensor | None = None) -> torch.Tensor:
        """Observations straight from the robot -> an action chunk in the robot frame.

        Args:
            obs: ``IMAGES``: camera -> uint8 (B, T_o, H, W, 3) raw RGB frames (any size; resized and
                centre-cropped here exactly as in validation); ``PROPRIO``: (B, T_o, 10) absolute TCP
                poses (xyz, rot6d, width) in the robot frame, the last one being the current state (a
                policy that reads no proprioception and predicts absolute poses does without); for the
                ``data_spec.depth_cameras``: ``DEPTH`` camera -> (B, T_o, H, W) metres at full resolution
                and ``INTRINSICS`` camera -> (B, 3, 3); optionally ``EXTRINSICS`` camera -> (B, 4, 4)
                camera-to-base, which overrides the training data's calibration of ``data_spec.action_frame``.
            noise: (B, T_a, 10) DDIM's initial sample (`sample_actions`); None draws it.

        Returns:
            (B, T_a, 10) absolute target poses (xyz, rot6d, width) in the robot frame.
        """
        spec = self.data_spec
        batch = observation_batch(obs, spec, self.device)
        camera_to_base = self._camera_to_base(obs)  # None: poses in the robot frame
        reference = None
        if K.PROPRIO in obs:
            proprio = torch.as_tensor(obs[K.PROPRIO], dtype=torch.float32, device=self.device)
            if camera_to_base is not None:
                proprio = change_frame(invert_pose(camera_to_base), proprio)
            reference, _ = pose10_to_matrix(proprio[:, -1])
            batch[K.PROPRIO] = self.action_codec.encode(proprio, reference)
        elif spec.proprio or self.action_codec.is_relative:
            raise KeyError("predict_action: observation lacks 'proprio' (the TCP poses this policy needs)")
        with self.precision_region():
            sampled = self.sample_actions(batch, noise=noise)
        actions = self.action_codec.decode(sampled.float(), reference)
        return actions if camera_to_base is None else change_frame(camera_to_base, actions)

    def _camera_to_base(self, source: dict[str, Any]) -> torch.Tensor | None:
        """Extrinsics (B, 4, 4) or (4, 4) of ``data_spec.action_frame``; None for robot-frame poses.

        From ``source`` (a batch or an observation) when it has them, else the training data's manifest.
        """
        frame = self.data_spec.action_frame
        return None if frame is None else camera_extrinsics(source, self.data_manifest, frame, self.device)

    # ----------------------------------------------------------------------------------------------
    # Lightning
    # ----------------------------------------------------------------------------------------------

    def setup(self, stage: str) -> None:
        """Reconcile the normalization bounds of the policy and the data module, in every stage.

        A fit takes the data's bounds; from then on they travel with the checkpoint. The other stages
        (validate, test, predict, also of a policy loaded from a folder) keep the policy's and encode the
        data with them. A checkpoint restored after `setup` (``ckpt_path``, a resumed fit too) brings its
        own bounds to both, before any batch is made (`on_load_checkpoint`).
        """
        datamodule = self._datamodule()
        codec = getattr(datamodule, "action_codec", None)
        if codec is None:
            return
        if codec.representation != self.action_codec.representation:
            raise ValueError(
                f"data module encodes {codec.representation!r} actions, policy expects "
                f"{self.action_codec.representation!r}"
            )
        if stage == "fit":  # a resumed fit's checkpoint overrides these when it is restored
            _copy_bounds(codec, self.action_codec)
            self.data_manifest = getattr(datamodule, "manifest", None)
        else:
            _copy_bounds(self.action_codec, codec)

    def _datamodule(self) -> Any:
        return getattr(self.trainer, "datamodule", None) if self._trainer is not None else None

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        loss = self.compute_loss(batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=batch[K.ACTION].shape[0])
        self.log("train/lr", self.trainer.optimizers[0].param_groups[0]["lr"], batch_size=1)
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        batch_size = batch[K.ACTION].shape[0]
        self.log("val/loss", self.compute_loss(batch), prog_bar=True, sync_dist=True, batch_size=batch_size)
        self._log_errors("val", self.val_errors, batch)

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self._log_errors("test", self.test_errors, batch)

    def _log_errors(self, stage: str, metrics: nn.ModuleDict, batch: dict[str, Any]) -> None:
        for name, values in self.action_errors(self.sample_actions(batch), batch).items():
            metrics[name].update(values)
            self.log(f"{stage}/{name}", metrics[name])  # the metric weighs by its own sample count

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        return self._decode_to_robot_frame(self.sample_actions(batch), batch)

    def _decode_to_robot_frame(self, normalized: torch.Tensor, batch: dict[str, Any]) -> torch.Tensor:
        """Normalized (B, T, 10) poses of a data-module batch -> absolute robot-frame poses (B, T, 10)."""
        poses = self.action_codec.decode(normalized.float(), batch[K.REFERENCE_POSE])
        camera_to_base = self._camera_to_base(batch)
        return poses if camera_to_base is None else change_frame(camera_to_base, poses)

    def action_errors(self, sampled: torch.Tensor, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        """Per-sample errors (B,) of sampled actions against the demonstration, in the robot frame
        (`pose_errors`)."""
        predicted = self._decode_to_robot_frame(sampled, batch)
        return pose_errors(predicted, self._decode_to_robot_frame(batch[K.ACTION], batch))

    def configure_optimizers(self) -> dict[str, Any]:
        rates = (self.lr, self.weight_decay, self.encoder_lr_ratio, self.weight_decay_rule)
        param_groups = parameter_groups(self, self.encoder_parameters(), *rates)
        # The fused kernel: one pass over every tensor (AdamW's per-tensor loop cost 29 ms a step on 2 CPU
        # cores, fused 8 ms). Lightning refuses gradient clipping with it under mixed precision (it unscales
        # inside its step), so mixed-precision fits keep the default.
        fused = self.trainer.precision in ("32-true", "64-true") and all(
            p.device.type in ("cpu", "cuda") for group in param_groups for p in group["params"]
        )
        optimizer = torch.optim.AdamW(param_groups, lr=self.lr, betas=self.betas, fused=fused)
        estimated = self.trainer.estimated_stepping_batches
        if not math.isfinite(estimated):  # max_epochs -1 and max_steps -1 (a fit bounded by max_time only)
            raise ValueError(
                "the cosine schedule needs the fit's length: set trainer.max_epochs or trainer.max_steps "
                "(a fit bounded only by trainer.max_time has none)"
            )
        total_steps = max(int(estimated), 1)
        scheduler = get_cosine_schedule_with_warmup(
            optimizer, min(self.warmup_steps, total_steps), total_steps
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Frozen pretrained weights are loaded by name in __init__; copying them into every
        # checkpoint would add ~1.2 GB (DINOv2-L) per file, twice with EMA.
        for key in ("state_dict", "current_model_state"):
            if key in checkpoint:
                for name in self.referenced_state_keys():
                    checkpoint[key].pop(name, None)
        if self.data_manifest is not None:  # JSON-like, so weights_only loading reads it back
            checkpoint[CHECKPOINT_MANIFEST_KEY] = self.data_manifest

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Put the referenced weights back so that loading stays strict for everything else.
        own = self.state_dict()
        for key in ("state_dict", "current_model_state"):
            if key in checkpoint:
                per_axis_reach(checkpoint[key])
                for name in self.referenced_state_keys():
                    checkpoint[key].setdefault(name, own[name])
        if self.data_manifest is None:
            self.data_manifest = checkpoint.get(CHECKPOINT_MANIFEST_KEY)
        # The checkpoint's bounds win over the data module's (restored after `setup`, before any batch).
        codec = getattr(self._datamodule(), "action_codec", None)
        state = checkpoint.get("state_dict", {})
        if codec is not None and "action_codec.workspace_low" in state:
            codec.set_bounds(
                state["action_codec.workspace_low"].tolist(),
                state["action_codec.workspace_high"].tolist(),
                float(state["action_codec.width_max"]),
                state["action_codec.reach"],
            )

    # ----------------------------------------------------------------------------------------------
    # Export (the folder format: `cage.policies.folder`)
    # ----------------------------------------------------------------------------------------------

    def policy_config(self) -> dict[str, Any]:
        """class_path + init_args that rebuild this policy (from the saved hyper-parameters)."""
        init_args = {k: v for k, v in dict(self.hparams).items() if not k.startswith("_")}
        cls = type(self)
        return {"class_path": f"{cls.__module__}.{cls.__qualname__}", "init_args": jsonable_config(init_args)}

    def save_pretrained(self, folder: str | Path, extra_files: dict[str, str] | None = None) -> Path:
        """Write a self-describing policy folder, atomically (`cage.policies.folder.save_policy`)."""
        return save_policy(self, folder, extra_files)

    @classmethod
    def from_pretrained(
        cls, folder: str | Path, map_location: str | torch.device = "cpu", inference: bool = True
    ) -> DiffusionPolicy:
        """Rebuild a policy exported by `save_pretrained` (no pickle: JSON + safetensors only).

        Args:
            folder: the exported policy folder.
            map_location: device to load onto.
            inference: put the policy in eval mode and call `prepare_for_inference` (merges LoRA).
        """
        return load_policy(folder, cls, map_location, inference)


def _copy_bounds(source: ActionCodec, target: ActionCodec) -> None:
    target.set_bounds(
        source.workspace_low.tolist(),
        source.workspace_high.tolist(),
        float(source.width_max),
        source.reach.tolist(),
    )
