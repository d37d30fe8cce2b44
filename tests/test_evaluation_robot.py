"""Real-robot evaluation (cage/evaluation/robot.py): positions drawn beforehand, operator scores through
stdin into the simulator's report, bad answers asked again, an interrupted session resumed."""

from __future__ import annotations

import io
import json
from types import SimpleNamespace

import pytest

from cage.cli import main
from cage.evaluation.positions import positions_document, to_json
from cage.evaluation.robot import SCORES_NAME, score_trials
from cage.sim import task_spec
from tests.test_policy_cage import tiny_cage

STAND_IN = SimpleNamespace(cameras=("fixed", "in_hand"), obs_horizon=2, action_horizon=20)


def test_positions_are_the_seeded_draw_as_a_table_and_a_map(tmp_path, capsys) -> None:
    assert main(["evaluate", "robot", "positions", "--task", "transport", "--trials", "5",
                 "--out", str(tmp_path)]) == 0  # fmt: skip
    written = json.loads((tmp_path / "positions.json").read_text())
    assert written["positions"] == positions_document(task_spec("transport"), 5, 500)["positions"]
    rows = (tmp_path / "positions.csv").read_text().splitlines()
    assert rows[0] == "trial,object,x_m,y_m,yaw_deg" and len(rows) == 6
    assert (tmp_path / "positions.png").read_bytes().startswith(b"\x89PNG")
    assert rows[1] in capsys.readouterr().out
    # A workspace may have been set up by them: another draw into the same folder needs --overwrite true.
    again = ["evaluate", "robot", "positions", "--task", "transport", "--trials", "5", "--seed", "7"]
    assert main([*again, "--out", str(tmp_path)]) == 2
    assert "already holds evaluation positions" in capsys.readouterr().err
    assert json.loads((tmp_path / "positions.json").read_text()) == written
    assert main([*again, "--out", str(tmp_path), "--overwrite", "true"]) == 0
    assert json.loads((tmp_path / "positions.json").read_text())["positions"] != written["positions"]


def test_scores_make_the_simulator_report_and_bad_answers_are_asked_again(tmp_path) -> None:
    main(
        [
            "evaluate",
            "robot",
            "positions",
            "--task",
            "transport",
            "--trials",
            "3",
            "--out",
            str(tmp_path / "p"),
        ]
    )
    answers = io.StringIO("3\nx\n1\n4\n-1\n2\n")  # trial 2: "x" then 1; trial 3: 4 and -1, then 2
    prompts = io.StringIO()
    positions = str(tmp_path / "p" / "positions.json")
    results = score_trials(
        STAND_IN, "transport", "L1_bg", str(tmp_path / "out"), 3, positions, stdin=answers, stdout=prompts
    )
    assert results["success_rate"]["L1_bg"] == pytest.approx({"reach": 1.0, "grasp": 2 / 3, "drop": 1 / 3})
    assert results["levels"]["L1_bg"]["completed"] == 1 and results["settings"]["scored_by"] == "operator"
    text = prompts.getvalue()
    assert text.count("is not a whole number from 0 to 3") == 3 and "block at (" in text
    for name in ("results.json", "results.csv", "results.png", "positions.json", "positions.png"):
        assert (tmp_path / "out" / name).is_file(), name


def test_an_interrupted_session_resumes_at_the_next_trial_losing_nothing(tmp_path) -> None:
    out = str(tmp_path / "out")
    with pytest.raises(EOFError, match="input ended before 'balls_in_bowl' was answered"):
        score_trials(
            STAND_IN, "dumping", "L0", out, trials=3, stdin=io.StringIO("3\n10\n2\n"), stdout=io.StringIO()
        )
    assert len(json.loads((tmp_path / "out" / SCORES_NAME).read_text())["trials_scored"]) == 1
    assert not (tmp_path / "out" / "results.json").exists()  # no report until every trial is scored
    prompts = io.StringIO()
    results = score_trials(
        STAND_IN, "dumping", "L0", out, trials=3, stdin=io.StringIO("2\n6\n0\n0\n"), stdout=prompts
    )
    assert "resuming: 1 of 3 trials already scored" in prompts.getvalue()
    level = results["levels"]["L0"]
    assert level["successes"] == {"grasp": 2, "pour": 2, "place": 1}
    assert level["task_info_mean"]["balls_in_bowl"] == pytest.approx(16 / 3)
    assert level["task_info_mean_given_grasp"]["balls_in_bowl"] == pytest.approx(
        8.0
    )  # the paper's "# ball (g)"
    with pytest.raises(ValueError, match="holds scores of dumping L0 with 3 trials, not dumping L2 with 3"):
        score_trials(STAND_IN, "dumping", "L2", out, trials=3, stdin=io.StringIO(""), stdout=io.StringIO())


