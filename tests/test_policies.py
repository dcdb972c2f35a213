"""Policies (diffusion U-Net, IBC, LSTM-GMM): they learn, keep the action contract, survive a
state_dict round trip and reject batches that disagree with shape_meta. Tiny models, seconds each."""
from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from diffusion_policy.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer
from diffusion_policy.accel import INFERENCE_MODES, isa, prepare_inference, resolve_inference_mode
from diffusion_policy.accel.packed_conv import PackedConv, clear_packed, num_packed, pack_convs, unpack_convs
from diffusion_policy.model.diffusion.ema import EMAModel
from diffusion_policy.model.vision.obs_encoder import ObsEncoder, ShapeMetaError, crop_images
from diffusion_policy.policy.base import Policy
from diffusion_policy.policy.diffusion_unet import DiffusionUnetPolicy
from diffusion_policy.policy.ibc_dfo import IbcDfoPolicy
from diffusion_policy.policy.lstm_gmm import LstmGmmPolicy

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config" / "policy"

LOWDIM_META = {"obs": {"robot_joint_pos": {"shape": [6], "type": "low_dim"},
                       "jaw_state": {"shape": [2], "type": "low_dim"}},
               "action": {"shape": [5]}}
IMAGE_META = {"obs": {"left_rgb": {"shape": [3, 24, 24], "type": "rgb"},
                      "right_rgb": {"shape": [3, 24, 24], "type": "rgb"},
                      "robot_joint_pos": {"shape": [6], "type": "low_dim"}},
              "action": {"shape": [5]}}


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def synthetic_batch(shape_meta, batch_size=8, steps=16, seed=0):
    """Observations with a deterministic action target per sample (jaws close half-way)."""
    g = torch.Generator().manual_seed(seed)
    obs = {}
    for key, spec in shape_meta["obs"].items():
        shape = (batch_size, steps, *spec["shape"])
        obs[key] = torch.rand(shape, generator=g) if spec["type"] == "rgb" else torch.randn(shape, generator=g)
    t = torch.linspace(0, 1, steps)
    start = torch.randn(batch_size, 1, 3, generator=g) * 0.1 + torch.tensor([0.5, 0.0, 0.3])
    pos = start + t[None, :, None] * torch.tensor([0.0, 0.1, -0.2])
    close = (t[None, :] > torch.rand(batch_size, 1, generator=g) * 0.6 + 0.2).float()
    jaws = torch.stack([close, close], dim=-1)
    return {"obs": obs, "action": torch.cat([pos, jaws], dim=-1)}


def fit_normalizer(batch, shape_meta):
    n = LinearNormalizer()
    low = {k: v for k, v in batch["obs"].items() if shape_meta["obs"][k]["type"] == "low_dim"}
    n.fit({"action": batch["action"], **low}, fixed_ranges={"action": {3: (0, 1), 4: (0, 1)}})
    for k, spec in shape_meta["obs"].items():
        if spec["type"] == "rgb":
            n[k] = SingleFieldLinearNormalizer.create_image()
    return n


def train(policy, batch, steps, lr=3e-3):
    opt = torch.optim.AdamW(policy.parameters(), lr=lr)
    policy.train()
    losses = []
    for _ in range(steps):
        loss, log = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    policy.eval()
    return losses


def obs_window(batch, n):
    return {k: v[:, :n] for k, v in batch["obs"].items()}


def tiny_diffusion(shape_meta=LOWDIM_META, **kw):
    args = dict(down_dims=[32, 64], diffusion_step_embed_dim=32, num_inference_steps=8,
                crop_shape=[20, 20])
    args.update(kw)
    return DiffusionUnetPolicy(shape_meta, **args)


# ---------------------------------------------------------------------------- diffusion
def test_diffusion_lowdim_overfits_and_keeps_action_contract():
    torch.manual_seed(0)
    batch = synthetic_batch(LOWDIM_META)
    policy = tiny_diffusion()
    policy.set_normalizer(fit_normalizer(batch, LOWDIM_META))
    assert isinstance(policy, Policy)
    losses = train(policy, batch, 300)
    assert np.mean(losses[-20:]) < np.mean(losses[:10]) / 3, (np.mean(losses[:10]), np.mean(losses[-20:]))
    out = policy.predict_action(obs_window(batch, 2))
    assert out["action"].shape == (8, 8, 5) and out["action_pred"].shape == (8, 16, 5)
    assert set(out["action"][..., 3:].unique().tolist()) <= {0.0, 1.0}
    # the executed chunk is action_pred[n_obs_steps-1 : +n_action_steps] with jaws thresholded
    torch.testing.assert_close(out["action"][..., :3], out["action_pred"][:, 1:9, :3])
    assert torch.equal(out["action"][..., 3:], (out["action_pred"][:, 1:9, 3:] > 0.5).float())
    # outputs are ordinary tensors the caller may edit
    out["action"][0, 0, 0] = 0.0


