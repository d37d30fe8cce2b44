"""MLflow tracking: where runs go, what identifies them, registered policies, evaluation results.

Every ``cage fit`` logs to one tracking URI: the config's, else ``MLFLOW_TRACKING_URI``, else
``sqlite:///mlflow.db`` in the working directory (a sqlite store needs no server; a team's server is the
same code path). An exported policy folder carries ``tracking.json`` (its run), so ``cage evaluate``
records its results on the run that trained the policy, also when the policy comes from the Model
Registry (``models:/transport.cage@best``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

TAG = "cage."
RUN_REFERENCE = "tracking.json"
TRAINING_STATE = "training.json"  # a policy folder's point of training (global step, epoch, checkpoint)
CHECKPOINT_RUN_KEY = "cage_run_reference"  # the run, inside the checkpoints of a tracked fit
# MLflow reserves the alias "latest" (``models:/<name>/latest`` already means the newest version).
LAST_ALIAS, BEST_ALIAS = "last", "best"
# A registered version's selection metric: its name ("val/loss", "eval/transport/L0/score"), its value and
# whether lower or higher is better.
MONITOR_TAG, SCORE_TAG, MODE_TAG = "monitor", "score", "mode"
LEGACY_VAL_LOSS_TAG = "val_loss"


class TrackingError(RuntimeError):
    """The tracking store cannot be used (unreachable server, unwritable sqlite file, missing run)."""


def default_tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI`` if set, else a sqlite file in the working directory.

    Explicit on purpose: Lightning's MLFlowLogger defaults to a file store that MLflow >= 3.13 refuses.
    """
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{Path.cwd() / 'mlflow.db'}"


def check_tracking_uri(uri: str, timeout: float = 5.0) -> None:
    """Fail fast, before any work, if runs could not be logged to ``uri``.

    A server gets one health request (MLflow's own client retries for minutes); a sqlite store needs a
    writable folder. Other schemes (databricks, ...) are left to MLflow.
    """
    if uri.startswith(("http://", "https://")):
        url = uri.rstrip("/") + "/health"
        try:
            with urllib.request.urlopen(url, timeout=timeout) as response:
                if response.status == 200:
                    return
                reason = f"HTTP {response.status}"
        except urllib.error.HTTPError as error:
            reason = f"HTTP {error.code}"
        except (urllib.error.URLError, OSError) as error:
            reason = str(getattr(error, "reason", error))
        raise TrackingError(
            f"MLflow tracking server {uri} is unreachable ({reason} from {url}). Start it, or point "
            "MLFLOW_TRACKING_URI (or --trainer.logger.init_args.tracking_uri) at a reachable store; "
            "unset, runs go to sqlite:///mlflow.db. Nothing was run."
        )
    if uri.startswith("sqlite:///"):
        folder = Path(uri.removeprefix("sqlite:///")).parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise TrackingError(f"MLflow tracking store {uri}: cannot create {folder} ({error})") from None
        if not os.access(folder, os.W_OK):
            raise TrackingError(f"MLflow tracking store {uri}: folder {folder} is not writable")


@dataclass(frozen=True)
class RunReference:
    """One MLflow run: where its store is and its id."""

    tracking_uri: str
    run_id: str
    experiment_id: str | None = None

    def client(self):
        from mlflow import MlflowClient

        return MlflowClient(tracking_uri=self.tracking_uri)


def run_reference_text(reference: RunReference) -> str:
    """The ``tracking.json`` an exported policy folder carries."""
    return json.dumps(asdict(reference), indent=2) + "\n"


def read_run_reference(folder: Path) -> RunReference | None:
    path = Path(folder) / RUN_REFERENCE
    if not path.is_file():
        return None
    try:
        return RunReference(**json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError) as error:
        raise TrackingError(f"{path}: not a run reference ({error})") from None


def training_state_text(global_step: int, epoch: int, weights: str, checkpoint: str | None) -> str:
    """The ``training.json`` of a policy folder: the point of training its weights come from."""
    state = {
        "global_step": int(global_step),
        "epoch": int(epoch),
        "weights": weights,
        "checkpoint": checkpoint,
    }
    return json.dumps(state, indent=2) + "\n"


