"""Scene NeRF: fitting beats a baseline, gradients match finite differences, contraction."""

import dataclasses
import functools

import numpy as np
import pytest
import torch
from room import AnalyticRenderer
from spheres import SPHERE_NERF, SPHERES, ring_views, sphere_depth

from nacr_core import demo, nerf
from nacr_core import geometry as geo
from nacr_core.imagestack import ImageStack
from nacr_core.nerf import encoding as nerf_encoding
from nacr_core.nerf import model as nerf_model


def test_fit_beats_constant_colour_on_held_out_views(sphere_nerf):
    model, rows, train, test = sphere_nerf
    psnrs, base, depth_err = [], [], []
    mean_colour = np.mean([im.reshape(-1, 3).mean(0) for im in train.images], 0) / 255
    for K, R, c, img in zip(test.K, test.R_world_from_cam, test.centres, test.images):
        rgb, depth, acc = model.render_image(K, R, c, 32, 24)
        psnrs.append(nerf.psnr(rgb, img / 255))
        base.append(nerf.psnr(np.broadcast_to(mean_colour, rgb.shape), img / 255))
        true = sphere_depth(K, R, c, 32, 24)
        on = np.isfinite(true) & (acc > 0.9)
        depth_err.append(np.abs(depth[on] - true[on]) / true[on])
    assert np.mean(psnrs) > np.mean(base) + 5, (psnrs, base)
    # the geometry, not only the colour: median depth on the spheres' pixels
    assert np.median(np.concatenate(depth_err)) < 0.12
    losses = [r["value"] for r in rows if r["metric"] == "loss"]
    assert losses[-1] < losses[0]


def test_median_depth_ignores_the_far_bin():
    t = torch.tensor([[1.0, 2.0, 3.0, 200.0]])
    w = torch.tensor([[0.2, 0.6, 0.2]])
    # the accumulated weight reaches 0.5 halfway through the second bin; the weighted mean
    # of the midpoints would be 0.2 * 1.5 + 0.6 * 2.5 + 0.2 * 101.5 = 21.8
    assert float(nerf.median_depth(t, w)) == pytest.approx(2.5)
    assert float(nerf.median_depth(t, w * 0.5)) == pytest.approx(2.5)  # partial opacity


def test_render_gradient_matches_finite_differences():
    torch.manual_seed(0)
    model = nerf.SceneNerf(dataclasses.replace(SPHERE_NERF, log2_table_size=10), 2).double()
    with torch.no_grad():  # a non-trivial field
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    o = torch.tensor([[0.05, -0.1, -1.2]], dtype=torch.float64, requires_grad=True)
    d = torch.tensor([[0.1, 0.05, 1.0]], dtype=torch.float64, requires_grad=True)
    with torch.no_grad():
        t, _, _, _ = model.sample(o, torch.nn.functional.normalize(d, dim=-1), jitter=False)

    def f(o_, d_):
        rgb, depth, _ = model.render(o_, d_, appearance=0, t_RS1=t)
        return rgb.sum() + 0.1 * depth.sum()

    f(o, d).backward()
    eps = 1e-6
    for x, g in ((o, o.grad), (d, d.grad)):
        num = torch.zeros(3, dtype=torch.float64)
        for k in range(3):
            e = torch.zeros_like(x)
            e[0, k] = eps
            with torch.no_grad():
                if x is o:
                    num[k] = (f(o + e, d) - f(o - e, d)) / (2 * eps)
                else:
                    num[k] = (f(o, d + e) - f(o, d - e)) / (2 * eps)
        assert torch.allclose(g[0], num, rtol=1e-4, atol=1e-7), (g, num)
        assert g.abs().max() > 1e-4  # the gradient is not trivially zero