class _NoisyOracleDenoiser(torch.nn.Module):
    """The exact noise for clean actions that all sit at -1 (the low edge of the normalized range,
    where the grasp height lies), plus a Gaussian error like a trained network's."""

    def __init__(self, alphas_cumprod, sigma):
        super().__init__()
        self.ac, self.sigma = alphas_cumprod, sigma

    def forward(self, x, t, cond):
        a = self.ac[int(t)]
        return (x + a.sqrt()) / (1 - a).sqrt() + self.sigma * torch.randn_like(x)


def test_clip_at_the_range_edge_biases_samples_and_the_default_margin_does_not():
    """diffusion_policy clips the clean-sample estimate at +-1: for data at -1 that cuts off only
    the downward errors and shifts every sample up by ~0.7 of its spread. The default 1.5 does not."""
    shifts = {}
    for clip_range in (1.0, 1.5):
        torch.manual_seed(0)
        policy = tiny_diffusion(clip_sample_range=clip_range, fast_inference=False, num_inference_steps=16)
        assert policy.sampler.config.clip_sample_range == clip_range
        policy.model = _NoisyOracleDenoiser(policy.sampler.alphas_cumprod, sigma=0.5)
        x = policy._sample_reference(torch.zeros(512, 1), torch.randn(512, 16, 5))
        shifts[clip_range] = float((x.mean() + 1) / x.std())
    assert shifts[1.0] > 0.4 and abs(shifts[1.5]) < 0.05, shifts
    assert tiny_diffusion().sampler.config.clip_sample_range == 1.5
    with pytest.raises(ValueError, match="clip_sample_range must be > 0"):
        tiny_diffusion(clip_sample_range=0)


@pytest.mark.parametrize("kind", ["sample", "v_prediction"])
def test_diffusion_prediction_types_train_on_their_own_targets(kind):
    """compute_loss regresses the clean actions ('sample') or the velocity ('v_prediction',
    diffusers' get_velocity), not the noise."""
    torch.manual_seed(0)
    batch = synthetic_batch(LOWDIM_META)
    policy = tiny_diffusion(prediction_type=kind)
    policy.set_normalizer(fit_normalizer(batch, LOWDIM_META))
    seen = {}

    def model(noisy, t, cond):
        seen["t"] = t
        return torch.zeros_like(noisy)

    policy.model.forward = model
    torch.manual_seed(1)
    loss, _ = policy.compute_loss(batch)
    torch.manual_seed(1)
    target = policy.normalizer["action"].normalize(batch["action"][:, :16])
    noise = torch.randn_like(target)
    goal = target if kind == "sample" else policy.noise_scheduler.get_velocity(target, noise, seen["t"])
    torch.testing.assert_close(loss, (goal ** 2).mean())
    with pytest.raises(ValueError, match="prediction_type must be"):
        tiny_diffusion(prediction_type="x0")


def test_diffusion_image_fast_sampling_matches_per_step_path_and_state_roundtrip():
    torch.manual_seed(0)
    batch = synthetic_batch(IMAGE_META, batch_size=4)
    policy = tiny_diffusion(IMAGE_META, share_rgb_model=True)
    policy.set_normalizer(fit_normalizer(batch, IMAGE_META))
    train(policy, batch, 3)
    obs = obs_window(batch, 2)
    torch.manual_seed(1)
    fast = policy.predict_action(obs)
    policy.fast_inference = False
    torch.manual_seed(1)
    ref = policy.predict_action(obs)
    torch.testing.assert_close(fast["action_pred"], ref["action_pred"], atol=1e-4, rtol=1e-4)
    policy.fast_inference = True

    clone = tiny_diffusion(IMAGE_META, share_rgb_model=True)  # fresh: no normalizer fitted
    clone.load_state_dict(policy.state_dict())
    clone.eval()
    torch.manual_seed(2)
    a = policy.predict_action(obs)
    torch.manual_seed(2)
    b = clone.predict_action(obs)
    assert torch.equal(a["action_pred"], b["action_pred"]) and torch.equal(a["action"], b["action"])


def test_diffusion_jaw_head_ablation_learns_jaws_with_bce():
    torch.manual_seed(0)
    batch = synthetic_batch(LOWDIM_META)
    policy = tiny_diffusion(jaw_head=True, jaw_head_hidden=64)
    policy.set_normalizer(fit_normalizer(batch, LOWDIM_META))
    assert policy.model.final_conv[-1].out_channels == 3  # the U-Net diffuses x, y, z only
    _, log0 = policy.compute_loss(batch)
    train(policy, batch, 200)
    _, log1 = policy.compute_loss(batch)
    assert log1["jaw_bce"] < log0["jaw_bce"] / 3
    out = policy.predict_action(obs_window(batch, 2))
    assert torch.equal(out["action"][..., 3:], (out["action_pred"][:, 1:9, 3:] > 0.5).float())
    accuracy = (out["action"][..., 3:] == batch["action"][:, 1:9, 3:]).float().mean()
    assert accuracy > 0.9


