"""Ray regressor, losses and training."""

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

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


@pytest.mark.parametrize("beta", [0.5, 1.0])
def test_beta_nll_weights_each_ray_by_its_confidence(beta):
    """beta-NLL: a ray's gradient is the paper's L_RC's times c^-beta, so at beta 1 the
    direction and moment get the plain squared error's gradient whatever the confidence, and
    the confidence's own optimum (c = alpha / squared error) is where it was."""
    rng = np.random.default_rng(0)
    d0, m0, dg, mg = (torch.tensor(rng.normal(size=(5, 3))) for _ in range(4))
    c0 = torch.tensor(rng.uniform(1, 50, size=(2, 5)))

    def grads(b):
        d, m, c = (x.clone().requires_grad_() for x in (d0, m0, c0))
        training.ray_confidence_loss(d, m, c[0], c[1], dg, mg, 0.1, b).backward()
        return d.grad, m.grad, c.grad

    (gd0, gm0, gc0), (gd, gm, gc) = grads(0.0), grads(beta)
    w = c0**-beta
    torch.testing.assert_close(gd, gd0 * w[0, :, None])
    torch.testing.assert_close(gm, gm0 * w[1, :, None])
    torch.testing.assert_close(gc, gc0 * w)
    if beta == 1.0:
        torch.testing.assert_close(gd, 2 * (d0 - dg) / 5)
    # at c = alpha / squared error the confidence's gradient vanishes at any beta
    e_d = ((d0 - dg) ** 2).sum(-1)
    c = (0.1 / e_d).requires_grad_()
    training.ray_confidence_loss(d0, m0, c, torch.ones(5), dg, mg, 0.1, beta).backward()
    torch.testing.assert_close(c.grad, torch.zeros(5, dtype=c.dtype))


def test_moment_weight_scales_the_moments_pull_alone():
    """A weight k on L_RC's moment term: the moments' gradient is k times the paper's L_RC's,
    the directions' is unchanged, and the moment confidence's optimum stays at alpha / its
    squared error, where its gradient vanishes."""
    rng = np.random.default_rng(1)
    d0, m0, dg, mg = (torch.tensor(rng.normal(size=(5, 3))) for _ in range(4))
    e_m = ((m0 - mg) ** 2).sum(-1)
    c0 = torch.stack([torch.tensor(rng.uniform(1, 50, size=5)), 0.1 / e_m])

    def grads(k):
        d, m, c = (x.clone().requires_grad_() for x in (d0, m0, c0))
        training.ray_confidence_loss(d, m, c[0], c[1], dg, mg, 0.1, moment_weight=k).backward()
        return d.grad, m.grad, c.grad

    (gd1, gm1, gc1), (gd, gm, gc) = grads(1.0), grads(3.0)
    torch.testing.assert_close(gd, gd1)
    # d/dm of c_m ||m - m_gt||^2 / 5 rays, times k
    torch.testing.assert_close(gm, 3.0 * 2 * c0[1, :, None] * (m0 - mg) / 5)
    torch.testing.assert_close(gm, 3.0 * gm1)
    torch.testing.assert_close(gc[0], gc1[0])
    torch.testing.assert_close(gc[1], torch.zeros(5, dtype=gc.dtype))


@pytest.mark.parametrize("turn", [0.0, 0.25])
def test_training_cuts_the_ray_loss(tmp_path, turn):
    real = tiny_scene(tmp_path)
    model = training.make_model(real, np.array([0, 3]), TINY, "cpu")
    cfg = training.TrainConfig(
        steps=200,
        lr=5e-4,
        real_per_step=4,
        synthetic_per_step=0,
        patches_per_step=256,
        log_every=40,
        turn=turn,
    )
    rows = training.train(model, real, None, cfg, seed=0)
    err = [r["value"] for r in rows if r["metric"] == "dir_err_deg"]
    assert err[-1] < err[0] / 2, err
    # predictions on the (unturned) training images agree with the logged error
    assert training.centre_rays_error(model, real) < err[0] / 2


@pytest.mark.parametrize(
    "setting, until", [({"turn": 0.25}, "turn_until"), ({"rc_beta": 1.0}, "rc_beta_until")]
)
def test_a_setting_stops_after_its_fraction_of_the_stage(tmp_path, setting, until):
    """Turned views and beta-NLL apply to the steps up to their `*_until` fraction. At 0 no
    step takes the setting, so training is step for step the one without it, while the
    setting to the end of the stage trains otherwise. Until half the stage, steps 1-3 are
    those of the setting to the end (the first logged mean is over steps 1-2, the same) and
    steps 4-6 are not (the later means differ)."""
    real = tiny_scene(tmp_path, n=4)
    cfg = training.TrainConfig(
        steps=6, real_per_step=2, synthetic_per_step=0, patches_per_step=64, log_every=2
    )

    def log(**kw):
        model = training.make_model(real, np.array([0, 1]), TINY, "cpu")
        rows = training.train(model, real, None, dataclasses.replace(cfg, **kw), seed=0)
        return [r["value"] for r in rows if r["metric"] == "loss"]

    plain = log()
    assert log(**setting, **{until: 0.0}) == plain
    full = log(**setting)
    assert full != plain
    half = log(**setting, **{until: 0.5})
    assert half[0] == full[0] and half[1] != full[1] and half[2] != full[2]


