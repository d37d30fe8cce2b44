"""The experiment registry: named experiments, presets and studies, read from ``registry/*.yaml``.

Everything is checked when the registry loads (missing config files, unknown fields, duplicate names,
studies naming unknown experiments), so a typo fails before a study trains anything.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from cage.constants import ENSEMBLE_HORIZON, ENSEMBLE_K, INFERENCE_INTERVAL, SIMULATOR_REVISION
from cage.evaluation.ensemble import TemporalEnsemble

EXPERIMENTS_FILE, STUDIES_FILE, PRESETS_FILE = "experiments.yaml", "studies.yaml", "presets.yaml"
# An experiment's own temporal ensemble in evaluation: `cage evaluate`'s two arguments, or the coefficient
# per control step of a chunk's age (RISE's weighting), which a member's prediction interval turns into k.
ENSEMBLE_FIELDS = ("ensemble_horizon", "ensemble_k", "ensemble_k_per_step")
METHODS = ("cage", "dp", "rise_lite")
# The task's scripted expert when fingerprints began to cover it: members trained on its demonstrations
# keep the fingerprints they had, and any other expert or revision gives another.
FINGERPRINTS_BEFORE_EXPERTS = {
    "transport": "TransportExpert revision 3",
    "dumping": "DumpingExpert revision 2",
}


class RegistryError(ValueError):
    """A registry file is wrong: the message names the file, the entry and the field."""


@dataclass(frozen=True)
class Experiment:
    """A config stack and its evaluation protocol (task, levels file, trials)."""

    name: str
    task: str
    method: str
    configs: tuple[Path, ...]
    label: str
    levels: str = "default"
    trials: int = 15
    ensemble: Mapping[str, Any] = field(default_factory=dict)  # ENSEMBLE_FIELDS it sets

    def ensemble_at(self, inference_interval: int) -> dict[str, Any]:
        """`cage evaluate`'s ensemble arguments at a prediction every ``inference_interval`` steps."""
        ensemble = dict(self.ensemble)
        per_step = ensemble.pop("ensemble_k_per_step", None)
        if per_step is not None:  # chunk i, the oldest first, is (n - i) * interval steps old
            ensemble["ensemble_k"] = per_step * inference_interval
        return ensemble


@dataclass(frozen=True)
class Preset:
    """How big a study runs: extra configs per method, data size and evaluation overrides."""

    name: str
    description: str
    configs: Mapping[str, tuple[Path, ...]]
    task_configs: Mapping[str, tuple[Path, ...]] = field(default_factory=dict)  # after configs, per task
    # Last of all, per experiment: where the method's configs replace a box that experiment changes.
    experiment_configs: Mapping[str, tuple[Path, ...]] = field(default_factory=dict)
    args: tuple[str, ...] = ()
    episodes: int = 50
    image_size: int = 224
    trials: int | None = None
    max_steps: int | None = None
    video: bool = True
    inference_interval: int | None = None  # None: `cage evaluate`'s default (the official 4)


@dataclass(frozen=True)
class Study:
    """A grid of experiments evaluated at the same levels; one table per task."""

    name: str
    description: str
    experiments: tuple[str, ...]
    levels: tuple[str, ...]
    stages: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Member:
    """One experiment of a study at one preset: what `cage fit` and `cage evaluate` get."""

    experiment: Experiment
    configs: tuple[Path, ...]
    args: tuple[str, ...]
    trials: int
    max_steps: int | None
    video: bool
    inference_interval: int  # control steps between two predictions in evaluation
    ensemble: Mapping[str, Any]  # `cage evaluate`'s ensemble_horizon / ensemble_k the experiment sets
    fingerprint: str = field(compare=False)  # the same for every seed: a study's seeds are replicates
    seed: int | None = None  # the configs' seed_everything (None: Lightning draws one); a study's --seeds