# ---------------------------------------------------------------------------- IBC
def tiny_ibc(shape_meta=LOWDIM_META, **kw):
    args = dict(horizon=16, n_obs_steps=2, n_action_steps=2, hidden_dim=128, dropout=0.0, train_n_neg=128,
                pred_n_samples=256, crop_shape=[20, 20])
    args.update(kw)
    return IbcDfoPolicy(shape_meta, **args)


def test_ibc_overfits_with_info_nce_and_keeps_action_contract():
    torch.manual_seed(0)
    batch = synthetic_batch(LOWDIM_META)
    policy = tiny_ibc()
    policy.set_normalizer(fit_normalizer(batch, LOWDIM_META))
    assert isinstance(policy, Policy)
    torch.testing.assert_close(policy.action_low, -torch.ones(5))  # limits normalization: the box is [-1, 1]
    torch.testing.assert_close(policy.action_high, torch.ones(5))
    losses = train(policy, batch, 200, lr=1e-3)
    assert np.mean(losses[-20:]) < np.mean(losses[:10]) / 10
    torch.manual_seed(1)
    out = policy.predict_action(obs_window(batch, 2))
    assert out["action"].shape == (8, 2, 5) and out["action_pred"].shape == (8, 2, 5)
    assert set(out["action"][..., 3:].unique().tolist()) <= {0.0, 1.0}
    window = batch["action"][:, policy.action_pred_offset:policy.action_pred_offset + 2]
    assert (out["action"][..., 3:] == window[..., 3:]).float().mean() > 0.9
    # DFO finds actions far closer to the demonstration than a uniform guess in the box
    assert (out["action"][..., :3] - window[..., :3]).abs().mean() < 0.5 * (window[..., :3] - window[..., :3].mean()).abs().mean() + 0.05


@pytest.mark.parametrize("variant", [
    dict(),  # diffusion_policy: constant noise, final sample
    dict(pred_n_iter=4, noise_schedule="shrink", noise_scale=0.33, noise_shrink=0.5, clip_samples=True,
         final_selection="argmax"),  # ibc repos
])
def test_ibc_dfo_variants_and_state_roundtrip(variant):
    torch.manual_seed(0)
    batch = synthetic_batch(IMAGE_META, batch_size=2)
    policy = tiny_ibc(IMAGE_META, **variant)
    policy.set_normalizer(fit_normalizer(batch, IMAGE_META))
    train(policy, batch, 2)
    clone = tiny_ibc(IMAGE_META, **variant)
    clone.load_state_dict(policy.state_dict())
    clone.eval()
    obs = obs_window(batch, 2)
    torch.manual_seed(3)
    a = policy.predict_action(obs)
    torch.manual_seed(3)
    b = clone.predict_action(obs)
    assert torch.equal(a["action"], b["action"]) and torch.equal(a["action_pred"], b["action_pred"])
    if variant.get("clip_samples"):
        normalized = policy.normalizer["action"].normalize(a["action_pred"])
        assert normalized[..., :3].abs().max() <= 1.0 + 1e-5