@pytest.mark.parametrize("warmup", [0.0, 0.25])
def test_learning_rate_rises_over_the_warmup_then_decays_by_a_cosine(warmup):
    """The rates against the closed form, through a resume from a saved state half-way, as a
    killed stage resumes from its checkpoint."""
    cfg = training.TrainConfig(steps=40, lr=1e-3, warmup=warmup)

    def fresh():
        opt = torch.optim.AdamW([torch.zeros(1, requires_grad=True)], lr=cfg.lr)
        return opt, training.schedule(opt, cfg)

    opt, sched = fresh()
    lrs = []
    for step in range(cfg.steps + 1):
        if step == 20:
            saved = opt.state_dict(), sched.state_dict()
            opt, sched = fresh()
            opt.load_state_dict(saved[0])
            sched.load_state_dict(saved[1])
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    w = round(warmup * cfg.steps)
    rise = [cfg.lr * (1e-3 + (1 - 1e-3) * k / w) for k in range(w)]
    k = np.arange(cfg.steps - w + 1)
    decay = cfg.lr / 100 + (cfg.lr - cfg.lr / 100) * (1 + np.cos(np.pi * k / (cfg.steps - w))) / 2
    np.testing.assert_allclose(lrs, rise + list(decay), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("warmup", [-0.1, 1.0])
def test_a_warmup_outside_the_stage_is_refused(warmup):
    cfg = training.TrainConfig(steps=40, warmup=warmup)
    opt = torch.optim.AdamW([torch.zeros(1, requires_grad=True)], lr=cfg.lr)
    with pytest.raises(ValueError, match="TrainConfig.warmup"):
        training.schedule(opt, cfg)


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


def test_unresolved_bf16_auto_is_refused():
    with pytest.raises(ValueError, match="bf16 'auto'.*native_bf16"):
        regressor.RayRegressor(dataclasses.replace(TINY, bf16="auto"))


def test_bf16_backbone_predicts_the_float32_rays(tmp_path):
    # The same weights with the backbone under bfloat16 autocast: float32 rays within the
    # rounding of bfloat16 (8-bit mantissa) of the float32 model's.
    real = tiny_scene(tmp_path, n=2)
    model = training.make_model(real, np.array([0, 1]), TINY, "cpu").eval()
    fast = regressor.RayRegressor(dataclasses.replace(TINY, bf16=True))
    fast.ref_images = model.ref_images
    fast.load_state_dict(model.state_dict())
    x = regressor.image_tensor(real.images[0])[None]
    (d, m, cd, _, _), (d16, m16, cd16, _, _) = model.predict(x), fast.eval().predict(x)
    assert d16.dtype == m16.dtype == torch.float32
    angle = torch.rad2deg(torch.acos((d * d16).sum(-1).clamp(-1, 1)))
    assert 0 < angle.max() < 0.3, angle.max()
    assert torch.allclose(m16, m, atol=0.005) and torch.allclose(cd16, cd, rtol=1e-3)
    # the adversarial branch re-runs the backbone's last blocks: in bfloat16 too, its logits
    # float32 and within bfloat16's rounding of the float32 model's
    dtypes = []
    fast.backbone.last.register_forward_hook(lambda mod, inp, out: dtypes.append(out.dtype))
    pick = torch.arange(16)
    with torch.no_grad():
        logit = model.adversarial_logits(model.features(x)[1], pick)
        logit16 = fast.adversarial_logits(fast.features(x)[1], pick)
    assert dtypes == [torch.bfloat16, torch.bfloat16, torch.bfloat16]  # query, refs, adapt
    assert logit16.dtype == torch.float32 and torch.allclose(logit16, logit, atol=0.02)


def test_reference_selection_picks_one_frame_per_pose_cluster():
    rng = np.random.default_rng(0)
    centres = np.concatenate(
        [rng.normal(loc=p, scale=0.05, size=(10, 3)) for p in ([0, 0, 0], [3, 0, 0], [0, 3, 0])]
    )
    R = np.repeat(np.eye(3)[None], 30, 0)
    picks, members = regressor.select_references(R, centres, 3, seed=0)
    assert sorted(p // 10 for p in picks) == [0, 1, 2]
    assert list(members) == [10, 10, 10]  # each pick stands for its ten poses


def test_rendering_loss_moves_a_perturbed_ray_towards_the_true_one(sphere_nerf):
    """L_R through the frozen NeRF of the analytic spheres: rays of patches on colour edges,
    moved 1.5 px across the edge (along the edge there is no photometric signal), descend the
    rendering loss back towards the true rays."""
    nerf_model, _, _, test = sphere_nerf
    for p in nerf_model.parameters():
        p.requires_grad_(False)
    cfg = regressor.RegressorConfig(patch=8, width=16, hidden=16, mappers=1, references=0)
    model = regressor.RayRegressor(cfg, np.zeros(3), 1.0)  # world frame = normalised frame
    f = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
    K, R, c, img = (
        f(x) for x in (test.K[0], test.R_world_from_cam[0], test.centres[0], test.images[0])
    )
    uv = f(geo.patch_centres(32, 24, 4))
    P = len(uv)
    image = (img / 255.0).permute(2, 0, 1)[None]

    def loss(offset_P2):  # rays through the camera centre at pixel uv + offset
        d = F.normalize(
            torch.cat([uv + offset_P2, torch.ones(P, 1)], 1) @ torch.linalg.inv(K).T @ R.T, dim=-1
        )
        m = torch.cross(c.expand(P, 3), d, dim=-1)
        Ps = lambda x: x.expand(P, *x.shape)  # noqa: E731
        return training.rendering_loss(
            nerf_model,
            model,
            d,
            m,
            Ps(R),
            Ps(c),
            Ps(K),
            image,
            torch.zeros(P, dtype=torch.long),
            uv,
            3,
        )

    # edge normal per patch: the dominant eigenvector of the structure tensor of the image
    gy, gx = np.gradient(test.images[0].astype(float).mean(-1) / 255)
    normals, strength = [], []
    for u, v in uv.numpy().astype(int):
        win = (slice(v - 4, v + 4), slice(u - 4, u + 4))
        a, b, cc = (gx[win] ** 2).sum(), (gx[win] * gy[win]).sum(), (gy[win] ** 2).sum()
        w, V = np.linalg.eigh(np.array([[a, b], [b, cc]]))
        normals.append(V[:, 1])
        strength.append(w[1])
    edge = torch.as_tensor(np.array(strength) > 0.05)
    assert edge.sum() >= 10
    sign = f(np.random.default_rng(0).choice([-1.0, 1.0], P))[:, None]
    start = 1.5 * f(np.array(normals)) * sign
    offset = start.clone().requires_grad_(True)
    opt = torch.optim.Adam([offset], lr=0.05)
    for _ in range(40):
        opt.zero_grad()
        loss(offset)[edge].sum().backward()
        opt.step()
    before, after = start.norm(dim=-1)[edge], offset.detach().norm(dim=-1)[edge]
    assert torch.median(after) < 0.5 * torch.median(before), after
    assert (after < before).float().mean() > 0.7


def test_turned_views_show_what_the_turned_camera_sees():
    # Source image = its own pixel coordinates (bilinear sampling reproduces a linear ramp
    # exactly), so each turned pixel says which source pixel it shows. Expected: the source
    # pixel that the turned camera's ray through that pixel hits, found through the world frame.
    H, W, p = 72, 96, 8
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    img = torch.as_tensor(np.stack([u, v, np.ones_like(u)]))[None]
    K = torch.tensor([[100.0, 0, 47], [0, 110, 36], [0, 0, 1]], dtype=torch.float64)[None]
    R = torch.as_tensor(geo.rotation_from_axis_angle(np.array([0.3, -0.2, 0.5])))[None]
    out, R2, whole = training.turn_views(img, K, R, 0.25, p, np.random.default_rng(3))
    R, R2, K = R[0].numpy(), R2[0].numpy(), K[0].numpy()
    angle = np.rad2deg(np.arccos((np.trace(R.T @ R2) - 1) / 2))
    narrow_fov = 2 * np.rad2deg(np.arctan(36 / 110))  # the vertical one: 36.2 deg
    assert 1.0 < angle <= 0.25 * narrow_fov and geo.is_rotation(R2)
    uv = np.stack([u.ravel(), v.ravel()], 1)
    world = geo.cam_directions(uv, K) @ R2.T
    src = (world @ R) @ K.T
    src = src[:, :2] / src[:, 2:]
    inside = ((src >= 0.5) & (src <= [W - 0.5, H - 0.5])).all(1)
    assert 0.5 < inside.mean() < 0.95  # the turn moved part of the view off the image
    got = out[0, :2].reshape(2, -1).T.numpy()
    np.testing.assert_allclose(got[inside], src[inside], atol=1e-9)
    # a patch may be drawn exactly when all of its pixels lie inside the source image
    in_img = ((src >= 0) & (src <= [W, H])).all(1).reshape(H, W)
    expect = in_img.reshape(H // p, p, W // p, p).all((1, 3)).ravel()
    np.testing.assert_array_equal(whole[0].numpy(), expect)