@dataclass(frozen=True)
class Registry:
    root: Path
    experiments: Mapping[str, Experiment]
    studies: Mapping[str, Study]
    presets: Mapping[str, Preset]

    def study(self, name: str) -> Study:
        if name not in self.studies:
            raise RegistryError(
                f"unknown study {name!r}; {self.root / STUDIES_FILE} defines {', '.join(self.studies)}"
            )
        return self.studies[name]

    def preset(self, name: str) -> Preset:
        if name not in self.presets:
            raise RegistryError(
                f"unknown preset {name!r}; {self.root / PRESETS_FILE} defines {', '.join(self.presets)}"
            )
        return self.presets[name]

    def member(self, experiment: str, preset: Preset, levels: tuple[str, ...]) -> Member:
        """The experiment at ``preset``; its fingerprint changes with anything that shapes its result."""
        exp = self.experiments[experiment]
        if exp.method not in preset.configs:
            raise RegistryError(
                f"{self.root / PRESETS_FILE}: preset {preset.name!r} has no configs for "
                f"method {exp.method!r} "
                f"(needed by experiment {exp.name!r})"
            )
        configs = (
            *exp.configs,
            *preset.configs[exp.method],
            *preset.task_configs.get(exp.task, ()),
            *preset.experiment_configs.get(exp.name, ()),
        )
        parsed = [(path, _parse_config(path)) for path in configs]  # read once: checked here, hashed below
        selected_by = _closed_loop_task([config for _, config in parsed])
        if selected_by not in (None, exp.task):
            raise RegistryError(
                f"{self.root / PRESETS_FILE}: preset {preset.name!r} selects checkpoints of experiment "
                f"{exp.name!r} (task {exp.task}) by closed-loop success in {selected_by}: give the preset a "
                f"selection config for {exp.task} under task_configs"
            )
        trials = preset.trials if preset.trials is not None else exp.trials
        digest = hashlib.sha256()
        for path, config in parsed:  # what the configs set, not how: a comment or a reordering keeps it
            name = os.path.relpath(path, self.root.parent)
            digest.update(
                name.encode() + b"\0" + json.dumps(config, sort_keys=True, default=str).encode() + b"\0"
            )
        protocol = {
            "args": preset.args, "task": exp.task,
            "episodes": preset.episodes, "image_size": preset.image_size,
            "levels_file": exp.levels, "levels": levels, "trials": trials, "max_steps": preset.max_steps,
            "simulator_revision": SIMULATOR_REVISION,
        }  # fmt: skip
        if (definitions := _user_level_definitions(exp.levels, levels)) is not None:
            protocol["level_definitions"] = definitions
        if (expert := _expert_revision(exp.task)) != FINGERPRINTS_BEFORE_EXPERTS.get(exp.task):
            protocol["expert"] = expert  # demonstrations of another expert are another member
        interval = INFERENCE_INTERVAL if preset.inference_interval is None else preset.inference_interval
        ensemble = exp.ensemble_at(interval)
        protocol.update(ensemble)  # only where an experiment sets them: other fingerprints stay
        if preset.inference_interval is not None:  # likewise
            protocol["inference_interval"] = preset.inference_interval
        digest.update(json.dumps(protocol, sort_keys=True).encode())
        return Member(
            experiment=exp,
            configs=configs,
            args=preset.args,
            trials=trials,
            max_steps=preset.max_steps,
            video=preset.video,
            inference_interval=interval,
            ensemble=ensemble,
            fingerprint=digest.hexdigest()[:16],
            seed=_configured_seed([config for _, config in parsed]),
        )


def _parse_config(path: Path) -> Any:
    """A config file's contents; one that is not YAML is a RegistryError naming it."""
    try:
        return yaml.safe_load(path.read_bytes()) or {}
    except yaml.YAMLError as error:
        raise RegistryError(f"{path}: not valid YAML ({error})") from None


def _configured_seed(configs: Sequence[Any]) -> int | None:
    """``seed_everything`` of a composed config stack (the last config that sets it) when it is a number."""
    seed = None
    for config in configs:
        if isinstance(config, dict) and "seed_everything" in config:
            seed = config["seed_everything"]
    return seed if isinstance(seed, int) and not isinstance(seed, bool) else None


def _closed_loop_task(configs: Sequence[Any]) -> str | None:
    """The task whose closed-loop success `ClosedLoopSuccess` selects checkpoints by in a composed config
    stack (parsed configs in order; the last that sets ``trainer.callbacks`` holds the list); None without
    one."""
    task = None
    for config in configs:
        callbacks = ((config if isinstance(config, dict) else {}).get("trainer") or {}).get("callbacks")
        if callbacks is None:
            continue
        task = None
        for callback in callbacks if isinstance(callbacks, list) else []:
            class_path = str(callback.get("class_path", "")) if isinstance(callback, dict) else ""
            if class_path.endswith("ClosedLoopSuccess"):
                task = (callback.get("init_args") or {}).get("task")
    return task


def default_registry_dir() -> Path:
    """``./registry`` if present, else the one beside cage's source (an editable install's checkout)."""
    here = Path("registry")
    if here.is_dir():
        return here
    return Path(__file__).resolve().parents[2] / "registry"


