"""GEMM-gradient convolutions: same forward bit for bit, same gradients up to summation order,
drop-in for the modules they replace, and training with them still learns."""
from __future__ import annotations

import copy
import itertools

import pytest
import torch
import torch.nn as nn

from diffusion_policy.accel.gemm_grad import (GemmGradConv1d, GemmGradConv2d,
                                                     use_gemm_weight_grad, use_native_weight_grad)
from diffusion_policy.model.diffusion.conditional_unet1d import ConditionalUnet1D
from diffusion_policy.model.vision.resnet import resnet18_trunk

CONFIGS = list(itertools.product([1, 2], [1, 3, 5], [1, 2], [0, 2], [1, 2], [True, False]))


def _pair(dim, k, s, p, d, bias, dtype):
    cls = nn.Conv1d if dim == 1 else nn.Conv2d
    native = cls(6, 5, k, s, p, d, bias=bias).to(dtype)
    gemm = use_gemm_weight_grad(copy.deepcopy(native))
    gemm.max_positions, gemm.min_weight_numel = 10 ** 6, 0  # exercise the GEMM path at every size
    return native, gemm


@pytest.mark.parametrize("dim,k,s,p,d,bias", CONFIGS)
def test_forward_is_bitwise_native_and_gradients_match_in_float64(dim, k, s, p, d, bias):
    torch.manual_seed(0)
    native, gemm = _pair(dim, k, s, p, d, bias, torch.float64)
    assert isinstance(gemm, GemmGradConv1d if dim == 1 else GemmGradConv2d)
    shape = (3, 6, 11) if dim == 1 else (3, 6, 9, 10)
    x = torch.randn(shape, dtype=torch.float64)
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    ya, yb = native(xa), gemm(xb)
    assert yb.grad_fn is not None and "GemmGradConv" in type(yb.grad_fn).__name__
    assert torch.equal(ya, yb)
    grad_out = torch.randn_like(ya)
    ya.backward(grad_out)
    yb.backward(grad_out)
    pairs = [(xa.grad, xb.grad), (native.weight.grad, gemm.weight.grad)]
    if bias:
        pairs.append((native.bias.grad, gemm.bias.grad))
    for a, b in pairs:
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)


def _uses_gemm(out: torch.Tensor) -> bool:
    """Whether a GemmGradConv backward node lies in ``out``'s autograd graph."""
    seen, todo = set(), [out.grad_fn]
    while todo:
        node = todo.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        if "GemmGradConv" in type(node).__name__:
            return True
        todo += [n for n, _ in node.next_functions]
    return False


def test_small_weights_large_outputs_and_inference_use_the_native_kernels():
    tiny = use_gemm_weight_grad(nn.Conv2d(4, 4, 3))  # 144 weights < min_weight_numel
    assert not _uses_gemm(tiny(torch.randn(2, 4, 3, 3, requires_grad=True)))
    conv = use_gemm_weight_grad(nn.Conv2d(4, 4, 3, padding=1))
    conv.min_weight_numel = 0
    x = torch.randn(2, 4, 8, 8, requires_grad=True)  # 64 output positions > max_positions
    assert "GemmGradConv" not in type(conv(x).grad_fn).__name__
    small = torch.randn(2, 4, 3, 3)
    with torch.no_grad():
        assert conv(small).grad_fn is None
    assert "GemmGradConv" in type(conv(small.requires_grad_()).grad_fn).__name__


def test_conversion_keeps_parameters_and_state_dict_and_is_reversible():
    net = nn.Sequential(nn.Conv1d(3, 4, 3), nn.Conv2d(4, 4, 1), nn.Conv1d(4, 4, 3, groups=2),
                        nn.ConvTranspose1d(4, 4, 4, 2, 1))
    params = [id(p) for p in net.parameters()]
    state = copy.deepcopy(net.state_dict())
    use_gemm_weight_grad(net)
    assert [type(m) for m in net] == [GemmGradConv1d, GemmGradConv2d, nn.Conv1d, nn.ConvTranspose1d]
    assert [id(p) for p in net.parameters()] == params
    assert net.state_dict().keys() == state.keys()
    assert all(torch.equal(v, state[k]) for k, v in net.state_dict().items())
    use_native_weight_grad(net)
    assert [type(m) for m in net] == [nn.Conv1d, nn.Conv2d, nn.Conv1d, nn.ConvTranspose1d]


def _grads(model, loss_fn):
    model.zero_grad(set_to_none=True)
    loss = loss_fn(model)
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in model.parameters()]