def test_ibc_energy_split_first_layer_is_the_concatenated_linear():
    torch.manual_seed(0)
    policy = tiny_ibc()
    feature = torch.randn(3, policy.energy.obs_in.in_features)
    candidates = torch.randn(3, 50, 10)
    torch.testing.assert_close(policy.energy.logits_concat(feature, candidates),
                               policy.energy(feature, candidates.clone()), atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------------------- LSTM-GMM
def tiny_lstm(shape_meta=LOWDIM_META, **kw):
    args = dict(horizon=10, n_obs_steps=10, rnn_hidden_dim=64, crop_shape=[20, 20])
    args.update(kw)
    return LstmGmmPolicy(shape_meta, **args)


def test_lstm_gmm_overfits_and_carries_state_between_calls():
    torch.manual_seed(0)
    batch = synthetic_batch(LOWDIM_META, steps=10)
    policy = tiny_lstm()
    policy.set_normalizer(fit_normalizer(batch, LOWDIM_META))
    assert isinstance(policy, Policy)
    losses = train(policy, batch, 300)
    assert np.mean(losses[-20:]) < np.mean(losses[:10]) - 10  # NLL, goes negative as stds shrink
    policy.reset()
    errors = []
    for t in range(10):  # one frame per call, as in a rollout
        out = policy.predict_action({k: v[:, t:t + 1] for k, v in batch["obs"].items()})
        assert out["action"].shape == (8, 1, 5) and out["action_pred"].shape == (8, 1, 5)
        assert set(out["action"][..., 3:].unique().tolist()) <= {0.0, 1.0}
        errors.append((out["action"][:, 0, :3] - batch["action"][:, t, :3]).abs().mean())
    assert torch.stack(errors).mean() < 0.1
    # the 11th call starts a fresh state (reset every rnn_horizon calls): same as after reset()
    torch.manual_seed(5)
    eleventh = policy.predict_action({k: v[:, :1] for k, v in batch["obs"].items()})
    policy.reset()
    torch.manual_seed(5)
    fresh = policy.predict_action({k: v[:, :1] for k, v in batch["obs"].items()})
    assert torch.equal(eleventh["action_pred"], fresh["action_pred"])
    # while the state is carried, the same frame gives a different (history-dependent) output
    second = policy.predict_action({k: v[:, :1] for k, v in batch["obs"].items()})
    assert not torch.allclose(second["action_pred"], fresh["action_pred"])


def test_lstm_gmm_needs_obs_for_the_whole_sequence_and_roundtrips():
    torch.manual_seed(0)
    batch = synthetic_batch(IMAGE_META, batch_size=2, steps=10)
    policy = tiny_lstm(IMAGE_META)
    policy.set_normalizer(fit_normalizer(batch, IMAGE_META))
    short = {"obs": obs_window(batch, 2), "action": batch["action"]}
    with pytest.raises(ShapeMetaError, match="n_obs_steps: 10"):
        policy.compute_loss(short)
    train(policy, batch, 2)
    clone = tiny_lstm(IMAGE_META)
    clone.load_state_dict(policy.state_dict())
    clone.eval()
    for p in (policy, clone):
        p.reset()
    for t in range(3):
        obs = {k: v[:, t:t + 1] for k, v in batch["obs"].items()}
        torch.manual_seed(t)
        a = policy.predict_action(obs)
        torch.manual_seed(t)
        b = clone.predict_action(obs)
        assert torch.equal(a["action_pred"], b["action_pred"])


# ---------------------------------------------------------------------------- speed options
def test_channels_last_and_bf16_encoder_options_keep_the_policy_usable():
    torch.manual_seed(0)
    batch = synthetic_batch(IMAGE_META, batch_size=2)
    plain = tiny_diffusion(IMAGE_META)
    plain.set_normalizer(fit_normalizer(batch, IMAGE_META))
    fast = tiny_diffusion(IMAGE_META, channels_last=True)
    state = plain.state_dict()
    fast.load_state_dict(state)
    assert all(v.is_contiguous() for v in fast.state_dict().values())  # safetensors-ready
    plain.eval()
    fast.eval()
    obs = obs_window(batch, 2)
    torch.manual_seed(4)
    a = plain.predict_action(obs)
    torch.manual_seed(4)
    b = fast.predict_action(obs)
    torch.testing.assert_close(a["action_pred"], b["action_pred"], atol=1e-4, rtol=1e-4)
    mixed = tiny_diffusion(IMAGE_META, encoder_autocast="bfloat16")
    mixed.load_state_dict(state)
    mixed.train()
    loss, _ = mixed.compute_loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and mixed.obs_encoder.trunks["left_rgb"][0].weight.grad.dtype == torch.float32
    with pytest.raises(ValueError, match="autocast_dtype"):
        tiny_diffusion(IMAGE_META, encoder_autocast="int8")


HALF_DTYPES = [pytest.param(d, marks=pytest.mark.skipif(not isa.onednn_supports(d)[0],
                                                        reason=f"{d}: {isa.onednn_supports(d)[1]}"))
               for d in ("bfloat16", "float16")]
NO_HALF = [d for d in ("bfloat16", "float16") if not isa.onednn_supports(d)[0]]


def test_packed_conv_equals_the_module_for_every_conv_kind_and_batch():
    torch.manual_seed(0)
    cases = [(torch.nn.Conv1d(6, 8, 5, padding=2), (2, 6, 16)), (torch.nn.Conv1d(6, 8, 3, 2, 1), (2, 6, 16)),
             (torch.nn.Conv1d(6, 8, 1), (2, 6, 4)), (torch.nn.ConvTranspose1d(8, 8, 4, 2, 1), (2, 8, 8)),
             (torch.nn.Conv2d(3, 8, 7, 2, 3, bias=False), (2, 3, 20, 20))]
    with torch.inference_mode():
        for conv, shape in cases:
            packed = PackedConv(conv, torch.Size(shape))
            for batch in (shape[0], 3):  # packed for one batch size, correct for another
                x = torch.randn(batch, *shape[1:])
                torch.testing.assert_close(packed(x), conv(x), atol=1e-5, rtol=1e-5)
        built_here = torch.nn.Sequential(torch.nn.Conv1d(6, 8, 5, padding=2))  # inference tensors
        assert pack_convs(built_here, min_bytes_1d=0) == 1
        x = torch.randn(2, 6, 16)
        want = torch.nn.functional.conv1d(x, built_here[0].weight, built_here[0].bias, padding=2)
        torch.testing.assert_close(built_here(x), want, atol=1e-5, rtol=1e-5)
        assert num_packed(built_here, built=True) == 1
        clear_packed(built_here)
        assert num_packed(built_here, built=True) == 0 and num_packed(built_here) == 1
        assert unpack_convs(built_here) == 1 and type(built_here[0]) is torch.nn.Conv1d


@pytest.mark.parametrize("dtype", HALF_DTYPES)
def test_packed_conv_at_half_width_is_close_where_the_cpu_has_it(dtype):
    conv = torch.nn.Conv2d(3, 8, 7, 2, 3, bias=False)
    x = torch.randn(2, 3, 20, 20)
    with torch.inference_mode():
        half = PackedConv(conv, x.shape, getattr(torch, dtype))(x)
        assert half.dtype == torch.float32
        torch.testing.assert_close(half, conv(x), atol=0.05, rtol=0.05)


# images large enough for a 2x2 trunk feature map, so the image features depend on the weights
PACKED_META = {"obs": {"left_rgb": {"shape": [3, 64, 64], "type": "rgb"},
                       "robot_joint_pos": {"shape": [6], "type": "low_dim"}},
               "action": {"shape": [5]}}


def packed_diffusion(**kw):
    # 256 channels: the U-Net's 256x256 convolutions are large enough to be packed, the others not
    policy = tiny_diffusion(PACKED_META, down_dims=[64, 256], crop_shape=[56, 56], **kw)
    assert prepare_inference(policy, "float32") == "float32"
    return policy


def predict(policy, obs, seed, **settings):
    saved = {k: getattr(policy, k) for k in settings}
    for k, v in settings.items():
        setattr(policy, k, v)
    torch.manual_seed(seed)
    out = policy.predict_action(obs)["action_pred"]
    for k, v in saved.items():
        setattr(policy, k, v)
    return out


def plain_copy_predict(policy, obs, seed):
    """The same weights through the modules' own calls and diffusion_policy's per-step sampler."""
    import copy

    plain = copy.deepcopy(policy)
    prepare_inference(plain, "plain")
    assert num_packed(plain) == 0
    return predict(plain, obs, seed, fast_inference=False)


def test_diffusion_onednn_packed_path_equals_reference_and_never_serves_stale_weights():
    torch.manual_seed(0)
    batch = synthetic_batch(PACKED_META, batch_size=2)
    policy = packed_diffusion()
    policy.set_normalizer(fit_normalizer(batch, PACKED_META))
    train(policy, batch, 2)  # training calls run the modules' own forward (gradients)
    obs = obs_window(batch, 2)
    packed = predict(policy, obs, 1)
    assert num_packed(policy.model, built=True) > 0 and num_packed(policy.obs_encoder, built=True) > 0
    ref = plain_copy_predict(policy, obs, 1)
    torch.testing.assert_close(packed, ref, atol=1e-5, rtol=1e-5)

    # a policy holding packed weights pickles (sim workers) without them, and predicts the same
    shipped = pickle.loads(pickle.dumps(policy))
    assert num_packed(shipped.model, built=True) == 0
    torch.testing.assert_close(predict(shipped, obs, 1), packed, atol=1e-5, rtol=1e-5)

    # EMA: deepcopy of a policy holding packed weights, then in-place updates of its weights
    ema = EMAModel(policy)
    averaged = ema.averaged_model
    before = predict(averaged, obs, 2)
    train(policy, batch, 1)
    ema.step(policy)  # foreach lerp, no train()/load_state_dict on the averaged model
    after = predict(averaged, obs, 2)
    assert not torch.allclose(after, before)
    torch.testing.assert_close(after, plain_copy_predict(averaged, obs, 2), atol=1e-5, rtol=1e-5)

    # in-place edits of single packed weights (U-Net, image trunk) only
    policy.eval()
    for weight in (policy.model.mid_modules[0].blocks[0][0].weight,
                   policy.obs_encoder.trunks["left_rgb"][4][0].conv1.weight):
        before = predict(policy, obs, 3)
        with torch.no_grad():
            weight.add_(torch.randn_like(weight) * weight.std())
        after = predict(policy, obs, 3)
        assert not torch.allclose(after, before)
        torch.testing.assert_close(after, plain_copy_predict(policy, obs, 3), atol=1e-5, rtol=1e-5)

    # load_state_dict: the next prediction uses the loaded weights
    other = packed_diffusion()
    other.set_normalizer(fit_normalizer(batch, PACKED_META))
    other.eval()
    want = plain_copy_predict(other, obs, 4)
    assert not torch.allclose(predict(policy, obs, 4), want)
    policy.load_state_dict(other.state_dict())
    torch.testing.assert_close(predict(policy, obs, 4), want, atol=1e-5, rtol=1e-5)
    fresh = tiny_diffusion(PACKED_META, down_dims=[64, 256], crop_shape=[56, 56])  # never packed
    fresh.set_normalizer(fit_normalizer(batch, PACKED_META))
    assert set(policy.state_dict()) == set(fresh.state_dict())  # packing adds nothing to checkpoints


def packed_policy_and_obs():
    """An untrained packed policy with a fitted normalizer, in eval mode, and an observation."""
    torch.manual_seed(0)
    batch = synthetic_batch(PACKED_META, batch_size=2)
    policy = packed_diffusion()
    policy.set_normalizer(fit_normalizer(batch, PACKED_META))
    return policy.eval(), obs_window(batch, 2)


@pytest.mark.parametrize("dtype", HALF_DTYPES)
def test_diffusion_half_precision_inference_is_opt_in_and_close(dtype):
    policy, obs = packed_policy_and_obs()
    ref = plain_copy_predict(policy, obs, 5)
    assert prepare_inference(policy, dtype) == dtype
    half = predict(policy, obs, 5)
    assert torch.isfinite(half).all() and not torch.equal(half, ref)
    torch.testing.assert_close(half[..., :3], ref[..., :3], atol=0.05, rtol=0)  # metres


@pytest.mark.parametrize("dtype", NO_HALF or [pytest.param("none", marks=pytest.mark.skip(
    reason="this CPU runs every half-width mode natively; the fallback is tested where it does not "
           "(or with CHICGRASP_FORCE_FP32=1)"))])
def test_half_precision_the_cpu_lacks_falls_back_to_float32_with_one_line(dtype, caplog):
    policy, obs = packed_policy_and_obs()
    want = predict(policy, obs, 6)
    isa.fallback.cache_clear()
    with caplog.at_level("WARNING", logger="chicgrasp.accel"):
        assert prepare_inference(policy, dtype) == "float32"
        assert prepare_inference(policy, dtype) == "float32"  # said once per process
    lines = [r.getMessage() for r in caplog.records if r.name == "chicgrasp.accel"]
    assert len(lines) == 1 and f"inference={dtype} was asked; running float32" in lines[0], lines
    assert all(m.pack_dtype == torch.float32 for m in policy.modules() if hasattr(m, "_unpacked_class"))
    torch.testing.assert_close(predict(policy, obs, 6), want, atol=1e-6, rtol=1e-6)


def test_inference_modes_resolve_per_device_and_reject_unknown_names():
    assert INFERENCE_MODES == ("auto", "plain", "float32", "bfloat16", "float16")
    assert resolve_inference_mode("auto", "cpu") == ("float32", "")
    assert resolve_inference_mode("plain", "cpu") == ("plain", "")
    assert resolve_inference_mode("auto", "cuda") == ("plain", "")
    runs, why = resolve_inference_mode("float16", "cuda")
    assert runs == "plain" and "CPU" in why
    with pytest.raises(ValueError, match="inference='int8'"):
        resolve_inference_mode("int8", "cpu")
    assert "inference_dtype" not in OmegaConf.load(CONFIG_DIR / "diffusion_unet.yaml")
    # the lstm / ibc encoders' trunks are packed too, and predict the same as the plain path
    torch.manual_seed(0)
    batch = synthetic_batch(PACKED_META, batch_size=2, steps=10)
    for policy in (IbcDfoPolicy(PACKED_META, horizon=2, n_obs_steps=2, n_action_steps=1, crop_shape=[56, 56],
                                hidden_dim=32, train_n_neg=8, pred_n_samples=16, pred_n_iter=1),):
        policy.set_normalizer(fit_normalizer(batch, PACKED_META))
        policy.eval()
        obs = {k: v[:, :2] for k, v in batch["obs"].items()}
        torch.manual_seed(7)
        ref = policy.predict_action(obs)["action_pred"]
        assert prepare_inference(policy) == "float32" and num_packed(policy.obs_encoder) > 0
        torch.manual_seed(7)
        torch.testing.assert_close(policy.predict_action(obs)["action_pred"], ref, atol=1e-4, rtol=1e-4)


# ---------------------------------------------------------------------------- encoder, errors
def test_encoder_groupnorm_only_crops_and_shared_trunk():
    meta = {"obs": {"a_rgb": {"shape": [3, 72, 72], "type": "rgb"}, "b_rgb": {"shape": [3, 72, 72], "type": "rgb"},
                    "q": {"shape": [6], "type": "low_dim"}}, "action": {"shape": [5]}}
    shared = ObsEncoder(meta, crop_shape=[64, 64], share_rgb_model=True)
    separate = ObsEncoder(meta, crop_shape=[64, 64], share_rgb_model=False)
    for enc in (shared, separate):
        mods = list(enc.modules())
        assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in mods)
        norms = [m for m in mods if isinstance(m, torch.nn.GroupNorm)]
        assert norms and all(m.num_groups == m.num_channels // 16 for m in norms)
        assert enc.out_dim == 2 * 64 + 6
    assert len(shared.trunks) == 1 and len(separate.trunks) == 2
    obs = {"a_rgb": torch.rand(3, 3, 72, 72), "b_rgb": torch.rand(3, 3, 72, 72), "q": torch.randn(3, 6)}
    shared.eval()
    assert torch.equal(shared(obs), shared(obs))  # centre crop: deterministic
    shared.train()
    torch.manual_seed(0)
    f1 = shared(obs)
    torch.manual_seed(1)
    assert not torch.allclose(f1, shared(obs))  # random crop in training
    assert f1.shape == (3, 134) and torch.equal(f1[:, 128:], obs["q"])



def test_narrow_trunk_keeps_resnet18_layout_and_scales_channels():
    """trunk_width narrows every stage (w, 2w, 4w, 8w) and keeps layers, strides, names and norms;
    width 64 is torchvision's ResNet-18 itself, so the paper's checkpoints keep their keys."""
    from diffusion_policy.model.vision.resnet import resnet18_trunk

    paper, narrow = resnet18_trunk(width=64), resnet18_trunk(width=16)
    x = torch.rand(2, 3, 56, 56)
    assert paper(x).shape == (2, 512, 2, 2) and narrow(x).shape == (2, 128, 2, 2)
    paper_keys = [k for k, _ in paper.named_parameters()]
    assert paper_keys == [k for k, _ in narrow.named_parameters()]
    convs = lambda m: [(c.kernel_size, c.stride) for c in m.modules()  # noqa: E731
                       if isinstance(c, torch.nn.Conv2d)]
    assert convs(paper) == convs(narrow) and len(convs(paper)) == 20
    n_paper = sum(p.numel() for p in paper.parameters())
    n_narrow = sum(p.numel() for p in narrow.parameters())
    assert 14 < n_paper / n_narrow < 17  # parameters (and work) scale with width squared
    norms = [m for m in narrow.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert norms and all(m.num_groups == max(1, m.num_channels // 16) for m in norms)
    with pytest.raises(ValueError, match="trunk width"):
        resnet18_trunk(width=0)
    meta = {"obs": {"a_rgb": {"shape": [3, 64, 64], "type": "rgb"}}, "action": {"shape": [5]}}
    enc = ObsEncoder(meta, crop_shape=[56, 56], trunk_width=8)
    assert enc.trunks["a_rgb"][0].out_channels == 8 and enc(
        {"a_rgb": torch.rand(2, 3, 64, 64)}).shape == (2, 64)


@pytest.mark.parametrize("method", ["diffusion_unet", "ibc_dfo", "lstm_gmm"])
def test_cpu_profile_composes_the_paper_policy_at_its_documented_size(method):
    """+profile=cpu_<method> keeps the policy class and its paper settings and shrinks only what
    the profile files say (64x64 cameras, crop 56, trunk width 16, per-method widths)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG_DIR.parent), version_base="1.3"):
        paper = compose(config_name=f"train_{method}_image")
        cpu = compose(config_name=f"train_{method}_image", overrides=[f"+profile=cpu_{method}"])
    assert cpu.policy._target_ == paper.policy._target_
    assert list(cpu.task.image_shape) == [3, 64, 64] and list(cpu.policy.crop_shape) == [56, 56]
    assert list(cpu.task.env_runner.cell.image_hw) == [64, 64]
    assert cpu.policy.trunk_width == 16 and paper.policy.trunk_width == 64
    assert (cpu.horizon, cpu.n_obs_steps, cpu.n_action_steps) == (
        paper.horizon, paper.n_obs_steps, paper.n_action_steps)  # e.g. LSTM-GMM's sequence of 10
    assert cpu.checkpoint.topk.monitor_key == "dev/success_rate" and cpu.checkpoint.topk.mode == "max"
    assert cpu.task.env_runner.seed_set == "dev"  # rollouts pick checkpoints on dev, never test
    changed = {k for k in paper.policy if k != "shape_meta" and paper.policy[k] != cpu.policy[k]}
    allowed = {"crop_shape", "trunk_width", "down_dims", "hidden_dim", "train_n_neg",
               "rnn_hidden_dim"}
    assert changed <= allowed, changed - allowed


def test_random_crop_cuts_the_drawn_windows():
    images = torch.rand(5, 3, 12, 10)
    crop = crop_images(images, (8, 7), random=True, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)  # the same draws: tops, then lefts
    tops, lefts = torch.randint(0, 5, (5,), generator=g), torch.randint(0, 4, (5,), generator=g)
    assert crop.shape == (5, 3, 8, 7)
    for i in range(5):
        assert torch.equal(crop[i], images[i, :, tops[i]:tops[i] + 8, lefts[i]:lefts[i] + 7])
    assert torch.equal(crop_images(images, (8, 7), random=False), images[:, :, 2:10, 1:8])

@pytest.mark.parametrize("mutate, words", [
    (lambda o: o.update(unknown_rgb=o["left_rgb"]), "unknown_rgb"),
    (lambda o: o.pop("right_rgb"), "right_rgb"),
    (lambda o: o.update(left_rgb=o["left_rgb"][..., :20, :20]), "left_rgb"),
    (lambda o: o.update(robot_joint_pos=o["robot_joint_pos"][..., :5]), "robot_joint_pos"),
])
def test_batch_that_disagrees_with_shape_meta_is_one_clear_error(mutate, words):
    batch = synthetic_batch(IMAGE_META, batch_size=2)
    policy = tiny_diffusion(IMAGE_META)
    policy.set_normalizer(fit_normalizer(batch, IMAGE_META))
    mutate(batch["obs"])
    for call in (lambda: policy.compute_loss(batch), lambda: policy.predict_action(obs_window(batch, 2))):
        with pytest.raises(ShapeMetaError, match=words) as err:
            call()
        assert "shape_meta" in str(err.value) and "\n" not in str(err.value)


def test_bad_shape_meta_is_rejected_at_construction():
    with pytest.raises(ShapeMetaError, match="type"):
        tiny_diffusion({"obs": {"x": {"shape": [3], "type": "depth"}}, "action": {"shape": [5]}})
    with pytest.raises(ShapeMetaError, match="crop_shape"):
        tiny_diffusion(IMAGE_META, crop_shape=[30, 30])
    with pytest.raises(ShapeMetaError, match=r"\[5\]"):
        tiny_diffusion({"obs": LOWDIM_META["obs"], "action": {"shape": [7]}})


# ---------------------------------------------------------------------------- EMA
def test_ema_warmup_decay_averages_and_state_roundtrip():
    model = torch.nn.Linear(3, 2)
    ema = EMAModel(model, power=0.75)
    decays = []
    for _ in range(4):
        with torch.no_grad():
            model.weight.add_(1.0)
        ema.step(model)
        decays.append(ema.decay)
    expected = [0.0, 0.0] + [1 - (1 + s) ** -0.75 for s in (1, 2)]  # diffusion_policy: two warm steps
    np.testing.assert_allclose(decays, expected)
    assert ema.optimization_step == 4
    assert not torch.allclose(ema.averaged_model.weight, model.weight)  # averaged, lags behind
    other = EMAModel(torch.nn.Linear(3, 2))
    other.load_state_dict(ema.state_dict())
    other.averaged_model.load_state_dict(ema.averaged_model.state_dict())
    assert other.optimization_step == 4 and other.decay == ema.decay
    assert torch.equal(other.averaged_model.weight, ema.averaged_model.weight)


# ---------------------------------------------------------------------------- hydra configs
@pytest.mark.parametrize("name, steps, overrides", [
    ("diffusion_unet", (16, 2, 8), {"down_dims": [32, 64], "diffusion_step_embed_dim": 32, "crop_shape": [20, 20]}),
    ("ibc_dfo", (2, 2, 1), {"hidden_dim": 64, "train_n_neg": 16, "crop_shape": [20, 20]}),
    ("lstm_gmm", (10, 10, 1), {"rnn_hidden_dim": 32, "crop_shape": [20, 20]}),
])
def test_policy_config_group_instantiates(name, steps, overrides):
    policy_cfg = OmegaConf.load(CONFIG_DIR / f"{name}.yaml")
    horizon, n_obs, n_act = steps
    root = OmegaConf.create({"shape_meta": IMAGE_META, "horizon": horizon, "n_obs_steps": n_obs,
                             "n_action_steps": n_act, "policy": policy_cfg})
    root.policy = OmegaConf.merge(root.policy, overrides)
    policy = instantiate(root.policy).to(torch.device("cpu"))  # the workspace moves it to its device
    assert isinstance(policy, Policy)
    batch = synthetic_batch(IMAGE_META, batch_size=2, steps=horizon)
    policy.set_normalizer(fit_normalizer(batch, IMAGE_META))
    loss, log = policy.compute_loss(batch)
    assert torch.isfinite(loss) and "loss" in log
    policy.eval()
    out = policy.predict_action(obs_window(batch, n_obs))
    assert out["action"].shape == (2, n_act, 5)
