"""`cage import official-cage`: checkpoints of the official CAGE code predict the official actions.

The fixture (tests/fixtures/official-cage-tiny, its README says how it was made) is a tiny CAGE built and
run by the official code: its unmerged checkpoint (the full one is rebuilt from it and checked
against the official file's per-tensor SHA-256), its DINOv2 base, and one observation with the
official inference's intermediate values and actions.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from safetensors.torch import load_file, save_file

from cage import constants as K
from cage.cli import main
from cage.data.actions import pose10_to_matrix
from cage.data.observation import observation_batch
from cage.policies import CAGE, DiffusionPolicy
from cage.policies.official import (
    OfficialCheckpointError,
    cage_arguments,
    import_official_cage,
    official_name,
)

FIXTURE = Path(__file__).parent / "fixtures" / "official-cage-tiny"
FULL_SIZE_NAMES = Path(__file__).parent / "fixtures" / "official-cage-state-dict.json"
BACKBONE = FIXTURE / "weights" / "dinov2-tiny"
FORMS = ("full", "unmerged")
# The official base names DINOv2's attention as transformers 4.x saved it; peft wraps q/k/v as base_layer.
BASE_NAMES = {
    ".attention.attention.query.": ".attention.q_proj.base_layer.",
    ".attention.attention.key.": ".attention.k_proj.base_layer.",
    ".attention.attention.value.": ".attention.v_proj.base_layer.",
    ".attention.output.dense.": ".attention.o_proj.",
}


def official_full_state_dict() -> dict[str, torch.Tensor]:
    """The official full ``model.safetensors``, rebuilt from the unmerged checkpoint, its adapters and the
    base, and checked tensor by tensor against the SHA-256 of the file the official code wrote (the file
    itself, 2.3 MB, is not kept in git)."""
    state = load_file(str(FIXTURE / "unmerged_ckpt" / "model.safetensors"))
    base = load_file(str(BACKBONE / "model.safetensors"))
    for camera in ("fixed", "in_hand"):
        prefix = f"obs_encoders.{camera}_obs.model.base_model.model."
        for name, value in base.items():
            for old, new in BASE_NAMES.items():
                name = name.replace(old, new)
            state[prefix + name] = value.clone()  # each camera its own copy, as the official code saves
        adapter = FIXTURE / "unmerged_ckpt" / f"{camera}_obs_encoder_lora" / "adapter_model.safetensors"
        for name, value in load_file(str(adapter)).items():
            name = name.removeprefix("base_model.model.").replace(".weight", ".default.weight")
            state[prefix + name] = value
    recorded = json.loads((FIXTURE / "model.sha256.json").read_text())
    assert state.keys() == recorded.keys()
    for name, value in state.items():
        assert hashlib.sha256(value.contiguous().numpy().tobytes()).hexdigest()[:16] == recorded[name], name
    return state


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    full = tmp_path_factory.mktemp("official") / "model.safetensors"
    save_file(official_full_state_dict(), str(full))
    return {"full": full, "unmerged": FIXTURE / "unmerged_ckpt"}


@pytest.fixture(scope="module")
def golden() -> dict[str, np.ndarray]:
    return dict(np.load(FIXTURE / "golden.npz"))


def official_observation(golden: dict[str, np.ndarray]) -> dict:
    """golden.npz's frames and TCP history (xyz, row-major rotation, width) as `predict_action` input."""
    tcp = torch.from_numpy(golden["tcp"])
    rotation = tcp[:, 3:12].reshape(-1, 3, 3)
    proprio = torch.cat([tcp[:, :3], rotation[:, 0], rotation[:, 1], tcp[:, 12:]], -1).float()
    frames = {camera: torch.from_numpy(golden[f"frames_{camera}"])[None] for camera in ("fixed", "in_hand")}
    return {K.IMAGES: frames, K.PROPRIO: proprio[None]}


