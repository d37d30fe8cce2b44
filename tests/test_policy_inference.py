"""Inference as `cage evaluate` and the deployment runtime run it: cached frame tokens, one encoder call for
all cameras, keys and values fixed over the DDIM loop; the same actions as the plain path."""

from __future__ import annotations

import copy
import warnings
from contextlib import nullcontext
from types import SimpleNamespace

import pytest
import torch

from cage import constants as K
from cage.data.actions import matrix_to_pose10
from cage.deploy.inference_process import warm_up
from cage.nn.unet_blocks import ConditionalResidualBlock1D
from cage.policies import CAGE, DP, DiffusionPolicy, RISELite
from tests.test_policy_baselines import TINY_RISE, rise_batch
from tests.test_policy_cage import tiny_cage


def sliding_windows(policy: DiffusionPolicy, steps: int, interval: int, batch: int = 2):
    """Observations of ``steps`` control steps, every ``interval``-th one: the last T_o frames of each
    camera (the first frame repeated before the start), as `ObservationHistory` builds them."""
    generator = torch.Generator().manual_seed(1)
    frames = {c: torch.randint(0, 256, (batch, steps, 40, 52, 3), generator=generator, dtype=torch.uint8)
              for c in policy.cameras}  # fmt: skip
    reference = torch.eye(4).expand(batch, 4, 4).clone()
    reference[:, :3, 3] = torch.tensor([0.5, 0.0, 0.2])
    pose = matrix_to_pose10(reference, torch.full((batch,), 0.05))
    for step in range(0, steps, interval):
        index = (torch.arange(step - policy.obs_horizon + 1, step + 1)).clamp(min=0)
        yield {
            K.IMAGES: {c: f[:, index] for c, f in frames.items()},
            K.PROPRIO: pose[:, None].expand(batch, policy.obs_horizon, 10),
        }


def cached_and_plain(policy: DiffusionPolicy, **prepare) -> tuple[DiffusionPolicy, DiffusionPolicy]:
    plain = copy.deepcopy(policy).eval()
    plain.prepare_for_inference(**prepare)
    plain.token_cache = None
    cached = copy.deepcopy(policy).eval()
    cached.prepare_for_inference(**prepare)
    return cached, plain


def cached_predicts_the_plain_actions(policy: DiffusionPolicy, steps: int, interval: int) -> DiffusionPolicy:
    """Asserts that the cached copy of ``policy`` predicts the plain copy's actions along sliding windows
    (to 1e-4: the float rounding of encoding frames one at a time or all at once); returns the cached."""
    cached, plain = cached_and_plain(policy)
    for obs in sliding_windows(policy, steps, interval):
        noise = torch.randn(2, policy.action_horizon, 10)
        assert torch.allclose(cached.predict_action(obs, noise=noise), plain.predict_action(obs, noise=noise),
                              atol=1e-4)  # fmt: skip
    return cached


@pytest.mark.parametrize("merge_lora", [True, False])
def test_cached_cage_predicts_the_plain_actions_and_encodes_each_frame_once(merge_lora: bool) -> None:
    torch.manual_seed(0)
    policy = tiny_cage(obs_horizon=3)
    with torch.no_grad():  # distinct adapters per camera: a frame through the wrong one would show
        for name, parameter in policy.named_parameters():
            if "lora_B" in name:
                parameter.normal_(0.0, 0.2)
    cached, plain = cached_and_plain(policy, merge_lora=merge_lora)
    calls = []
    cached.encoder.register_forward_pre_hook(lambda *_: calls.append("forward"))
    steps, interval = 7, 1
    for obs in sliding_windows(policy, steps, interval):
        noise = torch.randn(2, policy.action_horizon, 10)
        # The DDIM steps carry the float rounding of encoding frames one at a time or all at once to ~1e-5
        # (measured up to 1.3e-5); the two cameras' frames swapped change these actions by 0.016-0.10.
        assert torch.allclose(cached.predict_action(obs, noise=noise), plain.predict_action(obs, noise=noise),
                              atol=1e-4)  # fmt: skip
    # Each of the 7 frames of 2 cameras and 2 episodes encoded once; the rest served from the cache.
    assert cached.token_cache.misses == steps * 2 * 2
    assert cached.token_cache.hits == steps * 3 * 2 * 2 - steps * 2 * 2
    assert not calls  # never the whole-window encoder call
    cached.reset()
    assert len(cached.token_cache._tokens) == 0