def test_the_cli_scores_a_policy_folder(tmp_path, monkeypatch, capsys) -> None:
    tiny_cage().save_pretrained(tmp_path / "policy")
    monkeypatch.setattr("sys.stdin", io.StringIO("1\n0\n"))
    code = main(["evaluate", "robot", "score", "--policy", str(tmp_path / "policy"), "--task", "chopping",
                 "--level", "L0", "--trials", "1", "--out", str(tmp_path / "out")])  # fmt: skip
    assert code == 0
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    assert results["policy"]["name"] == "policy" and results["policy"]["class"] == "cage.policies.cage.CAGE"
    assert results["levels"]["L0"]["successes"] == {"grasp": 1, "chop": 0, "place": 0}
    assert "grasp" in capsys.readouterr().out


def test_a_session_of_another_policy_or_positions_is_refused_before_a_prompt(tmp_path) -> None:
    """scores.json records the policy and the positions file of its trials: resuming with another one would
    score its trials into this report (and its MLflow run)."""
    positions = tmp_path / "positions.json"
    positions.write_text(to_json(positions_document(task_spec("transport"), 2, 500)))
    policy_a, policy_b = (
        {"name": "policy", "folder": "/runs/a/policy"},
        {"name": "policy", "folder": "/runs/b/policy"},
    )

    def score(out, info, answers="", where=positions):
        return score_trials(STAND_IN, "transport", "L0", str(out), 2, str(where), policy_info=info,
                            stdin=io.StringIO(answers), stdout=io.StringIO())  # fmt: skip

    done, partial = tmp_path / "done", tmp_path / "partial"
    score(done, policy_a, "3\n3\n")
    with pytest.raises(EOFError):
        score(partial, policy_a, "1\n")
    kept = {f: f.read_bytes() for f in (*done.iterdir(), *partial.iterdir())}
    for out, trials in ((done, 2), (partial, 1)):
        with pytest.raises(ValueError) as refused:
            score(out, policy_b, "0\n0\n")
        assert str(refused.value).startswith(
            f"{out / SCORES_NAME}: field 'policy.folder' is '/runs/a/policy', this session's is "
            f"'/runs/b/policy': its {trials} trials were scored with another policy; score into another --out"
        )
    moved = tmp_path / "moved.json"
    moved.write_bytes(positions.read_bytes())
    with pytest.raises(ValueError, match=r"field 'positions_file' is '.*positions.json', this session's is "):
        score(partial, policy_a, "3\n", where=moved)
    # Drawn again into the same file: the workspace of the next trials is set up by other layouts.
    positions.write_text(to_json(positions_document(task_spec("transport"), 2, 7)))
    with pytest.raises(ValueError, match=r"field 'positions_sha256' is '[0-9a-f]{64}'.* other positions"):
        score(partial, policy_a, "3\n")
    assert {f: f.read_bytes() for f in (*done.iterdir(), *partial.iterdir())} == kept  # nothing replaced
    positions.write_bytes(moved.read_bytes())
    results = score(partial, policy_a, "2\n")  # the same session resumes
    assert results["policy"]["folder"] == "/runs/a/policy"
    assert results["levels"]["L0"]["successes"] == {"reach": 2, "grasp": 1, "drop": 0}


def test_scores_written_before_they_named_their_policy_are_refused_clearly(tmp_path) -> None:
    old = {"task": "transport", "level": "L0", "trials": 2, "trials_scored": [{"reached": 3, "counts": {}}]}
    (tmp_path / SCORES_NAME).write_text(json.dumps(old))
    with pytest.raises(ValueError, match=r"scores.json: field 'format_version' is missing: .* another --out"):
        score_trials(
            STAND_IN, "transport", "L0", str(tmp_path), 2, stdin=io.StringIO(""), stdout=io.StringIO()
        )
    assert json.loads((tmp_path / SCORES_NAME).read_text()) == old


def test_the_cli_refuses_to_score_another_policy_folder_into_a_report(tmp_path, capsys) -> None:
    for run in ("a", "b"):
        tiny_cage().save_pretrained(tmp_path / run / "policy")
    score = ["evaluate", "robot", "score", "--task", "chopping", "--level", "L0", "--trials", "1",
             "--out", str(tmp_path / "out")]  # fmt: skip
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("sys.stdin", io.StringIO("1\n0\n"))
        assert main([*score, "--policy", str(tmp_path / "a" / "policy")]) == 0
    report = (tmp_path / "out" / "results.json").read_bytes()
    capsys.readouterr()
    assert main([*score, "--policy", str(tmp_path / "b" / "policy")]) == 2
    error = capsys.readouterr().err
    assert f"field 'policy.folder' is '{(tmp_path / 'a' / 'policy').resolve()}', this session's is '" in error
    assert (tmp_path / "out" / "results.json").read_bytes() == report