@pytest.mark.parametrize("form", FORMS)
def test_imported_checkpoint_predicts_the_official_actions(
    form: str, golden, checkpoints, tmp_path: Path
) -> None:
    folder = import_official_cage(
        checkpoints[form], FIXTURE / "config.yaml", tmp_path / "policy", backbone=str(BACKBONE)
    )
    policy = DiffusionPolicy.from_pretrained(folder)
    assert isinstance(policy, CAGE) and policy.cameras == ("fixed", "in_hand") and policy.obs_horizon == 4
    obs = official_observation(golden)
    # Where a mismatch would start: the normalized proprioception, the perceiver's output.
    reference, _ = pose10_to_matrix(obs[K.PROPRIO][:, -1])
    proprio = policy.action_codec.encode(obs[K.PROPRIO], reference)
    np.testing.assert_allclose(proprio.numpy(), golden["proprio_normalized"], atol=1e-5)
    with torch.no_grad():
        tokens = policy.encode_observations(observation_batch(obs, policy.data_spec, "cpu"))
    np.testing.assert_allclose(tokens.numpy(), golden["obs_emb"], atol=1e-5)
    policy.sampling_scheduler.set_timesteps(policy.num_inference_steps)
    assert policy.sampling_scheduler.timesteps.tolist() == golden["timesteps"].tolist()
    actions = policy.predict_action(obs, noise=torch.from_numpy(golden["noise"]))
    assert actions.shape == (1, 20, 10)
    np.testing.assert_allclose(actions[0].numpy(), golden["actions"], atol=1e-4)
    with pytest.raises(ValueError, match=r"noise must have shape \(1, 20, 10\)"):
        policy.predict_action(obs, noise=torch.zeros(1, 16, 10))
    # Other noise, other actions: the comparison above is not met by any output.
    other = policy.predict_action(obs, noise=torch.from_numpy(golden["noise"]).flip(1))
    assert (other[0] - torch.from_numpy(golden["actions"])).abs().max() > 1e-2


def test_both_formats_and_model_bin_give_the_same_weights(checkpoints, tmp_path: Path) -> None:
    state = load_file(str(checkpoints["full"]))
    torch.save(state, tmp_path / "model.bin")
    folders = {
        form: import_official_cage(path, FIXTURE / "config.yaml", tmp_path / form, backbone=str(BACKBONE))
        for form, path in {**checkpoints, "bin": tmp_path / "model.bin"}.items()
    }
    weights = {
        form: DiffusionPolicy.from_pretrained(f, inference=False).state_dict() for form, f in folders.items()
    }
    for form in ("unmerged", "bin"):
        assert weights[form].keys() == weights["full"].keys()
        for key, value in weights["full"].items():
            assert torch.equal(weights[form][key], value), (form, key)
    normalizer = json.loads((folders["full"] / "normalizer.json").read_text())
    assert normalizer["representation"] == "relative_normalized"
    assert normalizer["workspace_low"] == pytest.approx([0.0, -0.5, 0.0])
    assert normalizer["workspace_high"] == pytest.approx([1.0, 0.5, 0.3])
    assert normalizer["width_max"] == pytest.approx(0.11)


def test_transformers_4_names_of_dinov2_import_alike(checkpoints, tmp_path: Path) -> None:
    """Official checkpoints written under transformers 4.x name DINOv2's attention query/key/value/dense."""
    renames = {
        ".attention.q_proj.": ".attention.attention.query.",
        ".attention.k_proj.": ".attention.attention.key.",
    }
    renames |= {
        ".attention.v_proj.": ".attention.attention.value.",
        ".attention.o_proj.": ".attention.output.dense.",
    }
    old = {}
    for key, value in load_file(str(checkpoints["full"])).items():
        for new_name, old_name in renames.items():
            key = key.replace(new_name, old_name)
        old[key] = value
    assert any(".attention.attention.query." in key for key in old)
    save_file(old, str(tmp_path / "model.safetensors"))
    config, backbone = FIXTURE / "config.yaml", str(BACKBONE)
    folders = [import_official_cage(path, config, tmp_path / name, backbone) for name, path in
               (("old", tmp_path / "model.safetensors"), ("new", checkpoints["full"]))]  # fmt: skip
    old_state, new_state = (DiffusionPolicy.from_pretrained(f, inference=False).state_dict() for f in folders)
    assert old_state.keys() == new_state.keys()
    assert all(torch.equal(old_state[k], new_state[k]) for k in new_state)


def test_cli_imports_describes_and_refuses_to_overwrite(checkpoints, tmp_path: Path, capsys) -> None:
    args = ["import", "official-cage", "--ckpt", str(checkpoints["unmerged"]), "--config"]
    args += [str(FIXTURE / "config.yaml"), "--backbone", str(BACKBONE), "--out", str(tmp_path / "p")]
    assert main(args) == 0
    assert (tmp_path / "p" / "model.safetensors").is_file()
    capsys.readouterr()
    assert main(["describe", "--policy", str(tmp_path / "p"), "--json"]) == 0
    official_counts = json.loads((FIXTURE / "counts.json").read_text())
    assert json.loads(capsys.readouterr().out)["trainable"] == official_counts["trainable"] == 393_946
    assert main(args) == 2
    assert "exists; pass --overwrite true" in capsys.readouterr().err
    args[args.index(str(BACKBONE))] = "vits14"  # random weights cannot stand in for an unmerged base
    assert main([*args[:-1], str(tmp_path / "q")]) == 2
    assert "an unmerged checkpoint has no DINOv2 base" in capsys.readouterr().err