def test_cached_keypoint_tokens_predict_the_plain_actions() -> None:
    """The CNN's token per keypoint: L = D / 2 tokens a frame go through the cache as DINOv2's patches do."""
    torch.manual_seed(0)
    policy = CAGE(encoder="cnn", cnn_channels=(8, 8), cnn_keypoint_tokens=True, token_dim=16,
                  obs_horizon=2, action_horizon=4, image_size=28, resize_size=32, perceiver_layers=1,
                  perceiver_heads=2, unet_down_dims=(16, 32), unet_heads=2, unet_step_embed_dim=16,
                  num_inference_steps=3)  # fmt: skip
    cached = cached_predicts_the_plain_actions(policy, steps=5, interval=1)
    assert cached.token_cache.misses == 5 * 2 * 2
    batch = {K.IMAGES: {c: torch.zeros(1, 2, 3, 28, 28, dtype=torch.uint8) for c in policy.cameras}}
    assert policy.image_tokens(batch[K.IMAGES]).shape == (1, 2, 2, 8, 16)  # (b, n, t, k, d)


def test_unmerged_encoder_takes_every_camera_in_one_call() -> None:
    policy = tiny_cage().eval()
    policy.prepare_for_inference(merge_lora=False)
    calls = []
    policy.encoder.backbone.base_model.model.register_forward_pre_hook(lambda *_: calls.append(1))
    frames = {c: torch.randint(0, 256, (3, 3, 28, 28), dtype=torch.uint8) for c in policy.cameras}
    mixed = policy.encoder.encode_frames(frames)
    assert len(calls) == 1
    policy.train()  # training: one call per camera, through each camera's adapter in turn
    for module in policy.modules():
        if isinstance(module, torch.nn.Dropout):
            module.p = 0.0
    with torch.no_grad():
        per_camera = policy.encoder.encode_frames(frames)
    assert len(calls) == 1 + len(policy.cameras)
    for camera in policy.cameras:
        assert torch.allclose(mixed[camera], per_camera[camera], atol=1e-6)


def test_cached_dp_predicts_the_plain_actions() -> None:
    torch.manual_seed(0)
    policy = tiny_dp()
    cached = cached_predicts_the_plain_actions(policy, steps=6, interval=2)
    # T_o = 2, a prediction every 2nd step: windows (0, 0), (1, 2), (3, 4); five frames encoded per camera
    # and episode, the first window's repeated frame served once from the cache.
    assert cached.token_cache.misses == 5 * 2 * 2
    assert cached.token_cache.hits == 3 * 2 * 2 * 2 - 5 * 2 * 2


def test_training_never_reads_the_cache() -> None:
    policy = tiny_cage()
    policy.prepare_for_inference(merge_lora=False)
    policy.train()
    images = {c: torch.randint(0, 256, (2, policy.obs_horizon, 3, 28, 28), dtype=torch.uint8)
              for c in policy.cameras}  # fmt: skip
    policy.image_tokens(images)
    assert policy.token_cache.hits == policy.token_cache.misses == 0


def tiny_dp() -> DP:
    return DP(encoder="cnn", cnn_channels=(8, 8), feature_dim=16, image_size=28, resize_size=32,
              unet_down_dims=(16, 32), num_inference_steps=3)  # fmt: skip


@pytest.mark.parametrize("precision", ["32-true", "bf16-mixed"])
@pytest.mark.parametrize("make", [tiny_cage, tiny_dp], ids=["cage", "dp"])
def test_compiled_denoiser_predicts_the_eager_actions_from_one_graph(make, precision) -> None:
    """Every DDIM step of every prediction runs one traced graph: the condition's keys and values are all
    computed before the loop, nothing breaks the graph, and a new observation does not retrace (in bf16:
    the weight copies swapped in at each prediction are the same tensors)."""
    torch.manual_seed(0)
    eager = make().eval()
    eager.prepare_for_inference()
    eager.set_inference_precision(precision)
    compiled = copy.deepcopy(eager)
    graphs = []

    def backend(graph_module: torch.fx.GraphModule, example_inputs: list) -> object:
        graphs.append(graph_module)
        return graph_module.forward  # run as traced: the graph, without a compiler

    compiled.compile_denoiser(backend=backend)
    for obs in sliding_windows(eager, steps=5, interval=2):
        noise = torch.randn(2, eager.action_horizon, 10)
        actions = compiled.predict_action(obs, noise=noise)
        assert torch.allclose(actions, eager.predict_action(obs, noise=noise), atol=1e-5)
    assert len(graphs) == 1
    assert compiled.compiled_denoiser.compiled is not None  # never fell back to eager


