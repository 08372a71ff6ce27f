"""Imp-ACT network: shapes at the paper's size, masking, loss, inference fusion, FLOP count, backbone weights."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from impact_hal.learning.config import ACTConfig
from impact_hal.learning.model import ACTOutput, ImpACT, ResNet, act_loss, count_flops, sinusoidal_2d

TINY = {
    "dim_model": 32,
    "n_heads": 4,
    "dim_feedforward": 64,
    "n_encoder_layers": 1,
    "n_vae_encoder_layers": 1,
    "latent_dim": 8,
    "chunk_size": 8,
    "backbone_width": 8,
    "image_size": (48, 64),
}


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """Tiny models gain nothing from intra-op threads, and on a loaded 2-core machine OpenMP's
    barrier waits make 2 threads up to 10x slower than 1."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _inputs(b: int, cfg: ACTConfig, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    images = torch.randint(0, 256, (b, cfg.n_cameras, 3, h, w), dtype=torch.uint8, generator=g)
    state = torch.randn(b, cfg.state_dim, generator=g)
    actions = torch.randn(b, cfg.chunk_size, cfg.action_dim, generator=g)
    pad = torch.zeros(b, cfg.chunk_size, dtype=torch.bool)
    pad[0, -3:] = True
    return images, state, actions, pad


def test_real_size_forward_shapes() -> None:
    torch.manual_seed(0)
    cfg = ACTConfig(image_size=(240, 320))  # paper architecture, sim resolution, 2 cameras
    model = ImpACT(cfg)
    assert 45e6 < sum(p.numel() for p in model.parameters()) < 60e6
    images, state, actions, pad = _inputs(2, cfg)
    feat = model.backbone(model._prep_images(images))
    assert feat.shape == (4, 512, 8, 10)  # stride 32, layer4 channels
    out = model(images, state, actions, pad)
    assert out.actions.shape == (2, 50, 11)
    assert out.mu is not None and out.mu.shape == (2, 32) and out.logvar is not None
    loss, metrics = act_loss(out, actions, pad, cfg.kl_weight)
    loss.backward()
    assert torch.isfinite(loss) and set(metrics) == {"l1", "kl", "loss"}
    model.eval()
    with torch.inference_mode():
        out = model(images[:1], state[:1])
    assert out.actions.shape == (1, 50, 11) and out.mu is None


def test_training_with_vae_needs_actions_and_camera_count_is_checked() -> None:
    cfg = ACTConfig(**TINY)
    model = ImpACT(cfg)
    images, state, _, _ = _inputs(2, cfg)
    with pytest.raises(ValueError, match="needs the target actions"):
        model(images, state)
    with pytest.raises(ValueError, match=r"expected \(B, 2, 3, H, W\)"):
        model.eval()(images[:, :1], state)


def test_padded_actions_do_not_reach_the_latent() -> None:
    cfg = ACTConfig(**TINY)
    model = ImpACT(cfg).eval()
    _, state, actions, pad = _inputs(2, cfg)
    mu, logvar = model.encode_latent(state, actions, pad)
    changed = actions.clone()
    changed[0, -3:] = 1e3  # only padded steps of sample 0
    mu2, logvar2 = model.encode_latent(state, changed, pad)
    torch.testing.assert_close(mu, mu2)
    torch.testing.assert_close(logvar, logvar2)
    changed[1, -1] = 1e3  # a real step of sample 1
    assert not torch.allclose(model.encode_latent(state, changed, pad)[0][1], mu[1])


def test_loss_is_masked_l1_plus_weighted_kl() -> None:
    target = torch.zeros(1, 4, 2)
    pred = torch.tensor([[[1.0, -1.0], [2.0, 0.0], [9.0, 9.0], [9.0, 9.0]]])
    pad = torch.tensor([[False, False, True, True]])
    mu, logvar = torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 0.0]])
    loss, m = act_loss(ACTOutput(pred, mu, logvar), target, pad, kl_weight=10.0)
    assert m["l1"] == pytest.approx((1 + 1 + 2 + 0) / 4)  # padded steps excluded
    assert m["kl"] == pytest.approx(0.5)  # 0.5 * mu^2 summed over latent dims
    assert float(loss) == pytest.approx(1.0 + 10.0 * 0.5)


def test_inference_fusion_and_uint8_input_match() -> None:
    torch.manual_seed(1)
    cfg = ACTConfig(**TINY)
    model = ImpACT(cfg)
    images, state, actions, pad = _inputs(4, cfg)
    for _ in range(3):  # populate BatchNorm running statistics
        model(images, state, actions, pad)
    model.eval()
    with torch.no_grad():
        ref = model(images, state).actions
        as_float = model(images.float() / 255.0, state).actions
        fused = model.prepare_for_inference()(images, state).actions
    torch.testing.assert_close(as_float, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fused, ref, rtol=1e-4, atol=1e-4)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    assert model.backbone.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        # [0, 1] floats, and a channels-last view of (B, N, H, W, 3) frames (what the policy passes)
        torch.testing.assert_close(model(images.float() / 255.0, state).actions, ref, rtol=1e-4, atol=1e-4)
        hwc = images.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
        torch.testing.assert_close(model(hwc, state).actions, fused)
    assert model.prepare_for_inference() is model  # idempotent: nothing is folded twice
    with torch.no_grad():
        torch.testing.assert_close(model(images, state).actions, fused)