def load_registry(folder: str | Path | None = None) -> Registry:
    """Read and check ``experiments.yaml``, ``presets.yaml`` and ``studies.yaml`` in ``folder``."""
    folder = Path(folder) if folder is not None else default_registry_dir()
    if not folder.is_dir():
        raise RegistryError(
            f"no registry folder at {folder} (run from the project root or pass --registry DIR)"
        )
    project = folder.resolve().parent
    root = folder.resolve()
    experiments = {
        name: _experiment(name, fields, root / EXPERIMENTS_FILE, project)
        for name, fields in _load(root / EXPERIMENTS_FILE).items()
    }
    presets = {
        name: _preset(name, fields, root / PRESETS_FILE, project, experiments)
        for name, fields in _load(root / PRESETS_FILE).items()
    }
    studies = {
        name: _study(name, fields, root / STUDIES_FILE, experiments)
        for name, fields in _load(root / STUDIES_FILE).items()
    }
    return Registry(root, experiments, studies, presets)


# Parsing -------------------------------------------------------------------------------------------


def _load(path: Path) -> dict[str, dict[str, Any]]:
    if not path.is_file():
        raise RegistryError(f"{path}: registry file not found")

    class UniqueKeys(yaml.SafeLoader):
        def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
            seen: set[Any] = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=deep)
                if key in seen:
                    raise RegistryError(
                        f"{path}, line {key_node.start_mark.line + 1}: duplicate name {key!r}"
                    )
                seen.add(key)
            return super().construct_mapping(node, deep)

    try:
        document = yaml.load(path.read_text(), Loader=UniqueKeys)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as error:
        raise RegistryError(f"{path}: not valid YAML ({error})") from None
    document = document or {}
    if not isinstance(document, dict) or not all(isinstance(v, dict) for v in document.values()):
        raise RegistryError(f"{path}: expected a mapping of names to entries")
    return document


def _fields(fields: Mapping[str, Any], where: str, required: set[str], optional: set[str]) -> None:
    unknown = set(fields) - required - optional
    if unknown:
        raise RegistryError(
            f"{where}: unknown field(s) {sorted(unknown)}; valid: {sorted(required | optional)}"
        )
    missing = required - set(fields)
    if missing:
        raise RegistryError(f"{where}: missing field(s) {sorted(missing)}")