def write_checkpoint(tmp_path: Path, change) -> Path:
    state = official_full_state_dict()
    change(state)
    save_file(state, str(tmp_path / "model.safetensors"))
    return tmp_path / "model.safetensors"


def test_every_tensor_is_mapped_or_named_in_one_error(tmp_path: Path) -> None:
    config = FIXTURE / "config.yaml"

    def run(change, name: str):
        return import_official_cage(
            write_checkpoint(tmp_path / name, change), config, tmp_path / name / "out", str(BACKBONE)
        )

    (tmp_path / "dropped").mkdir()
    with pytest.raises(
        OfficialCheckpointError, match=r"no tensor for 1 weights, e.g. \['perceiver.latents'\]"
    ):
        run(lambda s: s.pop("perceiver.latents"), "dropped")
    (tmp_path / "unknown").mkdir()
    with pytest.raises(
        OfficialCheckpointError, match=r"no place in the configured CAGE, e.g. \['extra.weight'\]"
    ):
        run(lambda s: s.update({"extra.weight": torch.zeros(1)}), "unknown")
    (tmp_path / "shape").mkdir()
    with pytest.raises(
        OfficialCheckpointError,
        match=r"perceiver.latents has shape \(1, 3, 32\) in the checkpoint, \(1, 4, 32\)",
    ):
        run(lambda s: s.update({"perceiver.latents": torch.zeros(1, 3, 32)}), "shape")
    key = "obs_encoders.in_hand_obs.model.base_model.model.layernorm.weight"
    (tmp_path / "bases").mkdir()
    with pytest.raises(
        OfficialCheckpointError, match="fixed and in_hand cameras' frozen DINOv2 bases differ"
    ):
        run(lambda s: s.update({key: s[key] + 1}), "bases")
    assert not any((tmp_path / name / "out").exists() for name in ("dropped", "unknown", "shape", "bases"))


def test_config_errors_name_the_file_and_field(checkpoints, tmp_path: Path) -> None:
    official = yaml.safe_load((FIXTURE / "config.yaml").read_text())
    official["dataset"]["act_repr"] = "delta_xyz"
    (tmp_path / "delta.yaml").write_text(yaml.safe_dump(official))
    with pytest.raises(OfficialCheckpointError, match=r"delta.yaml: dataset.act_repr is 'delta_xyz'"):
        import_official_cage(checkpoints["full"], tmp_path / "delta.yaml", tmp_path / "out", str(BACKBONE))
    del official["model"]["obs_dim"]
    official["dataset"]["act_repr"] = "rel"
    (tmp_path / "no_dim.yaml").write_text(yaml.safe_dump(official))
    with pytest.raises(OfficialCheckpointError, match=r"no_dim.yaml: missing field 'obs_dim'"):
        import_official_cage(checkpoints["full"], tmp_path / "no_dim.yaml", tmp_path / "out", str(BACKBONE))


def test_the_full_size_official_policy_maps_onto_cage_name_for_name() -> None:
    """Every tensor of the paper-size official policy (cage-real.yaml) lands on CAGE with its shape."""
    listing = json.loads(FULL_SIZE_NAMES.read_text())["keys"]
    official = {
        "model": {
            "name": "attn_unet",
            "obs_dim": 512,
            "params": {"down_dims": [256, 512, 1024], "layers_per_block": 2, "num_attn_heads": 8},
            "perceiver": {"layers": 4, "dropout": 0.1},
            "use_fixed": True,
            "use_in_hand": True,
            "image_encoder": {"name": "dinov2-large", "lora": {"r": 16, "alpha": 16, "dropout": 0.1}},
        },
        "dataset": {"obs_horizon": 4, "act_horizon": 20, "act_repr": "rel"},
    }
    with torch.device("meta"):
        policy = CAGE(**cage_arguments(official, backbone="facebook/dinov2-large"))
    ours = {k: tuple(v.shape) for k, v in policy.state_dict().items() if not k.startswith("action_codec.")}
    mapped: dict[str, tuple[int, ...]] = {}
    for key, entry in listing.items():
        name, _ = official_name(key, policy.cameras, "full-size listing")
        assert ours.get(name) == tuple(entry["shape"]), key
        mapped[name] = tuple(entry["shape"])
    assert set(mapped) == set(ours)
    # The official blocks (diffusers' `Attention`) drop after the output projection, not on the weights.
    block = policy.perceiver.self_blocks[0]
    assert block.self_attn.attention_dropout == 0.0 and block.self_attn.out_dropout.p == 0.1
    trainable = sum(int(np.prod(e["shape"])) for e in listing.values() if e["trainable"])
    assert trainable == sum(p.numel() for p in policy.parameters() if p.requires_grad) == 115_339_530
