"""A study's MLflow runs: one parent run per study and preset, its members' runs by (member, seed), and
the tags that say where each run stands (training, evaluating, done, failed, superseded)."""

from __future__ import annotations

from cage import tracking
from cage.study.registry import Member, Study

ROLE, STUDY, PRESET, MEMBER, STATUS, FINGERPRINT, SEED = (
    f"{tracking.TAG}{k}" for k in ("role", "study", "preset", "member", "status", "fingerprint", "seed")
)
MEMBERS, LEVELS, STAGES = (f"{tracking.TAG}{k}" for k in ("members", "levels", "stages"))
PRESET_DESCRIPTION = f"{tracking.TAG}preset_description"  # what the table's rows hold at this preset
TRAINING, EVALUATING, DONE, FAILED, SUPERSEDED = "training", "evaluating", "done", "failed", "superseded"


def experiment_name(study: str) -> str:
    return f"study/{study}"


def find_parent(client, experiment_id: str, study: str, preset: str):
    """The parent run of ``study`` at ``preset`` (the first created, should processes that started
    together have made several), or None."""
    runs = client.search_runs(
        [experiment_id],
        filter_string=(
            f"tags.`{ROLE}` = 'study' and tags.`{STUDY}` = '{study}' and tags.`{PRESET}` = '{preset}'"
        ),
        max_results=10_000,
    )
    return min(runs, key=lambda run: (run.info.start_time, run.info.run_id)) if runs else None


def create_parent(client, experiment_id: str, study: Study, preset: str):
    """A new parent run, or the one another process created meanwhile (its own is deleted): two
    processes that find no parent and both create one end up under the same."""
    created = client.create_run(
        experiment_id,
        run_name=f"{study.name} ({preset})",
        tags={ROLE: "study", STUDY: study.name, PRESET: preset, "mlflow.note.content": study.description},
    )
    parent = find_parent(client, experiment_id, study.name, preset)
    if parent.info.run_id != created.info.run_id:
        client.delete_run(created.info.run_id)
    return parent


def member_runs(
    client, experiment_id: str, parent_id: str, finished: bool = False
) -> dict[tuple[str, str | None], object]:
    """(member name, seed) -> its newest run under ``parent_id`` that is not superseded (``finished``: of
    those, the newest that finished, trained, evaluated and logged: the one a report shows). The seed is
    the run's ``cage.seed`` tag: None where Lightning drew it, and on runs made before studies had seeds."""
    runs = client.search_runs(
        [experiment_id],
        filter_string=f"tags.`mlflow.parentRunId` = '{parent_id}'",
        order_by=["attributes.start_time DESC"],
        max_results=10_000,
    )
    newest: dict[str, object] = {}
    for run in runs:
        tags = run.data.tags
        if finished and tags.get(STATUS) != DONE:
            continue
        key = (tags.get(MEMBER), tags.get(SEED))
        if tags.get(STATUS) != SUPERSEDED and key not in newest:
            newest[key] = run
    return newest


def replicate(runs: dict[tuple[str, str | None], object], member: Member, seed: int | None):
    """The run of ``member`` trained with ``seed`` among ``runs`` (`member_runs`), or None."""
    return next((runs[key] for key in run_keys(member, seed) if key in runs), None)


def run_keys(member: Member, seed: int | None) -> list[tuple[str, str | None]]:
    """The (member, seed tag) keys of ``member``'s run at ``seed``, the preferred first. A run without a
    seed tag is its run at its configs' seed (made before studies had seeds), or at a seed Lightning drew."""
    name = member.experiment.name
    if seed is None:
        return [(name, None)]
    return [(name, str(seed))] + ([(name, None)] if seed == member.seed else [])


def end_share(client, experiment_id: str, parent_id: str, study: Study, failed: bool) -> None:
    """The parent run's status once this process's share has ended: it stays RUNNING while a member of
    another process is training or evaluating (that process sets it when it ends: each tags its own
    members before it looks at the others', so the last to end sees them all), else FAILED if this share
    failed or a member's newest run did, else FINISHED (the report lists members never run)."""
    states = [
        run.data.tags.get(STATUS)
        for (member, _), run in member_runs(client, experiment_id, parent_id).items()
        if member in study.experiments
    ]
    if any(state in (TRAINING, EVALUATING) for state in states):
        return
    client.set_terminated(parent_id, status="FAILED" if failed or FAILED in states else "FINISHED")


def end_interrupted_runs(
    client, experiment_id: str, parent_id: str, member: Member, seed: int | None
) -> None:
    """Runs of ``member`` at ``seed`` still RUNNING, training or evaluating before it trains again were
    cut off (killed, out of memory): a member's seed trains in one process at a time, so none of them is
    live. They end KILLED, tagged failed. (The tag too: an older cage let Lightning end a run FINISHED
    before its evaluation.)"""
    runs = client.search_runs(
        [experiment_id], filter_string=f"tags.`mlflow.parentRunId` = '{parent_id}'", max_results=10_000
    )
    for run in runs:
        cut_off = run.info.status == "RUNNING" or run.data.tags.get(STATUS) in (TRAINING, EVALUATING)
        if cut_off and (run.data.tags.get(MEMBER), run.data.tags.get(SEED)) in run_keys(member, seed):
            client.set_tag(run.info.run_id, STATUS, FAILED)
            client.set_terminated(run.info.run_id, status="KILLED")
