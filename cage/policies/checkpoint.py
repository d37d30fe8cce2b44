"""Lightning checkpoints -> policy folders, so that any checkpoint of a run can be evaluated.

``cage fit`` exports the final (EMA) policy itself (`cage.callbacks.ExportPolicy`); `export_checkpoint`
does the same for a ``*.ckpt`` written during training (``last.ckpt``, ``best.ckpt``, or every
checkpoint of ``ModelCheckpoint(save_top_k=-1, every_n_epochs=N)``), which is how success over
training time is measured: export each, then ``cage evaluate`` each.

A checkpoint is read with ``torch.load(weights_only=True)``: tensors and plain containers only. The
policy is rebuilt from the hyper-parameters LightningCLI stored in it (``_class_path`` plus the
``__init__`` arguments), never from a pickled object.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import torch

from cage import tracking
from cage.constants import CONFIG_FILENAME
from cage.data.manifest import resolve_shards
from cage.policies.base import CHECKPOINT_MANIFEST_KEY, DiffusionPolicy
from cage.policies.folder import CONFIG_NAME, policy_class


def load_checkpoint(
    path: str | Path,
    weights: Literal["average", "current"] = "average",
    shards: str | Path | None = None,
    map_location: str | torch.device = "cpu",
) -> tuple[DiffusionPolicy, dict[str, Any]]:
    """Rebuild the policy of a Lightning checkpoint written by ``cage fit``.

    Args:
        path: the ``.ckpt`` file.
        weights: "average": the EMA weights (what ``cage fit`` validates and exports; the plain
            weights when the run had no EMA); "current": the raw training weights.
        shards: the training shard set, for a checkpoint that predates the data manifest being stored
            in it (the manifest gives cameras' extrinsics to camera-frame policies).
        map_location: device of the rebuilt policy.

    Returns:
        The policy in training mode, and the checkpoint without its weights and optimizer state, plus
        ``averaged``: whether it holds EMA weights besides the training weights.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not a checkpoint of a cage policy, or lacks what was asked for.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # a truncated file, a pickle that needs arbitrary objects, not a checkpoint
        raise ValueError(f"{path}: cannot read as a weights-only Lightning checkpoint: {error}") from None
    hparams = checkpoint.get("hyper_parameters") if isinstance(checkpoint, dict) else None
    if not isinstance(hparams, dict) or "_class_path" not in hparams:
        raise ValueError(
            f"{path}: field 'hyper_parameters._class_path' is missing: not a checkpoint of `cage fit` "
            "(LightningCLI stores the policy class and its arguments there)"
        )
    if "state_dict" not in checkpoint:
        raise ValueError(f"{path}: field 'state_dict' is missing: the checkpoint holds no weights")
    policy_cls = policy_class(hparams["_class_path"], DiffusionPolicy)
    if policy_cls is None:
        raise ValueError(
            f"{path}: hyper_parameters._class_path {hparams['_class_path']!r} is not a DiffusionPolicy"
        )
    try:
        policy = policy_cls(**{k: v for k, v in hparams.items() if not k.startswith("_")})
    except TypeError as error:  # arguments of another version of the class
        raise ValueError(
            f"{path}: field 'hyper_parameters' does not fit {policy_cls.__name__}: {error}"
        ) from None
    if weights == "current":
        state = checkpoint.get("current_model_state", checkpoint["state_dict"])
    elif weights == "average":
        state = checkpoint["state_dict"]  # Lightning's WeightAveraging puts the average here
    else:
        raise ValueError(f"weights must be 'average' or 'current', got {weights!r}")
    policy.on_load_checkpoint({"state_dict": state})  # frozen pretrained weights are not in the file
    missing, unexpected = policy.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"{path}: field 'state_dict' does not match {hparams['_class_path']}: "
            f"missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}"
        )
    if shards is not None:
        policy.data_manifest = resolve_shards(shards).manifest
    else:
        policy.data_manifest = checkpoint.get(CHECKPOINT_MANIFEST_KEY)
    if policy.data_manifest is None and policy.data_spec.action_frame is not None:
        raise ValueError(
            f"{path}: field '{CHECKPOINT_MANIFEST_KEY}' is missing, and {policy_cls.__name__} predicts "
            f"poses in the {policy.data_spec.action_frame!r} camera's frame, whose extrinsics come from the "
            "training data's manifest: pass the training shard set (--shards DIR)"
        )
    info = {
        k: v
        for k, v in checkpoint.items()
        if k not in ("state_dict", "current_model_state", "optimizer_states")
    }
    info["averaged"] = "current_model_state" in checkpoint
    return policy.to(map_location), info


def export_checkpoint(
    ckpt: str | Path,
    out: str | Path | None = None,
    weights: Literal["average", "current"] = "average",
    shards: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the policy folder of a checkpoint, like the one ``cage fit`` exports at its end.

    The folder also holds ``training.json`` (global step, epoch, weights, checkpoint path), the run's
    ``config.yaml`` when the checkpoint sits in its run folder, and ``tracking.json`` when the run was
    tracked, so ``cage evaluate`` records the results on that run at the checkpoint's step.

    Args:
        ckpt: the ``.ckpt`` file.
        out: the folder to write (default: ``policy-step<global step>`` in the run folder, next to
            ``checkpoints/``, which a new export of the checkpoint replaces). A folder is replaced only
            once the new one is complete, and only if it is a policy folder.
        weights: "average" (EMA) or "current" weights; see `load_checkpoint`.
        shards: the training shard set, for checkpoints that do not carry its manifest.
        overwrite: replace an existing policy folder at ``out``.

    Returns:
        The policy folder.
    """
    ckpt = Path(ckpt)
    if out is not None:  # refused before the checkpoint is read
        _check_replaceable(Path(out), overwrite)
    policy, info = load_checkpoint(ckpt, weights, shards)
    step, epoch = int(info.get("global_step", 0)), int(info.get("epoch", 0))
    run_dir = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent
    folder = Path(out) if out is not None else run_dir / f"policy-step{step}"
    if out is None:  # the checkpoint's own export: a new one replaces it
        _check_replaceable(folder, overwrite=True)
    if not info["averaged"]:
        weights = "current"  # trained without EMA: the checkpoint's weights are the training weights
    extra = {tracking.TRAINING_STATE: tracking.training_state_text(step, epoch, weights, str(ckpt.resolve()))}
    if (config := run_dir / CONFIG_FILENAME).is_file():
        extra[CONFIG_FILENAME] = config.read_text()
    if reference := info.get(tracking.CHECKPOINT_RUN_KEY):
        extra[tracking.RUN_REFERENCE] = tracking.run_reference_text(tracking.RunReference(**reference))
    return policy.save_pretrained(folder, extra_files=extra)


def _check_replaceable(folder: Path, overwrite: bool) -> None:
    """An existing ``folder`` is replaced only with ``overwrite``, and only if it is a policy folder
    (`--out runs/` must not delete the runs)."""
    if not folder.exists():
        return
    if not overwrite:
        raise FileExistsError(f"{folder}: exists; pass --overwrite true to replace it, or another --out")
    if not (folder / CONFIG_NAME).is_file():
        raise FileExistsError(f"{folder}: exists and is not a policy folder (no {CONFIG_NAME}): not replaced")
