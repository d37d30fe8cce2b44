"""The experiment registry and its studies.

- `load_registry`: named experiments (config stacks + evaluation protocol), presets and studies from
  ``registry/*.yaml``, checked as they load.
- `run_study`: every member of a study (or a share of them) trained and evaluated as nested MLflow runs
  under one parent; re-running resumes.
- `report_study`: the study's table from MLflow alone, as markdown, CSV and a figure.
"""

from cage.study.registry import Experiment, Member, Preset, Registry, RegistryError, Study, load_registry
from cage.study.report import report_study
from cage.study.runner import StudyError, list_studies, run_study, study_members

__all__ = [
    "Experiment",
    "Member",
    "Preset",
    "Registry",
    "RegistryError",
    "Study",
    "StudyError",
    "list_studies",
    "load_registry",
    "report_study",
    "run_study",
    "study_members",
]