def read_training_state(folder: Path) -> dict[str, Any] | None:
    """A policy folder's ``training.json``; None for folders exported without one."""
    path = Path(folder) / TRAINING_STATE
    if not path.is_file():
        return None
    try:
        state = json.loads(path.read_text())
        state["global_step"] = int(state["global_step"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise TrackingError(f"{path}: field 'global_step' is missing or not an integer ({error})") from None
    return state


# Run metadata --------------------------------------------------------------------------------------


def git_tags(path: Path | None = None) -> dict[str, str]:
    """Commit and dirty flag of the checkout holding ``path`` (default: cage's source), if any.

    Also MLflow's own ``mlflow.source.git.commit``, which the UI shows beside each run.
    """
    path = Path(path) if path is not None else Path(__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(path), *args], capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return {}
    return {
        f"{TAG}git_commit": commit,
        f"{TAG}git_dirty": str(dirty).lower(),
        "mlflow.source.git.commit": commit,
    }


def flatten_params(config: Any, prefix: str = "") -> dict[str, str]:
    """Nested config -> ``{"model/init_args/lr": "0.0001", "trainer/callbacks/0/class_path": ...}``."""
    if isinstance(config, Mapping):
        items = config.items()
    elif (
        isinstance(config, (list, tuple))
        and config
        and not all(isinstance(v, (str, int, float)) for v in config)
    ):
        items = ((str(i), v) for i, v in enumerate(config))
    else:
        return {prefix: str(config)}
    flat: dict[str, str] = {}
    for key, value in items:
        flat.update(flatten_params(value, f"{prefix}/{key}" if prefix else str(key)))
    return flat


def log_params(client, run_id: str, params: Mapping[str, str]) -> dict[str, str]:
    """Log parameters with ``client`` in batches, values cut to MLflow's 6000 characters.

    MLflow's parameters cannot change: on a run that has some already (a fit resumed into its own run,
    ``ckpt_path`` set, a longer ``max_epochs``), those keep their first values, and each value that differs
    now is recorded as the tag ``cage.changed.<key>``. Returns those changed values.
    """
    from mlflow.entities import Param

    params = {k[:250]: v[:6000] for k, v in params.items()}
    existing = client.get_run(run_id).data.params
    changed = {k: v for k, v in params.items() if k in existing and existing[k] != v}
    batch = [Param(k, v) for k, v in params.items() if k not in existing]
    for start in range(0, len(batch), 100):  # MLflow's limit per batch
        client.log_batch(run_id, params=batch[start : start + 100])
    for key, value in changed.items():
        client.set_tag(run_id, f"{TAG}changed.{key}", value[:5000])
    return changed


def manifest_sha256(manifest: Mapping[str, Any]) -> str:
    """Content hash of a data manifest (key order does not matter)."""
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()


def preset_name(config_files: list[str]) -> str | None:
    """The last config composed from a ``presets/`` folder names the preset (``cpu``, ``smoke``)."""
    presets = [Path(f).stem for f in config_files if Path(f).parent.name == "presets"]
    return presets[-1] if presets else None


def display_path(path: str | Path) -> str:
    """``path`` relative to the working directory when inside it (shorter tags), else absolute."""
    path = Path(path).resolve()
    return str(path.relative_to(Path.cwd())) if path.is_relative_to(Path.cwd()) else str(path)


def registered_model_name(experiment: str, preset: str | None = None) -> str:
    """Model Registry name of an experiment: ``transport/cage`` -> ``transport.cage`` (no / or : allowed);
    a study member's gets its preset, ``transport.cage.smoke``, so that runs of other sizes (a smoke run's
    10 steps, selected by another metric) never take ``best`` from each other."""
    return re.sub(r"[/:]", ".", experiment if preset is None else f"{experiment}.{preset}")


def metric_key(*parts: str) -> str:
    """``eval/<task>/<level>/<stage>``; characters MLflow rejects in metric names become ``_``."""
    return "/".join(re.sub(r"[^A-Za-z0-9_.\- ]", "_", p) for p in parts)


# Model Registry -----------------------------------------------------------------------------------


def register_policy(
    reference: RunReference,
    name: str,
    artifact_path: str = "policy",
    score: float | None = None,
    monitor: str = "val/loss",
    mode: str = "min",
) -> str:
    """Register ``runs:/<run>/<artifact_path>`` as a new version of ``name``; returns the version.

    The version gets the alias ``last``, and ``best`` too when its ``score`` (the value of ``monitor``)
    beats that of the version holding ``best``: lower for ``mode="min"``, higher for "max". A version
    without a finite score (none, or the NaN of a diverged run) never takes ``best`` from one with, and any
    finite score beats it; one selected by another monitor than the holder's takes it (the newer
    criterion wins).
    """
    from mlflow.exceptions import MlflowException

    if mode not in ("min", "max"):
        raise ValueError(f"mode must be 'min' or 'max', got {mode!r}")
    client = reference.client()
    try:
        client.get_registered_model(name)
    except MlflowException:
        try:
            client.create_registered_model(name, description="cage policies (exported policy folders)")
        except MlflowException as error:  # a fit beside this one registered the first version meanwhile
            if error.error_code != "RESOURCE_ALREADY_EXISTS":
                raise
    tags = {MONITOR_TAG: monitor, MODE_TAG: mode}
    if score is not None:
        tags[SCORE_TAG] = repr(float(score))
    version = client.create_model_version(
        name, source=f"runs:/{reference.run_id}/{artifact_path}", run_id=reference.run_id, tags=tags
    ).version
    client.set_registered_model_alias(name, LAST_ALIAS, version)
    try:
        best = client.get_model_version_by_alias(name, BEST_ALIAS).tags
    except MlflowException:
        best = None
    finite = score is not None and math.isfinite(float(score))
    if best is None or (finite and _beats(float(score), monitor, mode, best)):
        client.set_registered_model_alias(name, BEST_ALIAS, version)
    return str(version)


def _beats(score: float, monitor: str, mode: str, best: dict[str, str]) -> bool:
    """Whether a version with ``score`` of ``monitor`` beats the tags of the version holding ``best``."""
    held = best.get(SCORE_TAG, best.get(LEGACY_VAL_LOSS_TAG))  # versions registered before the monitor tags
    if best.get(MONITOR_TAG, "val/loss") != monitor or held is None:
        return True
    held = float(held)
    if not math.isfinite(held):
        return True
    return score < held if mode == "min" else score > held


@contextmanager
def resolve_policy(ckpt: str, tracking_uri: str | None = None) -> Iterator[tuple[Path, RunReference | None]]:
    """A policy folder for ``ckpt`` and the run that trained it (None if untracked).

    ``ckpt``: a local folder, ``runs:/<run id>/policy``, ``models:/<name>@<alias>`` or
    ``models:/<name>/<version>``
    (downloaded into a temporary folder that lives as long as the context).
    """
    if not ckpt.startswith(("runs:/", "models:/")):
        folder = Path(ckpt)
        yield folder, read_run_reference(folder) if folder.is_dir() else None
        return
    import mlflow
    from mlflow import MlflowClient

    uri = tracking_uri or default_tracking_uri()
    check_tracking_uri(uri)
    with tempfile.TemporaryDirectory(prefix="cage-policy-") as tmp:
        try:
            # A model version is looked up in ``uri``'s registry here: MLflow would resolve "models:/" in
            # the process's global registry, whichever store a logger last pointed it at.
            source = (
                _model_source(MlflowClient(uri, registry_uri=uri), ckpt)
                if ckpt.startswith("models:/")
                else ckpt
            )
            folder = Path(
                mlflow.artifacts.download_artifacts(artifact_uri=source, dst_path=tmp, tracking_uri=uri)
            )
        except Exception as error:  # MLflow raises several types for a missing run, model or alias
            raise TrackingError(f"cannot download policy {ckpt} from {uri}: {error}") from None
        recorded = read_run_reference(folder)
        # The run lives in the store the policy was just downloaded from, whatever URI it was logged with.
        yield folder, RunReference(uri, recorded.run_id, recorded.experiment_id) if recorded else None


def _model_source(client: Any, ckpt: str) -> str:
    """The ``runs:/`` source of ``models:/<name>@<alias>``, ``models:/<name>/<version>`` or ``.../latest``."""
    spec = ckpt.removeprefix("models:/")
    if "@" in spec:
        name, alias = spec.split("@", 1)
        return client.get_model_version_by_alias(name, alias).source
    name, _, version = spec.rpartition("/")
    if version == "latest":
        versions = client.search_model_versions(f"name = '{name}'")
        if not versions:
            raise ValueError(f"registered model {name!r} has no versions")
        return max(versions, key=lambda v: int(v.version)).source
    return client.get_model_version(name, version).source


# Evaluation results --------------------------------------------------------------------------------


def evaluation_metrics(results: Mapping[str, Any]) -> dict[str, float]:
    """``eval/<task>/<level>/<stage>`` success rates, plus the task's numeric extras per level."""
    task = results["task"]
    metrics = {}
    for level, rates in results["success_rate"].items():
        for stage, rate in rates.items():
            metrics[metric_key("eval", task, level, stage)] = float(rate)
        for key, value in results["levels"][level].get("task_info_mean", {}).items():
            if isinstance(value, (int, float)):
                metrics[metric_key("eval", task, level, key)] = float(value)
    return metrics


def log_evaluation(
    reference: RunReference, results: Mapping[str, Any], out: Path, training: Mapping[str, Any] | None = None
) -> int:
    """Attach an evaluation report folder to a run: metrics by name, files under ``evaluation/<task>``.

    Args:
        reference: the run that trained the policy.
        results: the ``results.json`` document.
        out: the report folder.
        training: the policy folder's ``training.json`` (`read_training_state`). Its ``global_step``
            is the metrics' step, so evaluations of a run's checkpoints plot as success over training;
            a checkpoint's files go under ``evaluation/<task>/step-<N>``, the final policy's stay at
            ``evaluation/<task>``.

    Returns:
        The step the metrics were logged at.
    """
    from mlflow.entities import Metric

    check_tracking_uri(reference.tracking_uri)
    step = int(training["global_step"]) if training else 0
    artifact_path = f"evaluation/{results['task']}"
    if training and training.get("checkpoint"):
        artifact_path += f"/step-{step}"
    client = reference.client()
    client.log_artifacts(reference.run_id, str(out), artifact_path=artifact_path)
    now = int(time.time() * 1000)
    metrics = [Metric(k, v, now, step) for k, v in evaluation_metrics(results).items()]
    for start in range(0, len(metrics), 500):  # MLflow's batch limit is 1000 metrics
        client.log_batch(reference.run_id, metrics=metrics[start : start + 500])
    return step
