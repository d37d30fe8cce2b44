"""`cage deploy --robot sim`: the runtime end to end against the simulator, judged by the task's stages."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from cage.constants import InferencePrecision
from cage.deploy.hardware import SimRig
from cage.deploy.inference_process import InferenceProcess
from cage.deploy.runtime import DeployConfig, run_loop
from cage.evaluation.ensemble import check_schedule
from cage.utils import write_atomic


def deploy_sim(
    policy_folder: str | Path,
    task: str = "transport",
    level: str = "L0",
    seed: int = 0,
    device: str = "cpu",
    threads: int = 1,
    compile_denoiser: bool = False,
    precision: InferencePrecision = "32-true",
    max_steps: int | None = None,
    out: str = "outputs/deploy",
    config: DeployConfig | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Run a policy folder through the deployment runtime on the simulated rig.

    Args:
        policy_folder: a folder written by ``DiffusionPolicy.save_pretrained``.
        task: the simulator's task.
        level: the level the scene is built at.
        seed: the object positions.
        device: torch device of the inference process.
        threads: torch threads of the inference process.
        compile_denoiser: compile the denoiser in the inference process before the loop starts (CUDA graphs
            on a GPU).
        precision: float32 ("32-true") or bf16 autocast ("bf16-mixed": native on GPUs from Ampere on and
            CPUs with AVX-512 BF16 or AMX; `DiffusionPolicy.set_inference_precision`).
        max_steps: ticks before the session ends (default: ``config.max_steps`` if set, else the task's).
        out: folder of ``deploy_log.json``.
        config: the loop's settings (rate, prediction interval, deadline, ensemble, ready pose).
        overwrite: replace the ``deploy_log.json`` of an earlier session in ``out``.

    Returns:
        The ``deploy_log.json`` document: the log, its summary, and the stages the task reached.
    """
    from cage.evaluation.control import PostProcess
    from cage.evaluation.recorded import recorded_image_size
    from cage.policies.folder import MANIFEST_NAME, NORMALIZER_NAME, policy_on_meta
    from cage.sim import task_spec
    from cage.utils import read_json_object, refuse_to_replace

    path = Path(out) / "deploy_log.json"
    refuse_to_replace(path, overwrite, "the log of a deployment session")
    folder = Path(policy_folder)
    meta = policy_on_meta(folder)  # the inference process reads the weights, once
    bounds = read_json_object(folder / NORMALIZER_NAME)
    manifest = read_json_object(folder / MANIFEST_NAME) if (folder / MANIFEST_NAME).is_file() else None
    postprocess = PostProcess.for_bounds(bounds, meta.data_spec.action_frame, manifest)
    settings = asdict(config) if config is not None else {}
    settings["max_steps"] = max_steps or settings.get("max_steps") or task_spec(task).max_steps
    config = DeployConfig(**settings)
    try:  # a prediction every inference_interval ticks must reach the next one, as in `cage evaluate`
        check_schedule(config.inference_interval, min(config.ensemble_horizon, meta.action_horizon))
    except ValueError as exc:
        raise ValueError(f"{folder}: T_a = {meta.action_horizon} predicted steps: {exc}") from None
    # Frames as training saw them: the recorded size, through the shards' JPEG codec.
    size = recorded_image_size(manifest, meta.cameras) or meta.resize_size
    rig = SimRig(task, level, size, seed, jpeg_quality=(manifest or {}).get("jpeg_quality"))
    try:
        if missing := [name for name in meta.cameras if name not in rig.cameras]:
            rendered = sorted(rig.cameras)
            raise ValueError(
                f"{folder}: the policy observes cameras {missing}, the simulator renders {rendered}"
            )
        cameras = {name: rig.cameras[name] for name in meta.cameras}
        inference = InferenceProcess(
            folder, device, threads, compile_denoiser=compile_denoiser, precision=precision
        )
        try:
            log = run_loop(
                rig.robot, rig.gripper, cameras, inference, meta.obs_horizon, config, postprocess,
                done=lambda: rig.env.success, depth_cameras=meta.data_spec.depth_cameras,
            )  # fmt: skip
        finally:
            inference.close()
        stages = rig.stages()
    finally:
        rig.close()
    document = {
        "task": task, "level": level, "seed": seed, "precision": precision, "stages": stages,
        **log.to_json(config),
    }  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(document, indent=2).encode())
    return {**document, "log_file": str(path)}