@pytest.mark.parametrize(
    "make", [tiny_dp, lambda: tiny_cage(denoiser="film_unet")], ids=["dp", "cage-film-unet"]
)
def test_film_unet_policies_project_their_observation_features_once_per_prediction(make) -> None:
    """A prediction projects the observation features into every FiLM layer before its first DDIM step
    (`ConditionalUnet1D.fix_condition`), with the actions of projecting them at every step."""
    torch.manual_seed(0)
    policy = make().eval()
    policy.prepare_for_inference()
    at_every_step = copy.deepcopy(policy)
    at_every_step.fix_condition = lambda cond: cond
    films = [m.film[1] for m in policy.noise_predictor.modules() if isinstance(m, ConditionalResidualBlock1D)]
    calls = []
    for film in films:
        film.register_forward_hook(lambda *_: calls.append(1))
    for obs in sliding_windows(policy, steps=3, interval=1):
        noise = torch.randn(2, policy.action_horizon, 10)
        actions = policy.predict_action(obs, noise=noise)
        torch.testing.assert_close(
            actions, at_every_step.predict_action(obs, noise=noise), rtol=1e-4, atol=1e-4
        )
    assert films and not calls  # only the step embedding's half of each FiLM Linear ran in the loop


def test_denoiser_that_fails_to_compile_runs_eagerly_after_one_warning() -> None:
    torch.manual_seed(0)
    eager = tiny_dp().eval()
    eager.prepare_for_inference()
    policy = copy.deepcopy(eager)

    def broken(graph_module: torch.fx.GraphModule, example_inputs: list) -> object:
        raise RuntimeError("no C++ compiler found")

    policy.compile_denoiser(backend=broken)
    windows = sliding_windows(eager, steps=2, interval=1)
    with pytest.warns(
        UserWarning, match=r"compiled denoiser failed \(RuntimeError: no C\+\+ compiler found\)"
    ):
        first = next(windows)
        noise = torch.randn(2, eager.action_horizon, 10)
        actions = policy.predict_action(first, noise=noise)
    assert torch.allclose(actions, eager.predict_action(first, noise=noise), atol=1e-5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # eager from now on: no second warning, no second attempt
        policy.predict_action(next(windows))


def tiny_rise_lite() -> RISELite:
    policy = RISELite(**TINY_RISE)
    policy.action_codec.set_bounds([-0.5, -0.5, 0.0], [0.5, 0.5, 1.0], 0.11)
    _, camera_to_base = rise_batch(batch_size=1)
    policy.data_manifest = {"cameras": {"fixed": {"camera_to_base": camera_to_base.tolist()}}}
    return policy


@pytest.mark.parametrize("make", [tiny_dp, tiny_rise_lite], ids=["dp", "rise_lite"])
def test_warm_up_compiles_the_graph_real_observations_run_and_forgets_its_frames(make) -> None:
    """The deployment runtime warms a compiled policy up on a blank observation before its loop starts: the
    first real observation (other frame sizes, other depth) runs the graph already compiled."""
    torch.manual_seed(0)
    policy = make().eval()
    policy.prepare_for_inference()
    graphs = []
    policy.compile_denoiser(backend=lambda graph_module, _: graphs.append(1) or graph_module.forward)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warm-up that failed would only warn
        warm_up(policy)
    assert graphs == [1]
    if policy.token_cache is not None:
        assert len(policy.token_cache._tokens) == 0  # the blank frames are forgotten
    spec = policy.data_spec
    obs = next(sliding_windows(policy, steps=1, interval=1, batch=1))
    if spec.depth_cameras:
        batch, _ = rise_batch(batch_size=1)
        obs = {**obs, K.DEPTH: batch[K.DEPTH], K.INTRINSICS: batch[K.INTRINSICS]}
    assert torch.isfinite(policy.predict_action(obs)).all()
    assert graphs == [1] and policy.compiled_denoiser.compiled is not None


def test_bf16_predictions_run_the_networks_in_bf16_near_the_float32_actions() -> None:
    torch.manual_seed(0)
    policy = tiny_cage(obs_horizon=2).eval()
    policy.prepare_for_inference()
    outputs = []
    policy.noise_predictor.register_forward_hook(lambda _module, _args, out: outputs.append(out.dtype))
    obs = next(sliding_windows(policy, 1, 1))
    noise = torch.randn(2, policy.action_horizon, 10)
    fp32 = policy.predict_action(obs, noise=noise)
    encoded = policy.token_cache.misses
    policy.set_inference_precision("bf16-mixed")
    bf16 = policy.predict_action(obs, noise=noise)
    steps = policy.num_inference_steps
    assert outputs == [torch.float32] * steps + [torch.bfloat16] * steps
    assert policy.token_cache.misses == 2 * encoded  # float32 tokens are not served to a bf16 prediction
    assert bf16.dtype == torch.float32 and torch.isfinite(bf16).all()
    assert torch.allclose(bf16, fp32, atol=0.1 * float(fp32.abs().max()))
    with pytest.raises(ValueError, match="precision must be one of"):
        policy.set_inference_precision("bf16")


@pytest.mark.parametrize("merge_lora", [True, False])
def test_bf16_predictions_from_bf16_weight_copies_are_autocasts_bit_for_bit(merge_lora: bool) -> None:
    torch.manual_seed(0)
    policy = tiny_cage(obs_horizon=2).eval()
    policy.prepare_for_inference(merge_lora=merge_lora)  # unmerged: peft's LoRA layers on one base
    obs = next(sliding_windows(policy, 1, 1))
    noise = torch.randn(2, policy.action_horizon, 10)

    def autocast_alone() -> torch.Tensor:  # bf16-mixed without the copies: autocast casts each weight
        policy.set_inference_precision("bf16-mixed")
        policy.bf16_weights = SimpleNamespace(swapped_in=nullcontext)
        policy.token_cache.clear()
        return policy.predict_action(obs, noise=noise)

    expected = autocast_alone()
    weights = {name: p.detach().clone() for name, p in policy.named_parameters()}
    policy.set_inference_precision("bf16-mixed")
    policy.token_cache.clear()
    assert torch.equal(policy.predict_action(obs, noise=noise), expected)
    copies = policy.bf16_weights
    assert copies.nbytes > 0
    # Outside a prediction the policy holds its float32 weights, unchanged.
    assert all(p.dtype == torch.float32 and torch.equal(p, weights[n]) for n, p in policy.named_parameters())

    # Weights changed after the copies were made (a reload) are copied again, not served stale.
    with torch.no_grad():
        policy.noise_predictor.conv_in.weight.mul_(-1.0)
    changed = autocast_alone()
    assert not torch.equal(changed, expected)
    policy.set_inference_precision("bf16-mixed")
    policy.bf16_weights = copies  # the copies made from the weights before the change
    policy.token_cache.clear()
    assert torch.equal(policy.predict_action(obs, noise=noise), changed)
    policy.set_inference_precision("32-true")
    assert policy.bf16_weights is None  # the copies are freed


@pytest.mark.parametrize("precision", ["32-true", "bf16-mixed"])
@pytest.mark.parametrize("make", [tiny_cage, tiny_dp], ids=["cage", "dp"])
def test_new_weights_predict_without_the_old_weights_frame_tokens_or_bf16_copies(make, precision) -> None:
    """`load_state_dict` and `train()` (after which a phase of training, or WeightAveraging's swaps through
    ``.data``, may change the weights) drop the cached frame tokens and bf16 copies: predictions are those
    of a policy prepared with the new weights. `eval()` keeps them."""
    torch.manual_seed(0)
    policy, other = make().eval(), make().eval()
    for prepared in (policy, other):
        prepared.prepare_for_inference()
        prepared.set_inference_precision(precision)
    obs = next(sliding_windows(policy, 1, 1))
    noise = torch.randn(2, policy.action_horizon, 10)
    first = [p.detach().clone() for p in policy.parameters()]
    old, new = policy.predict_action(obs, noise=noise), other.predict_action(obs, noise=noise)
    assert not torch.allclose(old, new, atol=1e-3)
    policy.eval()
    assert len(policy.token_cache._tokens) > 0
    assert policy.bf16_weights is None or policy.bf16_weights.nbytes > 0
    clone = copy.deepcopy(policy)  # the copy's hook is its own
    clone.load_state_dict(other.state_dict())
    assert len(clone.token_cache._tokens) == 0 and len(policy.token_cache._tokens) > 0

    policy.load_state_dict(other.state_dict())
    assert len(policy.token_cache._tokens) == 0
    assert policy.bf16_weights is None or policy.bf16_weights.nbytes == 0
    assert torch.equal(policy.predict_action(obs, noise=noise), new)
    with torch.no_grad():
        for p, weight in zip(policy.parameters(), first, strict=True):
            p.data.copy_(weight)  # as WeightAveraging swaps weights: no version counter notices
    policy.train().eval()
    assert len(policy.token_cache._tokens) == 0
    assert policy.bf16_weights is None or policy.bf16_weights.nbytes == 0
    assert torch.equal(policy.predict_action(obs, noise=noise), old)
