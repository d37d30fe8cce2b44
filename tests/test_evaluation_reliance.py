"""The input-reliance probe: it tells a policy that ignores its images from one that reads them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cage import constants as K
from cage.cli import main
from cage.evaluation.reliance import gather_windows, input_reliance, policy_reliance
from tests.test_policy_cage import batch_for, tiny_cage


def windows_of(policy, episodes: list[int]) -> dict:
    batch = batch_for(policy, batch_size=len(episodes))
    batch[K.EPISODE_INDEX] = torch.tensor(episodes)
    return batch


def test_a_policy_blind_to_its_images_has_an_images_ratio_of_one() -> None:
    torch.manual_seed(0)
    policy = tiny_cage().eval()
    windows = windows_of(policy, [0, 0, 1, 1, 2, 2])
    seeing = input_reliance(policy, windows, batch_size=4)["loss"]
    assert list(seeing) == ["intact", "images", "images/fixed", "images/in_hand", "proprio"]
    assert seeing["images"] != seeing["intact"] and seeing["proprio"] != seeing["intact"]

    # The same policy with the image path cut: every image swap leaves the loss exactly as it was.
    constant = policy.encode_observations(windows_of(policy, [0]))
    policy.encode_observations = lambda batch: constant.expand(len(batch[K.ACTION]), -1, -1)
    blind = input_reliance(policy, windows, batch_size=4)["loss"]
    assert blind["images"] == blind["images/fixed"] == blind["images/in_hand"] == blind["intact"]
    assert blind["proprio"] != blind["intact"]


def test_inputs_the_policy_does_not_read_are_not_swapped() -> None:
    policy = tiny_cage(proprio_prefix=False, cameras=("fixed",)).eval()
    loss = input_reliance(policy, windows_of(policy, [0, 1]))["loss"]
    assert list(loss) == ["intact", "images"]


def test_swaps_need_two_episodes() -> None:
    policy = tiny_cage().eval()
    with pytest.raises(ValueError, match="at least two episodes"):
        input_reliance(policy, windows_of(policy, [3, 3, 3]))


def test_gather_windows_keeps_a_seeded_subset_and_nothing_else() -> None:
    batches = [
        {K.ACTION: torch.arange(s, s + 4)[:, None], K.EPISODE_INDEX: torch.arange(s, s + 4)}
        for s in (0, 4, 8)
    ]
    first = gather_windows(iter(batches), 5, total=10, seed=1)
    again = gather_windows(iter(batches), 5, total=10, seed=1)
    values = first[K.ACTION].flatten().tolist()
    assert values == again[K.ACTION].flatten().tolist()
    assert len(set(values)) == 5 and max(values) < 10  # distinct, none of the padding windows 10, 11
    assert first[K.EPISODE_INDEX].tolist() == values
    assert len(gather_windows(iter(batches), 50, total=10)[K.ACTION]) == 10


def test_cage_reliance_on_shards_writes_its_json(synthetic_shards: Path, tmp_path: Path, capsys) -> None:
    folder = tmp_path / "policy"
    tiny_cage().save_pretrained(folder)
    with pytest.raises(ValueError, match="at least two episodes"):  # 10 % of 5 episodes: 1 held out
        policy_reliance(folder, str(synthetic_shards), windows=8)
    out = tmp_path / "reports" / "reliance.json"  # a folder that does not exist yet
    argv = ["reliance", "--ckpt", str(folder), "--shards", str(synthetic_shards), "--split", "train"]
    assert main([*argv, "--windows", "16", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["split"] == "train" and result["windows"] == 16 and result["episodes"] >= 2
    assert set(result["loss"]) == {"intact", "images", "images/fixed", "images/in_hand", "proprio"}
    printed = capsys.readouterr().out
    assert "16 windows of" in printed and "(train split)" in printed and "proprio" in printed
    assert main([*argv, "--windows", "8", "--out", str(out)]) == 2  # the result is kept
    assert "already holds an input-reliance result" in capsys.readouterr().err
    assert json.loads(out.read_text()) == result