def _hash_encoding_reference(table, x_N3, levels, log2_table, base_res, max_res):
    """Multiresolution hash encoding corner by corner, straight from Müller et al. (2022)."""
    growth = np.exp((np.log(max_res) - np.log(base_res)) / (levels - 1))
    size, offset, out = 2**log2_table, 0, []
    for lvl in range(levels):
        r = int(np.floor(base_res * growth**lvl))
        dense = (r + 1) ** 3 <= size
        scaled = x_N3 * r
        base = torch.minimum(torch.floor(scaled).clamp_min(0), torch.tensor(r - 1.0))
        frac, base = scaled - base, base.long()
        feat = 0
        for corner in range(8):
            bits = torch.tensor([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
            p = base + bits
            if dense:
                i = p[:, 0] * (r + 1) ** 2 + p[:, 1] * (r + 1) + p[:, 2]
            else:
                i = (p[:, 0] ^ (p[:, 1] * 2654435761) ^ (p[:, 2] * 805459861)) % size
            w = torch.where(bits.bool(), frac, 1 - frac).prod(1, keepdim=True)
            feat = feat + w * table[offset + i]
        out.append(feat)
        offset += (r + 1) ** 3 if dense else size
    assert offset == table.shape[0]
    return torch.cat(out, 1)


def _kernel_or_skip():
    """torch.ops.nacr_hashgrid, or the test skips, saying why."""
    ops = nerf_encoding._kernel()
    if ops is None:
        pytest.skip("the hash grid's C++ kernel did not build here (see the log's warning)")
    return ops


@pytest.fixture(params=["cpp", "torch"])
def hash_impl(request, monkeypatch):
    """Each test that takes it runs on the C++ kernel and on the PyTorch path."""
    if request.param == "torch":
        monkeypatch.setattr(nerf_encoding, "_kernel", lambda: None)
    else:
        _kernel_or_skip()
    return request.param


def test_hash_encoding_matches_a_corner_by_corner_reference(hash_impl):
    torch.manual_seed(0)
    args = (6, 2, 10, 4, 96)  # levels 0-1 dense, 2-5 hashed into 2^10 rows
    enc = nerf.HashEncoding(*args).double()
    with torch.no_grad():
        enc.table.normal_()
    x = torch.rand(500, 3, dtype=torch.float64)
    x[:3] = torch.tensor([[0.0, 0, 0], [1, 1, 1], [0.5, 1, 0]])  # the cube's faces
    x.requires_grad_(True)
    weights = torch.randn(500, 12, dtype=torch.float64)
    (enc(x) * weights).sum().backward()
    x_grad, x.grad = x.grad.clone(), None
    table = enc.table.detach().clone().requires_grad_(True)
    ref = _hash_encoding_reference(table, x, 6, 10, 4, 96)
    (ref * weights).sum().backward()
    assert torch.allclose(enc(x), ref, atol=1e-12)
    assert torch.allclose(enc.table.grad, table.grad, atol=1e-10)
    assert torch.allclose(x_grad, x.grad, atol=1e-9)  # through the trilinear weights
    assert (table.grad != 0).sum() > 1000  # the gradient reaches many rows


def test_grid_decay_is_the_sum_over_levels_of_each_levels_mean_square():
    """Level l's entries all l + 1: the decay is sum_l (l + 1)^2 and its gradient on each of
    level l's entries 2 (l + 1) / entries_l, however many rows each level has (2 dense
    levels of (r + 1)^3 rows, 4 hashed of 2^10; 2 features a row); the model sums its
    field's and its proposals' grids."""
    enc = nerf.HashEncoding(6, 2, 10, 4, 96).double()
    with torch.no_grad():
        for level, (start, rows) in enumerate(enc.level_rows):
            enc.table[start : start + rows] = level + 1.0
    assert [r for _, r in enc.level_rows] == [5**3, 8**3] + [2**10] * 4
    decay = enc.decay()
    decay.backward()
    assert float(decay.detach()) == pytest.approx(sum((lv + 1) ** 2 for lv in range(6)))
    for level, (start, rows) in enumerate(enc.level_rows):
        expected = torch.full((rows, 2), 2 * (level + 1) / (2 * rows), dtype=torch.float64)
        assert torch.allclose(enc.table.grad[start : start + rows], expected)
    model = nerf.SceneNerf(nerf.NerfConfig(), 2)
    with torch.no_grad():
        parts = [model.enc.decay()] + [p.enc.decay() for p in model.proposals]
        assert float(model.grid_decay()) == pytest.approx(float(sum(parts)))
        assert float(model.grid_decay()) > 0


def test_appearance_spread_is_the_codes_mean_squared_distance_from_their_mean():
    """Three codes of 2 values, (0, 0), (3, 0) and (0, 6): mean (1, 2), squared distances
    5, 8 and 17, so the spread is 10 and its gradient on code i is 2 (e_i - mean) / 3 (the
    mean's own gradient sums to zero over the codes)."""
    model = nerf.SceneNerf(dataclasses.replace(SPHERE_NERF, appearance_dim=2), 3).double()
    codes = torch.tensor([[0.0, 0.0], [3.0, 0.0], [0.0, 6.0]], dtype=torch.float64)
    with torch.no_grad():
        model.appearance.weight.copy_(codes)
    spread = model.appearance_spread()
    spread.backward()
    assert float(spread.detach()) == pytest.approx(10.0)
    expected = 2 * (codes - torch.tensor([1.0, 2.0], dtype=torch.float64)) / 3
    assert torch.allclose(model.appearance.weight.grad, expected)


def test_hash_kernel_gives_the_pytorch_paths_values_to_the_bit(monkeypatch):
    """float32 at the `cpu` preset's sizes: features and the table's gradient identical (the
    kernel sums in the PyTorch path's order), the points' gradient equal up to rounding. The
    point count is a multiple of 64 as the fit's batches are: PyTorch's vectorised sum takes
    another order in a shorter tail."""
    ops = _kernel_or_skip()
    torch.manual_seed(0)
    enc = nerf.HashEncoding(8, 2, 14, 16, 512)  # 3 dense levels, 5 hashed
    with torch.no_grad():
        enc.table.normal_(0, 1e-2)
    x = torch.rand(4096, 3)
    x[:3] = torch.tensor([[0.0, 0, 0], [1, 1, 1], [0.5, 1, 0]])
    weights = torch.randn(4096, 16)
    got = []
    for kernel in (ops, None):
        monkeypatch.setattr(nerf_encoding, "_kernel", lambda k=kernel: k)
        xg = x.clone().requires_grad_(True)
        enc.table.grad = None
        y = enc(xg)
        (y * weights).sum().backward()
        got.append((y.detach(), enc.table.grad, xg.grad))
    (y_k, t_k, x_k), (y_t, t_t, x_t) = got
    assert torch.equal(y_k, y_t) and torch.equal(t_k, t_t)
    assert torch.allclose(x_k, x_t, rtol=1e-5, atol=1e-6 * float(x_t.abs().max()))
    assert (t_k != 0).sum() > 10000 and x_k.abs().max() > 0


def test_hash_kernel_keeps_rows_in_range_for_non_finite_points():
    """A NaN or infinite point gives non-finite features, never a read outside the table."""
    _kernel_or_skip()
    enc = nerf.HashEncoding(4, 2, 10, 4, 64)
    x = torch.tensor([[float("nan"), 0.5, 0.5], [0.5, float("inf"), 0.5], [0.2, 0.3, 0.4]])
    y = enc(x)
    assert not torch.isfinite(y[0]).any() and not torch.isfinite(y[1]).all()
    assert torch.isfinite(y[2]).all()


def test_hash_kernel_refuses_inputs_of_the_wrong_shape():
    ops = _kernel_or_skip()
    enc = nerf.HashEncoding(4, 2, 10, 4, 64)
    args = (enc.levels, enc.primes, enc.mask)
    with pytest.raises(RuntimeError, match=r"points must be \(N, 3\)"):
        ops.forward(torch.rand(5, 2), enc.table.detach(), *args)
    with pytest.raises(RuntimeError, match="gradient must be"):
        ops.backward(torch.rand(5, 3), torch.rand(5, 3), enc.table.detach(), *args, True, True)


def test_hash_grid_choice_is_read_from_the_environment(monkeypatch):
    kernel = nerf_encoding._kernel
    monkeypatch.setattr(nerf_encoding, "_kernel", functools.cache(kernel.__wrapped__))
    monkeypatch.setenv("NACR_HASHGRID", "torch")
    assert nerf_encoding._kernel() is None  # PyTorch's path, asked for
    nerf_encoding._kernel.cache_clear()
    monkeypatch.setenv("NACR_HASHGRID", "fast")
    with pytest.raises(ValueError, match="NACR_HASHGRID='fast'"):
        nerf_encoding._kernel()


def test_hash_grid_falls_back_to_pytorch_when_the_kernel_cannot_build(monkeypatch, caplog):
    from torch.utils import cpp_extension

    def no_compiler(**kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(cpp_extension, "load", no_compiler)
    monkeypatch.setattr(
        nerf_encoding, "_kernel", functools.cache(nerf_encoding._kernel.__wrapped__)
    )
    monkeypatch.delenv("NACR_HASHGRID", raising=False)
    with caplog.at_level("WARNING", logger="nacr"):
        assert nerf_encoding._kernel() is None
    assert "C++ kernel not built (RuntimeError: no C++ compiler); using PyTorch" in caplog.text
    torch.manual_seed(0)
    enc = nerf.HashEncoding(6, 2, 10, 4, 96).double()
    x = torch.rand(50, 3, dtype=torch.float64)
    ref = _hash_encoding_reference(enc.table.detach(), x, 6, 10, 4, 96)
    assert torch.allclose(enc(x), ref, atol=1e-12)  # the PyTorch path's values


def test_table_gradient_bincount_and_index_add_agree():
    """The CPU (bincount) and CUDA (index_add_) routes of the table gradient, both on CPU."""
    g = torch.Generator().manual_seed(0)
    idx = torch.randint(0, 50, (8, 300), generator=g, dtype=torch.int32)
    w = torch.rand(8, 300, generator=g, dtype=torch.float64)
    grad = torch.randn(2, 300, generator=g, dtype=torch.float64)
    expect = torch.zeros(50, 2, dtype=torch.float64)
    for k in range(8):  # one corner at a time, one point at a time
        for m in range(300):
            expect[idx[k, m]] += w[k, m] * grad[:, m]
    for bincount in (True, False):
        got = nerf_encoding._table_grad(idx, w, grad, 50, bincount)
        assert got.dtype == torch.float64 and torch.allclose(got, expect, atol=1e-12)


@pytest.mark.parametrize("degree", [3, 1, 0])
def test_field_colour_is_the_mlp_of_features_direction_and_appearance(degree):
    torch.manual_seed(0)
    config = dataclasses.replace(SPHERE_NERF, log2_table_size=10, sh_degree=degree)
    model = nerf.SceneNerf(config, 3).double()
    x = torch.randn(4, 5, 3, dtype=torch.float64)
    d = torch.nn.functional.normalize(torch.randn(4, 3, dtype=torch.float64), dim=-1)
    app = torch.randn(4, model.config.appearance_dim, dtype=torch.float64)
    density, rgb = model.field(x, d, app)
    h = model.density_mlp(model.enc(nerf_model._to_unit_cube(x.reshape(-1, 3)))).reshape(4, 5, -1)
    sh = nerf.sh_encoding(d)[:, : (degree + 1) ** 2]
    inputs = torch.cat(  # every sample's input, the per-ray terms repeated
        [h[..., 1:], sh[:, None].expand(4, 5, -1), app[:, None].expand(4, 5, -1)], -1
    )
    assert torch.allclose(rgb, torch.sigmoid(model.colour_mlp(inputs)), atol=1e-12)
    assert torch.allclose(density, torch.nn.functional.softplus(h[..., 0] - 1), atol=1e-12)
    # the same points seen along other directions: the same colour at degree 0 only
    _, rgb_turned = model.field(x, d.flip(0), app)
    assert torch.allclose(rgb_turned, rgb, atol=1e-12) == (degree == 0)


def test_sh_degree_outside_0_to_3_is_refused():
    with pytest.raises(ValueError, match="sh_degree"):
        nerf.SceneNerf(dataclasses.replace(SPHERE_NERF, sh_degree=4), 3)


def test_contraction():
    x = torch.randn(1000, 3)
    x = x / x.norm(dim=1, keepdim=True) * torch.rand(1000, 1)  # inside the unit ball
    assert torch.equal(nerf.contract(x), x)
    far = torch.randn(1000, 3) * 1e4
    y = nerf.contract(far)
    assert (y.norm(dim=1) < 2).all() and (y.norm(dim=1) > 1.9).all()
    assert torch.allclose(
        torch.nn.functional.normalize(y, dim=1),
        torch.nn.functional.normalize(far, dim=1),
        atol=1e-6,
    )


def test_save_load_renders_identically(tmp_path):
    model = nerf.SceneNerf(SPHERE_NERF, 3, centre_3=(1.0, 2.0, 3.0), scale=0.5)
    model.save(tmp_path / "n.pt")
    back = nerf.SceneNerf.load(tmp_path / "n.pt")
    K = geo.intrinsics_matrix(20, 20, 8, 6)
    a = model.eval().render_image(K, np.eye(3), np.array([1.0, 2.0, 1.0]), 16, 12)
    b = back.render_image(K, np.eye(3), np.array([1.0, 2.0, 1.0]), 16, 12)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert float(back.scale) == pytest.approx(0.5)


def test_bound_leaves_no_density_beyond_it_and_survives_a_reload(tmp_path):
    """With a bound of 0.5 about the normalised origin the field's density is the unbounded
    model's inside it and 0 beyond; a ray that stays beyond it renders nothing, in the field
    or the proposals, while one through the origin is opaque; the saved model keeps its
    bound, and one saved without a bound loads unbounded."""
    torch.manual_seed(0)
    model = nerf.SceneNerf(SPHERE_NERF, 1).eval()
    with torch.no_grad():  # dense everywhere
        model.density_mlp[-1].bias[0] = 5.0
        for p in model.proposals:
            p.mlp[-1].bias.fill_(5.0)
    x = torch.tensor([[[0.3, 0.0, 0.0], [0.0, 0.8, 0.0]]])
    d = torch.tensor([[1.0, 0.0, 0.0]])
    app = model.appearance_codes(None, 1)
    beyond, through = torch.tensor([[-2.0, 0.8, 0.0]]), torch.tensor([[-2.0, 0.0, 0.0]])
    with torch.no_grad():
        free = model.field(x, d, app)[0]
        model.bound = 0.5
        bounded = model.field(x, d, app)[0]
        assert float(bounded[0, 0]) == float(free[0, 0]) > 0 and float(bounded[0, 1]) == 0
        assert all(float(w.sum()) == 0 for w in model.sample(beyond, d, jitter=False)[3])
        assert float(model.render(beyond, d)[2]) == 0
        assert float(model.render(through, d)[2]) > 0.5
    model.save(tmp_path / "n.pt")
    back = nerf.SceneNerf.load(tmp_path / "n.pt")
    assert float(back.bound) == 0.5
    with torch.no_grad():
        assert float(back.render(beyond, d)[2]) == 0
    blob = torch.load(tmp_path / "n.pt", weights_only=True)
    del blob["bound"]  # as saved before the bound existed: unbounded
    torch.save(blob, tmp_path / "old.pt")
    with torch.no_grad():
        assert float(nerf.SceneNerf.load(tmp_path / "old.pt").render(beyond, d)[2]) > 0.5


def test_content_bound_is_the_setting_times_the_contents_99th_percentile_radius():
    """995 points 0.2 from the centre and 5 strays 5 away: the 99th percentile is 0.2, 0.6 in
    normalised units at scale 3, and a setting of 1.5 bounds at 0.9; a scene-centric capture,
    the setting at 0 or too few points leave the field unbounded."""
    rng = np.random.default_rng(0)
    u = rng.normal(size=(1000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    centre = np.array([1.0, -2.0, 0.5])
    pts = centre + u * np.r_[np.full(995, 0.2), np.full(5, 5.0)][:, None]
    cfg = dataclasses.replace(nerf.NerfConfig(), object_bound=1.5)
    assert nerf.content_bound(pts, centre, 3.0, "object", cfg) == pytest.approx(0.9)
    assert nerf.content_bound(pts, centre, 3.0, "scene", cfg) == 0
    assert nerf.content_bound(pts, centre, 3.0, "object", nerf.NerfConfig()) == 0
    assert nerf.content_bound(pts[:99], centre, 3.0, "object", cfg) == 0


def test_normalisation_object_and_scene_centric():
    """A ring of cameras of radius 1 around content: a compact object (radius 0.1, off the
    ring's axis) is object-centric (its median to the origin, cameras to radius 1.5); content
    enclosing the cameras, or none, keeps the camera-centroid rule (cameras to radius 0.5)."""
    rng = np.random.default_rng(0)
    a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    cams = np.stack([np.cos(a), np.sin(a), np.full_like(a, 0.3)], 1) + [5.0, 0, 0]
    ball = rng.normal(size=(2000, 3))
    ball /= np.linalg.norm(ball, axis=1, keepdims=True)
    ball *= rng.uniform(0, 1, (2000, 1)) ** (1 / 3)
    cfg = nerf.NerfConfig()
    obj_centre = np.array([5.05, 0.0, 0.0])
    centre, scale, kind = nerf.normalisation(cams, cfg, obj_centre + 0.1 * ball)
    assert kind == "object"
    np.testing.assert_allclose(centre, obj_centre, atol=0.01)
    cam_r = np.linalg.norm(cams - centre, axis=1).max()
    assert scale == pytest.approx(1.5 / cam_r)
    for content in (np.array([5.0, 0, 0]) + 3.0 * ball, None, obj_centre + 0.1 * ball[:50]):
        centre, scale, kind = nerf.normalisation(cams, cfg, content)
        assert kind == "scene"
        np.testing.assert_allclose(centre, [5.0, 0, 0.3], atol=1e-9)
        assert scale == pytest.approx(0.5)  # the cameras are 1 from their centroid
    off = dataclasses.replace(cfg, object_camera_radius=0.0)
    assert nerf.normalisation(cams, off, obj_centre + 0.1 * ball)[2] == "scene"


@pytest.mark.parametrize("stacked", [False, True])
def test_ray_sampler_matches_every_pixels_ray(stacked, tmp_path):
    """Rays made when drawn equal the rays of every pixel of two views of different sizes,
    whether the images are a list or a memory-mapped `ImageStack`."""
    rng = np.random.default_rng(1)
    Ks = [geo.intrinsics_matrix(30, 31, 8, 6), geo.intrinsics_matrix(40, 40, 10.5, 7.5)]
    Rs = [geo.rotation_from_axis_angle(rng.normal(size=3)) for _ in range(2)]
    cs = [rng.normal(size=3) for _ in range(2)]
    imgs = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in ((12, 16), (15, 21))]
    stack = ImageStack.write(iter(imgs), tmp_path) if stacked else imgs
    views = nerf.TrainingViews(stack, Ks, Rs, cs, [3, 7])
    o, d, rgb, ids = views.sampler().rays(np.arange(12 * 16 + 15 * 21))
    for k, (lo, hi) in enumerate([(0, 192), (192, 192 + 315)]):
        h, w = imgs[k].shape[:2]
        ow, dw = geo.pixel_rays(Ks[k], Rs[k], cs[k], w, h)
        np.testing.assert_allclose(o[lo:hi].numpy(), ow, atol=1e-6)
        np.testing.assert_allclose(d[lo:hi].numpy(), dw, atol=1e-6)
        np.testing.assert_array_equal(rgb[lo:hi].numpy(), imgs[k].reshape(-1, 3) / np.float32(255))
        assert set(ids[lo:hi].tolist()) == {[3, 7][k]}


def test_masked_render_matches_the_full_render_on_the_mask(sphere_nerf):
    model, _, _, test = sphere_nerf
    K, R, c = test.K[0], test.R_world_from_cam[0], test.centres[0]
    mask = np.random.default_rng(0).random((24, 32)) < 0.2
    full = model.render_image(K, R, c, 32, 24)
    part = model.render_image(K, R, c, 32, 24, mask=mask)
    for f, p in zip(full, part, strict=True):
        np.testing.assert_allclose(p[mask], f[mask], rtol=1e-5, atol=1e-6)
    assert (part[0][~mask] == 0).all() and np.isnan(part[1][~mask]).all()
    assert (part[2][~mask] == 0).all()
    none = model.render_image(K, R, c, 32, 24, mask=np.zeros((24, 32), bool))
    assert np.isnan(none[1]).all() and not none[2].any()


def sphere_opacity(model, views, on: bool) -> float:
    """Mean accumulated opacity of the rays of `views` (32 x 24) that hit a sphere (`on`)
    or that miss every sphere."""
    picked = []
    for K, R, c in zip(views.K, views.R_world_from_cam, views.centres):
        _, _, acc = model.render_image(K, R, c, 32, 24)
        picked.append(acc[np.isfinite(sphere_depth(K, R, c, 32, 24)) == on])
    return float(np.concatenate(picked).mean())


def test_opacity_weight_clears_floaters_around_an_object_on_a_black_backdrop():
    """The spheres on black, fitted with the preset's opacity weight: in held-out views the
    rays that miss every sphere accumulate little opacity (0.96 without the weight at this
    budget), and the rays that hit one keep more than they do. On black the fit is poor at
    this budget (train PSNR about 14 dB) and the spheres are not opaque; at 0.01 the weight
    empties the whole field, spheres included (docs/EXPERIMENTS.md: Held-out NeRF error)."""
    black = np.zeros(3)
    train, test = ring_views(16, background=black), ring_views(4, phase=0.3, background=black)
    cfg = dataclasses.replace(SPHERE_NERF, opacity_weight=0.003)
    model, _ = nerf.fit(train, cfg, seed=0)
    assert sphere_opacity(model, test, on=False) < 0.35
    assert sphere_opacity(model, test, on=True) > 0.3


def test_learned_background_clears_floaters_around_an_object_on_a_white_backdrop(tmp_path):
    """The spheres on white, fitted with the opacity weight and the learned background: the
    background learns white, and in held-out views the rays that miss every sphere
    accumulate little opacity. With the opacity weight alone (an empty ray renders black)
    they accumulated 1.0 at this budget and the views rendered at 13.6 dB against 18.9 dB
    (docs/EXPERIMENTS.md: Held-out NeRF error)."""
    white = np.ones(3)
    train, test = ring_views(16, background=white), ring_views(4, phase=0.3, background=white)
    cfg = dataclasses.replace(SPHERE_NERF, opacity_weight=0.01, learned_background=True)
    model, _ = nerf.fit(train, cfg, seed=0)
    np.testing.assert_allclose(torch.sigmoid(model.background).detach().numpy(), 1, atol=0.02)
    assert sphere_opacity(model, test, on=False) < 0.15
    model.save(tmp_path / "nerf.pt")  # the colour is part of the saved model
    again = nerf.SceneNerf.load(tmp_path / "nerf.pt")
    K, R, c = test.K[0], test.R_world_from_cam[0], test.centres[0]
    np.testing.assert_array_equal(
        again.render_image(K, R, c, 32, 24)[0], model.render_image(K, R, c, 32, 24)[0]
    )


def test_backdrop_weight_clears_floaters_that_only_the_backdrop_hides():
    """The spheres on white with a learned background (learned white): density in front of
    the backdrop costs no colour in the views that see it against white, and in held-out
    views the rays that miss every sphere accumulated 0.27 opacity at this budget. Weighing
    the opacity of the rays whose pixel shows the background's colour clears them, and the
    spheres stay opaque."""
    white = np.ones(3)
    train, test = ring_views(16, background=white), ring_views(4, phase=0.3, background=white)
    cfg = dataclasses.replace(SPHERE_NERF, learned_background=True, backdrop_weight=0.1)
    model, _ = nerf.fit(train, cfg, seed=0)
    assert sphere_opacity(model, test, on=False) < 0.08
    assert sphere_opacity(model, test, on=True) > 0.7


def test_object_bound_clears_floaters_around_an_object_on_a_white_backdrop():
    """The spheres on white with a learned background and no opacity term: in held-out views
    the rays that miss every sphere accumulated 0.27 opacity at this budget. With no density
    beyond 1.25 times the spheres' radius (`content_bound` of points on their surfaces) they
    accumulate little, and the spheres stay opaque."""
    rng = np.random.default_rng(0)
    u = rng.normal(size=(300, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    surface = np.concatenate([np.asarray(c) + r * u for c, r, _ in SPHERES])
    white = np.ones(3)
    train, test = ring_views(16, background=white), ring_views(4, phase=0.3, background=white)
    cfg = dataclasses.replace(SPHERE_NERF, learned_background=True, object_bound=1.25)
    centre, scale, _ = nerf.normalisation(np.array(train.centres), cfg)
    bound = nerf.content_bound(surface, centre, scale, "object", cfg)
    model, _ = nerf.fit(train, cfg, seed=0, bound=bound)
    assert sphere_opacity(model, test, on=False) < 0.1
    assert sphere_opacity(model, test, on=True) > 0.7


def test_room_nerf_renders_held_out_views_above_a_psnr_floor():
    """The demo room's NeRF at the test budget (24 exact 64 x 48 views along a loop, 400
    steps) against the exact ray caster on 4 views between them: 18.4 dB on average when
    the floor was set (15.9-21.2 dB a view), so 16.5 dB is the floor with a margin."""
    room = AnalyticRenderer()
    w, h = 64, 48
    K = demo.intrinsics(demo.DemoConfig(width=w, height=h))

    def views(n, phase):
        poses = demo.trajectory(np.random.default_rng(3), n, phase=phase, radius=0.6, height=1.25)
        imgs = [
            (room.render_image(K, R, c, w, h)[0] * 255).round().astype(np.uint8) for R, c in poses
        ]
        return nerf.TrainingViews(
            imgs, [K] * n, [R for R, _ in poses], [c for _, c in poses], list(range(n))
        )

    train, test = views(24, 0.0), views(4, 0.37)
    model, _ = nerf.fit(train, SPHERE_NERF, seed=0)
    psnrs = [
        nerf.psnr(model.render_image(K, R, c, w, h)[0], img / 255.0)
        for img, R, c in zip(test.images, test.R_world_from_cam, test.centres)
    ]
    assert np.mean(psnrs) > 16.5


def test_steps_grow_with_the_square_root_of_the_images_past_steps_frames():
    cfg = nerf.NerfConfig(steps=2500, steps_frames=320)
    assert [cfg.steps_for(n) for n in (80, 320, 1280, 4000)] == [2500, 2500, 5000, 8839]
    assert nerf.NerfConfig(steps=2500).steps_for(4000) == 2500  # steps_frames 0: fixed


def test_keypoint_depth_error_is_the_median_relative_error_of_the_rendered_depth():
    """A renderer whose depth runs 3% long on every ray to a plane 2 units ahead of the camera
    is 0.03 off at any keypoints; an exact one 0; no keypoints give None."""
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    views = nerf.TrainingViews([np.zeros((48, 64, 3), np.uint8)], [K], [np.eye(3)], [np.zeros(3)])
    uv = np.random.default_rng(1).uniform([0, 0], [64, 48], (500, 2))
    z = 2.0 * np.linalg.norm(np.c_[(uv - K[:2, 2]) / 50.0, np.ones(len(uv))], axis=1)
    sparse = (np.zeros(len(uv), int), uv, z)

    class Plane:
        centre = torch.zeros(3)

        def __init__(self, stretch):
            self.stretch = stretch

        def render_chunked(self, o, d):
            return None, self.stretch * (2.0 - o[:, 2]) / d[:, 2], None

    sampler = views.sampler()
    assert nerf.keypoint_depth_error(Plane(1.03), sampler, sparse) == pytest.approx(0.03, abs=1e-5)
    assert nerf.keypoint_depth_error(Plane(1.0), sampler, sparse, limit=50) < 1e-5
    none = (np.zeros(0, int), np.zeros((0, 2)), np.zeros(0))
    assert nerf.keypoint_depth_error(Plane(1.0), sampler, none) is None
