"""reproject_with_depth: the round trip of geometric consistency, against a hand computation and the public
code's arithmetic (written out here with numpy)."""

import numpy as np
import torch

from mvstta.geometry import pixel_coordinates_in_source, relative_pose, reproject_with_depth


def _cameras():
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]], dtype=torch.float64)
    E_ref = torch.eye(4, dtype=torch.float64)
    E_src = torch.eye(4, dtype=torch.float64)
    a = 0.1
    E_src[:3, :3] = torch.tensor([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    E_src[:3, 3] = torch.tensor([-0.3, 0.05, 0.02])
    return K, E_ref, E_src


def _numpy_round_trip(d_ref, K_ref, E_ref, d_src, K_src, E_src):
    """The public MVSNet fusion's reproject_with_depth, with exact bilinear sampling (0 outside) for cv2.remap."""
    h, w = d_ref.shape
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    x, y = x.reshape(-1), y.reshape(-1)
    xyz_ref = np.linalg.inv(K_ref) @ (np.vstack((x, y, np.ones_like(x))) * d_ref.reshape(-1))
    xyz_src = (E_src @ np.linalg.inv(E_ref) @ np.vstack((xyz_ref, np.ones_like(x))))[:3]
    k = K_src @ xyz_src
    xs, ys = k[0] / k[2], k[1] / k[2]

    def at(img, u, v):
        u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
        out = np.zeros_like(u)
        for du in (0, 1):
            for dv in (0, 1):
                uu, vv = u0 + du, v0 + dv
                wgt = (1 - np.abs(u - uu)) * (1 - np.abs(v - vv))
                ok = (uu >= 0) & (uu < img.shape[1]) & (vv >= 0) & (vv < img.shape[0])
                out[ok] += wgt[ok] * img[vv[ok], uu[ok]]
        return out

    sampled = at(d_src, xs, ys)
    xyz_s = np.linalg.inv(K_src) @ (np.vstack((xs, ys, np.ones_like(xs))) * sampled)
    back = (E_ref @ np.linalg.inv(E_src) @ np.vstack((xyz_s, np.ones_like(xs))))[:3]
    kb = K_ref @ back
    return back[2].reshape(h, w), (kb[0] / kb[2]).reshape(h, w), (kb[1] / kb[2]).reshape(h, w), sampled.reshape(h, w)


def test_the_round_trip_matches_the_public_arithmetic():
    K, E_ref, E_src = _cameras()
    g = torch.Generator().manual_seed(0)
    d_ref = 2.0 + 0.3 * torch.rand(24, 32, generator=g, dtype=torch.float64)
    d_src = 2.0 + 0.3 * torch.rand(24, 32, generator=g, dtype=torch.float64)
    back, u, v = reproject_with_depth(d_ref[None], d_src[None], K[None], K[None], relative_pose(E_ref[None],
                                                                                               E_src[None]))
    nb, nu, nv, sampled = _numpy_round_trip(d_ref.numpy(), K.numpy(), E_ref.numpy(), d_src.numpy(), K.numpy(),
                                            E_src.numpy())
    seen = sampled > 0
    assert seen.mean() > 0.5
    np.testing.assert_allclose(back[0].numpy()[seen], nb[seen], rtol=1e-9)
    np.testing.assert_allclose(u[0].numpy()[seen], nu[seen], rtol=1e-9)
    np.testing.assert_allclose(v[0].numpy()[seen], nv[seen], rtol=1e-9)
    assert (back[0].numpy()[~seen] == 0).all()  # no source depth there: depth 0, never consistent


def test_a_surface_seen_by_both_views_comes_back_to_its_own_pixel():
    """A plane z = 2 in the reference camera: the source's depth of the same plane (computed analytically) takes
    every pixel that lands inside the source image back to itself at depth 2 (a pixel landing within a pixel of
    the border samples the zeros outside, as the public code's cv2.remap does, and comes back wrong)."""
    K, E_ref, E_src = _cameras()
    h, w = 24, 32
    d_ref = torch.full((h, w), 2.0, dtype=torch.float64)
    # the source's depth of the plane z_ref = 2: the ray of each source pixel meets it where z_ref = 2
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    rays = torch.stack((xs, ys, torch.ones_like(xs)), -1) @ torch.linalg.inv(K).T  # source camera, depth 1
    ref_from_src = E_ref @ torch.linalg.inv(E_src)
    R, t = ref_from_src[:3, :3], ref_from_src[:3, 3]
    z_src = (2.0 - t[2]) / (rays @ R[2])
    back, u, v = reproject_with_depth(d_ref[None], z_src[None], K[None], K[None],
                                      relative_pose(E_ref[None], E_src[None]))
    u_s, v_s, _ = pixel_coordinates_in_source(d_ref[None, None], K[None], K[None],
                                              relative_pose(E_ref[None], E_src[None]))
    seen = (u_s[0] >= 0) & (u_s[0] <= w - 1) & (v_s[0] >= 0) & (v_s[0] <= h - 1)
    assert seen.float().mean() > 0.5
    # exact but for the bilinear interpolation of the source's depth (1/z, not z, is linear across a plane)
    assert (back[0][seen] - 2.0).abs().max() < 2e-4
    assert (u[0][seen] - xs[seen]).abs().max() < 1e-2 and (v[0][seen] - ys[seen]).abs().max() < 1e-2