def _assert_same_training_step(native, gemm, loss_fn):
    loss_a, grads_a = _grads(native, loss_fn)
    loss_b, grads_b = _grads(gemm, loss_fn)
    assert torch.equal(loss_a, loss_b)  # forward untouched
    for a, b in zip(grads_a, grads_b):
        scale = a.abs().max().clamp_min(1e-12)
        assert float((a - b).abs().max() / scale) < 1e-5


def test_unet_and_resnet_gradients_match_native_in_float32():
    torch.manual_seed(0)
    unet = use_gemm_weight_grad(ConditionalUnet1D(5, 24, 16, (32, 64, 256), 5, 8))
    native_unet = use_native_weight_grad(copy.deepcopy(unet))
    sample, cond = torch.randn(4, 16, 5), torch.randn(4, 24)
    steps = torch.randint(0, 100, (4,))
    assert _uses_gemm(unet(sample, steps, cond))  # the 256-channel blocks at horizon 4
    _assert_same_training_step(native_unet, unet, lambda m: m(sample, steps, cond).square().mean())

    trunk = use_gemm_weight_grad(resnet18_trunk())
    native_trunk = use_native_weight_grad(copy.deepcopy(trunk))
    images = torch.rand(2, 3, 48, 48)  # layer4 at 2x2: GEMM gradients there
    assert _uses_gemm(trunk(images))
    _assert_same_training_step(native_trunk, trunk, lambda m: m(images).square().mean())


def test_training_a_unet_with_gemm_gradients_lowers_the_loss():
    torch.manual_seed(0)
    unet = use_gemm_weight_grad(ConditionalUnet1D(5, 8, 8, (16, 32), 5, 8))
    for m in unet.modules():
        if isinstance(m, GemmGradConv1d):
            m.min_weight_numel = 0  # a model small enough to train in seconds, on the GEMM path
    assert _uses_gemm(unet(torch.zeros(2, 16, 5), torch.zeros(2, dtype=torch.long), torch.randn(2, 8)))
    cond = torch.randn(8, 8)
    target = torch.sin(torch.linspace(0, 3, 16))[None, :, None] * cond[:, None, :5]
    steps = torch.zeros(8, dtype=torch.long)
    opt = torch.optim.AdamW(unet.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss = (unet(torch.zeros(8, 16, 5), steps, cond) - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.2 * losses[0]


def test_autocast_runs_the_native_kernels():
    conv = use_gemm_weight_grad(nn.Conv2d(4, 4, 3, padding=1))
    x = torch.randn(2, 4, 3, 3, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = conv(x)
    assert y.dtype == torch.bfloat16 and "GemmGradConv" not in type(y.grad_fn).__name__
    y.float().sum().backward()
    assert conv.weight.grad.dtype == torch.float32


def test_models_are_plain_and_the_workspace_step_converts_them_on_a_cpu_only():
    from diffusion_policy.accel import prepare_training
    from diffusion_policy.model.vision.obs_encoder import ObsEncoder

    meta = {"obs": {"cam": {"shape": [3, 32, 32], "type": "rgb"}, "q": {"shape": [2], "type": "low_dim"}},
            "action": {"shape": [5]}}
    for make in (lambda: ConditionalUnet1D(5, 8, 8, (16, 32), 5, 8), lambda: ObsEncoder(meta, crop_shape=(28, 28))):
        model = make()
        kinds = {type(m) for m in model.modules()}
        assert not kinds & {GemmGradConv1d, GemmGradConv2d}  # the class itself is plain torch
        assert prepare_training(model, "cpu") == {"gemm_conv_grad": True}
        kinds = {type(m) for m in model.modules()}
        assert kinds & {GemmGradConv1d, GemmGradConv2d} and not kinds & {nn.Conv1d, nn.Conv2d}
        assert prepare_training(model, "cpu", gemm_conv_grad=False) == {}  # and back
        assert not {type(m) for m in model.modules()} & {GemmGradConv1d, GemmGradConv2d}
        other = make()
        assert prepare_training(other, "cuda") == {}  # auto: a CPU speed-up only
        assert not {type(m) for m in other.modules()} & {GemmGradConv1d, GemmGradConv2d}
    with pytest.raises(ValueError, match="gemm_conv_grad"):
        prepare_training(make(), "cuda", gemm_conv_grad=True)
    with pytest.raises(ValueError, match="gemm_conv_grad"):
        prepare_training(make(), "cpu", gemm_conv_grad="yes")


def test_no_model_or_policy_module_imports_a_speed_up_module():
    import subprocess
    import sys

    code = ("import sys, importlib, pkgutil, diffusion_policy.model as m, diffusion_policy.policy as p\n"
            "for pkg in (m, p):\n"
            "    for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
            "        importlib.import_module(info.name)\n"
            "print(sorted(k for k in sys.modules if k.startswith('diffusion_policy.accel')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