def _positive_int(value: Any, where: str, optional: bool = False) -> Any:
    """``value`` when it is an integer >= 1 (or None, when ``optional``); else a `RegistryError`."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise RegistryError(f"{where}: expected an integer >= 1, got {value!r}")
    return value


def _config_paths(paths: Any, where: str, project: Path) -> tuple[Path, ...]:
    if not isinstance(paths, list):
        raise RegistryError(f"{where}: expected a list of config files, got {paths!r}")
    resolved = tuple(project / p for p in paths)
    for given, path in zip(paths, resolved, strict=True):
        if not path.is_file():
            raise RegistryError(f"{where}: config {given!r} not found (looked for {path})")
    return resolved


def _experiment(name: str, fields: dict[str, Any], path: Path, project: Path) -> Experiment:
    where = f"{path}: experiment {name!r}"
    _fields(fields, where, {"task", "method", "configs"}, {"label", "evaluation"})
    if fields["method"] not in METHODS:
        raise RegistryError(f"{where}, field 'method': {fields['method']!r} is not one of {list(METHODS)}")
    evaluation = fields.get("evaluation") or {}
    _fields(evaluation, f"{where}, field 'evaluation'", set(), {"levels", "trials", *ENSEMBLE_FIELDS})
    ensemble = {key: evaluation[key] for key in ENSEMBLE_FIELDS if key in evaluation}
    if {"ensemble_k", "ensemble_k_per_step"} <= set(ensemble):
        raise RegistryError(f"{where}, field 'evaluation': give ensemble_k or ensemble_k_per_step, not both")
    per_step = ensemble.get("ensemble_k_per_step")
    if per_step is not None and (isinstance(per_step, bool) or not isinstance(per_step, (int, float))):
        raise RegistryError(
            f"{where}, field 'evaluation.ensemble_k_per_step': expected one number, got {per_step!r}"
        )
    horizon, k = ensemble.get("ensemble_horizon", ENSEMBLE_HORIZON), ensemble.get("ensemble_k", ENSEMBLE_K)
    try:
        TemporalEnsemble(int(horizon), k if isinstance(k, (int, float)) else tuple(k))
    except (TypeError, ValueError) as exc:
        raise RegistryError(f"{where}, field 'evaluation': {exc}") from None
    return Experiment(
        name=name,
        task=str(fields["task"]),
        method=fields["method"],
        configs=_config_paths(fields["configs"], f"{where}, field 'configs'", project),
        label=str(fields.get("label", name)),
        levels=str(evaluation.get("levels", "default")),
        trials=_positive_int(evaluation.get("trials", 15), f"{where}, field 'evaluation.trials'"),
        ensemble=ensemble,
    )


def _preset(
    name: str, fields: dict[str, Any], path: Path, project: Path, experiments: Mapping[str, Experiment]
) -> Preset:
    where = f"{path}: preset {name!r}"
    optional = {"description", "task_configs", "experiment_configs", "args", "data", "evaluation"}
    _fields(fields, where, {"configs"}, optional)
    configs = fields["configs"] or {}
    unknown = set(configs) - set(METHODS)
    if unknown:
        raise RegistryError(
            f"{where}, field 'configs': unknown method(s) {sorted(unknown)}; valid: {list(METHODS)}"
        )
    data = fields.get("data") or {}
    _fields(data, f"{where}, field 'data'", set(), {"episodes", "image_size"})
    per_experiment = fields.get("experiment_configs") or {}
    unknown = [e for e in per_experiment if e not in experiments]
    if unknown:
        raise RegistryError(
            f"{where}, field 'experiment_configs': unknown experiment(s) {unknown}; see {EXPERIMENTS_FILE}"
        )
    evaluation = fields.get("evaluation") or {}
    _fields(
        evaluation,
        f"{where}, field 'evaluation'",
        set(),
        {"trials", "max_steps", "video", "inference_interval"},
    )
    interval = _positive_int(
        evaluation.get("inference_interval"), f"{where}, field 'evaluation.inference_interval'", optional=True
    )
    return Preset(
        name=name,
        description=str(fields.get("description", "")),
        configs={m: _config_paths(p, f"{where}, field 'configs.{m}'", project) for m, p in configs.items()},
        task_configs={
            t: _config_paths(p, f"{where}, field 'task_configs.{t}'", project)
            for t, p in (fields.get("task_configs") or {}).items()
        },
        experiment_configs={
            e: _config_paths(p, f"{where}, field 'experiment_configs.{e}'", project)
            for e, p in per_experiment.items()
        },
        args=tuple(str(a) for a in fields.get("args") or ()),
        episodes=_positive_int(data.get("episodes", 50), f"{where}, field 'data.episodes'"),
        image_size=_positive_int(data.get("image_size", 224), f"{where}, field 'data.image_size'"),
        trials=_positive_int(evaluation.get("trials"), f"{where}, field 'evaluation.trials'", optional=True),
        max_steps=_positive_int(
            evaluation.get("max_steps"), f"{where}, field 'evaluation.max_steps'", optional=True
        ),
        video=bool(evaluation.get("video", True)),
        inference_interval=interval,
    )


def _study(name: str, fields: dict[str, Any], path: Path, experiments: Mapping[str, Experiment]) -> Study:
    where = f"{path}: study {name!r}"
    _fields(fields, where, {"experiments", "levels"}, {"description", "stages"})
    members = list(fields["experiments"])
    unknown = [m for m in members if m not in experiments]
    if unknown:
        raise RegistryError(
            f"{where}, field 'experiments': unknown experiment(s) {unknown}; see {EXPERIMENTS_FILE}"
        )
    if len(set(members)) != len(members):
        raise RegistryError(f"{where}, field 'experiments': an experiment is listed twice: {members}")
    stages = fields.get("stages")
    return Study(
        name=name,
        description=str(fields.get("description", "")),
        experiments=tuple(members),
        levels=tuple(fields["levels"]),
        stages=tuple(stages) if stages else None,
    )


def _expert_revision(task: str) -> str | None:
    from cage.sim.experts import EXPERTS  # MuJoCo: only once a member is resolved

    expert = EXPERTS.get(task)
    return None if expert is None else f"{expert.__name__} revision {expert.revision}"


def _user_level_definitions(levels_file: str, names: Sequence[str]) -> dict[str, Any] | None:
    """What the study's levels of a user's levels file set, so that an edit to them is a change; None for a
    built-in file, which changes only with SIMULATOR_REVISION."""
    import dataclasses

    from cage.sim.levels import BUILTIN, load_levels

    if levels_file in BUILTIN:
        return None
    defined = load_levels(levels_file)
    return {
        name: {k: v for k, v in dataclasses.asdict(defined[name]).items() if k != "source"}
        for name in names
        if name in defined
    }
