"""DA3 backbone: our ViT reproduces the depth-anything-3 package's tokens for the same weights,
and the regressor loads such a checkpoint from a file the test writes."""

import numpy as np
import pytest
import torch

from nacr_core import regressor, training
from nacr_core.vit import DA3Vit, VitConfig, rope_2d


def reference_net():
    """The depth-anything-3 package's DINOv2 with random weights (the parity reference).
    The README's set-up command installs the package (its model code only)."""
    da3 = pytest.importorskip(
        "depth_anything_3.model.dinov2.dinov2",
        reason="pip install --no-deps depth-anything-3==0.1.1 einops omegaconf addict "
        "(the README's set-up command)",
    )
    torch.manual_seed(0)
    net = da3.DinoV2(
        name="vits",
        out_layers=[5, 7, 9, 11],
        alt_start=4,
        qknorm_start=4,
        rope_start=4,
        cat_token=True,
    ).eval()
    with torch.no_grad():  # move off the package's init so that every weight matters
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    return net


def test_tokens_match_the_package_for_the_same_weights(tmp_path):
    net = reference_net()
    path = tmp_path / "da3-small.pt"
    torch.save({f"model.backbone.{k}": v for k, v in net.state_dict().items()}, path)
    from nacr_core.vit import load_checkpoint

    ours = DA3Vit.from_state_dict(load_checkpoint(path)).eval()
    assert ours.config == VitConfig()  # ViT-S, alt/qknorm/rope from block 4, inferred
    x = torch.randn(1, 2, 3, 112, 154)
    with torch.no_grad():
        ref, _ = net(x)
        mine = ours(x, layers=(5, 7, 9, 11))
    for (f_ref, cam_ref), (f, cam) in zip(ref, mine):
        assert torch.allclose(f, f_ref, atol=1e-4)
        assert torch.allclose(cam, cam_ref, atol=1e-4)


def test_rope_rotates_by_position_differences_only():
    q = torch.randn(1, 1, 2, 8)
    k = torch.randn(1, 1, 2, 8)
    p = torch.tensor([[[1, 2], [3, 5]]])
    s = torch.tensor([[[4, 4], [6, 7]]])  # shifted by (3, 2)
    a = (rope_2d(q[:, :, :1], p[:, :1], 100) * rope_2d(k[:, :, 1:], p[:, 1:], 100)).sum()
    b = (rope_2d(q[:, :, :1], s[:, :1], 100) * rope_2d(k[:, :, 1:], s[:, 1:], 100)).sum()
    assert torch.allclose(a, b, atol=1e-5)


def test_regressor_with_da3_backbone(tmp_path):
    net = reference_net()
    path = tmp_path / "da3.pt"
    torch.save({f"backbone.{k}": v for k, v in net.state_dict().items()}, path)
    cfg = regressor.RegressorConfig(
        backbone="da3", weights=str(path), patch=14, width=32, hidden=32, mappers=2, references=2
    )
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (56, 70, 3), dtype=np.uint8) for _ in range(3)]
    real = training.TrainingImages(
        imgs,
        np.repeat(np.eye(3)[None], 3, 0) * [60, 60, 1] + [[0, 0, 35], [0, 0, 28], [0, 0, 0]],
        np.repeat(np.eye(3)[None], 3, 0),
        rng.normal(size=(3, 3)),
    )
    model = training.make_model(real, np.array([0, 1]), cfg, "cpu")
    trainable = {
        n.split(".")[1]
        for n, p in model.backbone.vit.named_parameters()
        if p.requires_grad and n.startswith("blocks.")
    }
    assert trainable == {"10", "11"}
    d, m, cd, cm, uv = model.predict(regressor.image_tensor(imgs[2])[None])
    assert d.shape == (1, 4 * 5, 3) and torch.allclose(d.norm(dim=-1), torch.ones(1, 20))
    model.save(tmp_path / "r.pt")
    path.unlink()  # the saved regressor carries its backbone; the checkpoint is not needed
    back = regressor.RayRegressor.load(tmp_path / "r.pt")
    for a, b in zip(
        model.predict(regressor.image_tensor(imgs[2])[None]),
        back.predict(regressor.image_tensor(imgs[2])[None]),
    ):
        assert torch.allclose(a, b, atol=1e-6)


def test_cached_frozen_blocks_give_identical_training(tmp_path):
    """ACE-style cache: the frozen blocks run once per image; features and a short training
    run are the same as recomputing them every step."""
    torch.manual_seed(1)
    vit = DA3Vit(VitConfig(dim=64, heads=1, depth=6, alt_start=2, qknorm_start=2, rope_start=2))
    state = {k: v + 0.02 * torch.randn_like(v) for k, v in vit.state_dict().items()}
    cfg = regressor.RegressorConfig(
        backbone="da3", patch=14, width=16, hidden=16, mappers=1, references=2
    )
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (42, 56, 3), dtype=np.uint8) for _ in range(4)]
    real = training.TrainingImages(
        imgs,
        np.repeat((np.eye(3) * [50, 50, 1] + [[0, 0, 28], [0, 0, 21], [0, 0, 0]])[None], 4, 0),
        np.repeat(np.eye(3)[None], 4, 0),
        rng.normal(size=(4, 3)),
    )

    def run(cache):
        torch.manual_seed(0)
        model = regressor.RayRegressor(cfg, real.centres.mean(0), 1.0, backbone_state=state)
        model.set_references(torch.stack([regressor.image_tensor(imgs[i]) for i in (0, 1)]))
        x = regressor.image_tensor(imgs[2])[None]
        with torch.no_grad():
            feats = model.features(x, model.frozen_state(x) if cache else None)[0]
        tc = training.TrainConfig(
            steps=3,
            real_per_step=2,
            synthetic_per_step=0,
            patches_per_step=16,
            log_every=1,
            colour_jitter=0.0,
        )
        rows = training.train(model, real, None, tc, progress=lambda _: None, cache_frozen=cache)
        return feats, [r["value"] for r in rows if r["metric"] == "loss"]

    (f0, l0), (f1, l1) = run(False), run(True)
    assert torch.allclose(f0, f1, atol=1e-5)
    assert np.allclose(l0, l1, rtol=1e-4) and len(l0) == 3
