"""Ray regressor, losses and training."""

import numpy as np
import pytest
import torch

from nacr_core import datasets, demo, regressor, training
from nacr_core import geometry as geo

TINY = regressor.RegressorConfig(patch=8, width=16, hidden=32, mappers=2, references=2)


def tiny_scene(tmp_path, n=8):
    root = demo.generate(
        tmp_path / "demo",
        demo.DemoConfig(width=64, height=48, frames_per_sequence=n, query_frames=2),
    )
    scene = datasets.load_scene(root)
    fr = scene.split("train")
    return training.TrainingImages(
        [datasets.load_image(f) for f in fr],
        np.array([f.K_33 for f in fr]),
        np.array([f.R_world_from_cam_33 for f in fr]),
        np.array([f.centre_3 for f in fr]),
    )


def test_ray_confidence_loss_matches_hand_computation():
    d = torch.tensor([[1.0, 0, 0]])
    d_gt = torch.tensor([[0.0, 1, 0]])
    m = torch.tensor([[0.0, 0, 1]])
    m_gt = torch.tensor([[0.0, 0, 3]])
    cd, cm = torch.tensor([2.0]), torch.tensor([0.5])
    # 2 * 2 + 0.5 * 4 - 0.1 * log(1) = 6
    assert training.ray_confidence_loss(d, m, cd, cm, d_gt, m_gt, 0.1).item() == pytest.approx(6.0)
    cd = torch.tensor([np.e])
    cm = torch.tensor([1.0])
    expect = np.e * 2 + 4 - 0.1 * 1.0
    assert training.ray_confidence_loss(d, m, cd, cm, d_gt, m_gt, 0.1).item() == pytest.approx(
        expect, rel=1e-6
    )


def test_training_cuts_the_ray_loss(tmp_path):
    real = tiny_scene(tmp_path)
    model = training.make_model(real, np.array([0, 3]), TINY, "cpu")
    cfg = training.TrainConfig(
        steps=200,
        lr=5e-4,
        real_per_step=4,
        synthetic_per_step=0,
        patches_per_step=256,
        log_every=40,
    )
    rows = training.train(model, real, None, cfg, seed=0)
    err = [r["value"] for r in rows if r["metric"] == "dir_err_deg"]
    assert err[-1] < err[0] / 2, err
    # predictions on the training images agree with the logged error
    assert training.centre_rays_error(model, real) < err[0] / 2


def test_gt_rays_are_plucker_rays_of_the_camera(tmp_path):
    real = tiny_scene(tmp_path, n=2)
    model = training.make_model(real, np.array([0]), TINY, "cpu")
    uv = torch.as_tensor(geo.patch_centres(64, 48, 8), dtype=torch.float64)
    d, m = training.gt_rays(
        model.double(),
        torch.as_tensor(real.K[:1]),
        torch.as_tensor(real.R[:1]),
        torch.as_tensor(real.centres[:1]),
        uv,
    )
    d_ref, m_ref = geo.plucker_rays(uv.numpy(), real.K[0], real.R[0], real.centres[0])
    dw, mw = model.to_world(d[0], m[0])
    assert np.allclose(dw.numpy(), d_ref) and np.allclose(mw.numpy(), m_ref)


def test_adversarial_gradient_reaches_only_last_blocks_and_discriminator(tmp_path):
    real = tiny_scene(tmp_path, n=2)
    model = training.make_model(real, np.array([0]), TINY, "cpu")
    x = torch.stack([regressor.image_tensor(im) for im in real.images[:2]])
    _, early, _ = model.features(x)
    logits = model.adversarial_logits(early, torch.arange(10))
    (torch.sigmoid(logits) - 1).abs().mean().backward()
    grads = {
        n: (p.grad is not None and p.grad.abs().sum() > 0) for n, p in model.named_parameters()
    }
    assert any(v for n, v in grads.items() if n.startswith("backbone.last"))
    assert any(v for n, v in grads.items() if n.startswith("discriminator"))
    others = [
        n for n, v in grads.items() if v and not n.startswith(("backbone.last", "discriminator"))
    ]
    assert others == []


def test_gradient_reversal_flips_the_extractor_gradient():
    x = torch.tensor([1.0, 2.0], requires_grad=True)
    (regressor.GradReverse.apply(x) * torch.tensor([3.0, 4.0])).sum().backward()
    assert torch.equal(x.grad, torch.tensor([-3.0, -4.0]))


def test_saved_model_reloads_to_identical_predictions(tmp_path):
    real = tiny_scene(tmp_path, n=2)
    model = training.make_model(real, np.array([0, 1]), TINY, "cpu").eval()
    x = regressor.image_tensor(real.images[0])[None]
    model.save(tmp_path / "r.pt")
    back = regressor.RayRegressor.load(tmp_path / "r.pt")
    for a, b in zip(model.predict(x), back.predict(x)):
        assert torch.equal(a, b)


def test_reference_selection_picks_one_frame_per_pose_cluster():
    rng = np.random.default_rng(0)
    centres = np.concatenate(
        [rng.normal(loc=p, scale=0.05, size=(10, 3)) for p in ([0, 0, 0], [3, 0, 0], [0, 3, 0])]
    )
    R = np.repeat(np.eye(3)[None], 30, 0)
    picks, clusters = regressor.select_references(R, centres, 3, seed=0)
    assert sorted(p // 10 for p in picks) == [0, 1, 2]
    assert list(clusters) == [0, 1, 2]