def test_policy_query_matches_the_eval_model() -> None:
    """`predict_chunk` (fused model, channels-last frames, or frames resized as in training) gives
    the unfused eval model's chunk in original units."""
    import numpy as np

    from impact_hal.learning.data import images_to_tensor
    from impact_hal.learning.normalize import Normalizer
    from impact_hal.learning.policy import ImpACTPolicy

    torch.manual_seed(3)
    cfg = ACTConfig(**TINY)
    model = ImpACT(cfg)
    images_t, state_t, actions, pad = _inputs(4, cfg)
    for _ in range(2):
        model(images_t, state_t, actions, pad)
    ref_model = ImpACT(cfg).eval()
    ref_model.load_state_dict(model.state_dict())
    rng = np.random.default_rng(0)
    norm = Normalizer(
        {
            cfg.state_key: {"mean": rng.normal(size=cfg.state_dim), "std": rng.uniform(0.5, 2, cfg.state_dim)},
            cfg.action_key: {"mean": rng.normal(size=cfg.action_dim), "std": rng.uniform(0.5, 2, cfg.action_dim)},
        }
    )
    policy = ImpACTPolicy(model, norm)
    state = rng.normal(size=cfg.state_dim)
    st = torch.from_numpy(norm.normalize(cfg.state_key, state).astype(np.float32))[None]
    for hw in (cfg.image_size, (96, 128)):  # as configured; twice as large (resized)
        frames = {c: rng.integers(0, 256, (*hw, 3), dtype=np.uint8) for c in cfg.camera_names}
        with torch.no_grad():
            out = ref_model(images_to_tensor(frames, cfg.camera_names, cfg.image_size)[None], st).actions[0]
        ref = norm.unnormalize(cfg.action_key, out.double().numpy())
        np.testing.assert_allclose(policy.predict_chunk(frames, state), ref, rtol=1e-4, atol=1e-4)
    with pytest.raises(KeyError, match="no image for camera"):
        policy.predict_chunk({"wrist": frames["wrist"]}, state)
    with pytest.raises(ValueError, match="uint8"):
        policy.predict_chunk({c: f.astype(np.float32) for c, f in frames.items()}, state)


def test_flop_count_matches_torch_counter_and_attention_formula() -> None:
    from torch.utils.flop_counter import FlopCounterMode

    cfg = ACTConfig(**TINY)
    model = ImpACT(cfg).eval()
    images, state, _, _ = _inputs(1, cfg)
    flops = count_flops(model, images, state)
    with FlopCounterMode(display=False) as counter:
        model(images, state)
    # convs and linears: torch's own counter (it does not see the CPU attention kernel)
    assert flops["total"] - flops["attention"] == counter.get_total_flops()
    d, chunk = cfg.dim_model, cfg.chunk_size
    fh, fw = (-(-n // 32) for n in cfg.image_size)  # stride-32 feature map, rounded up
    tokens = 2 + cfg.n_cameras * fh * fw
    per_pair = 4 * d  # q k^T and attn v, 2 FLOP per multiply-add
    expected = per_pair * (cfg.n_encoder_layers * tokens**2 + cfg.n_decoder_layers * (chunk**2 + chunk * tokens))
    assert flops["attention"] == expected
    assert flops["total"] == flops["backbone"] + flops["transformer"] and flops["backbone"] > 0
    with FlopCounterMode(display=False) as counter:
        model.backbone(model._prep_images(images))
    assert flops["backbone"] == counter.get_total_flops()


def test_position_embedding_2d() -> None:
    pos = sinusoidal_2d(8, 10, 64)
    assert pos.shape == (80, 64)
    assert torch.cdist(pos, pos).add(torch.eye(80) * 1e3).min() > 1e-2  # every cell distinct
    torch.testing.assert_close(pos[:10, :32], pos[:1, :32].expand(10, 32))  # first half encodes y only
    torch.testing.assert_close(pos[::10, 32:], pos[:1, 32:].expand(8, 32))  # second half encodes x only


def test_local_torchvision_format_weights_load_with_frozen_batchnorm(tmp_path: Path) -> None:
    torch.manual_seed(2)
    src = ResNet((2, 2, 2, 2), 64, "batch")
    with torch.no_grad():
        for m in src.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
    state = dict(src.state_dict())
    state["fc.weight"] = torch.zeros(1000, 512)  # torchvision's classifier is ignored
    torch.save(state, tmp_path / "resnet18.pth")
    cfg = ACTConfig(
        **{**TINY, "backbone_width": 64}, pretrained_backbone=True, backbone_weights=str(tmp_path / "resnet18.pth")
    )
    assert cfg.resolved_backbone_norm == "frozen_batch"
    model = ImpACT(cfg)
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(model.backbone(x), src.eval()(x), rtol=1e-4, atol=1e-4)
    names = [n for n, _ in model.backbone.named_parameters()]
    assert names and all(n.endswith("conv1.weight") or n.endswith("conv2.weight") or "downsample.0" in n for n in names)
