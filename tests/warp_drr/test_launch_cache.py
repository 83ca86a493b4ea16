"""Recorded launches re-pack only the arguments that changed: every call still renders its own inputs."""

import torch

import warp_drr

from .helpers import diagonal_affine, random_rays, smooth_volume


def _pose(shift):
    T = torch.eye(4, dtype=torch.float64)
    T[1, 1] = T[2, 2] = -1.0
    T[:3, 3] = torch.tensor([shift, -shift, 300.0], dtype=torch.float64)
    return T


def test_alternating_modules_batches_and_detectors_render_their_own_inputs():
    vol_a = smooth_volume((12, 10, 9))
    vol_b = torch.rand(7, 11, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    aff_a = diagonal_affine((3.0, 3.0, 3.0), (-16.5, -13.5, -12.0))
    aff_b = diagonal_affine((2.0, 4.0, 2.5), (-6.0, -20.0, -8.75))
    a = warp_drr.DRR(vol_a, aff_a, warp_drr.Detector(9, 7, sdd=500.0, row_spacing=4.0, col_spacing=4.0))
    b = warp_drr.DRR(vol_b, aff_b, warp_drr.Detector(5, 13, sdd=450.0, row_spacing=3.0, col_spacing=3.0))
    Ta = torch.stack([_pose(0.0), _pose(5.0), _pose(-3.0)])
    Tb = torch.stack([_pose(2.0)])

    def reference(drr, T):
        s, t = drr.rays(T)
        return warp_drr.project(drr.volume, drr.affine, s, t)[:, None]

    expected_a, expected_b = reference(a, Ta), reference(b, Tb)
    for _ in range(3):
        torch.testing.assert_close(a(Ta), expected_a, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(b(Tb), expected_b, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(a(Ta[1:2]), expected_a[1:2], rtol=1e-12, atol=1e-12)


def test_project_with_new_ray_counts_and_volumes():
    gen = torch.Generator().manual_seed(7)
    affine = diagonal_affine((1.0, 1.2, 0.8), (0.0, 0.0, 0.0))
    vols = [smooth_volume((8, 9, 10)), torch.rand(8, 9, 10, dtype=torch.float64, generator=gen)]
    rays = [random_rays(affine, (8, 9, 10), n, gen) for n in (5, 17)]
    results = {}
    for _ in range(2):
        for i, v in enumerate(vols):
            for j, (s, t) in enumerate(rays):
                out = warp_drr.project(v, affine, s, t)
                if (i, j) in results:
                    torch.testing.assert_close(out, results[i, j], rtol=0, atol=0)
                results[i, j] = out
    assert not torch.allclose(results[0, 0], results[1, 0])


def test_the_renderer_keeps_no_volume_alive():
    """Caches of kernel arguments hold pointers, not tensors: a loop that makes a new volume per call (a contrast
    per training step) frees each one (a descriptor holding its tensor kept hundreds of CT-sized volumes)."""
    import gc
    import weakref

    affine = diagonal_affine((2.0, 2.0, 2.0), (-19.0, -19.0, -19.0))
    det = warp_drr.Detector(4, 4, sdd=500.0, row_spacing=2.0, col_spacing=2.0)
    T = _pose(0.0)[None].float()
    T.requires_grad_()
    storages = []
    for _ in range(6):
        v = torch.rand(20, 20, 20)
        drr = warp_drr.DRR(v, affine, det, check=False)
        drr(T).sum().backward()
        s, t = drr.rays(T.detach())
        warp_drr.project(v, affine, s, t)
        storages.append(weakref.ref(v.untyped_storage()))
        del v, drr, s, t
    gc.collect()
    assert sum(r() is not None for r in storages) == 0


def test_argument_structs_are_cached_by_layout_and_describe_it():
    """The kernels' argument structs are cached by the layouts they describe: the same tensors give the same
    instance (a recorded launch then re-packs nothing), another layout another instance, and the fields are the
    tensors' pointers, shapes and element strides."""
    from warp_drr import _autograd, _runtime

    vol = torch.rand(5, 6, 7, dtype=torch.float64)
    inv = torch.eye(4, dtype=torch.float64)
    a = _runtime.volume_struct(vol, inv)
    assert _runtime.volume_struct(vol, inv) is a
    view = vol.permute(2, 0, 1)
    b = _runtime.volume_struct(view, inv)
    assert b is not a
    assert tuple(b.shape) == (7, 5, 6) and tuple(b.strides) == view.stride()
    data, index_from_world = b.__ctype__().data, b.__ctype__().index_from_world
    assert data.data == vol.data_ptr() and data.ndim == 1 and data.shape[0] == vol.numel()
    assert index_from_world.data == inv.data_ptr() and tuple(index_from_world.shape[:2]) == (4, 4)

    poses, intrinsics = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1), torch.ones(1, 4, dtype=torch.float64)
    plan = _autograd.ImagePlan(height=9, width=7, sdd=500.0, method="siddon", samples_per_voxel=2.0)
    cam = _runtime.camera_struct(poses, intrinsics, plan)
    assert _runtime.camera_struct(poses, intrinsics, plan) is cam
    assert (cam.height, cam.width, float(cam.sdd)) == (9, 7, 500.0)
    assert cam.__ctype__().poses.data == poses.data_ptr() and cam.__ctype__().poses.shape[0] == 3
    other = _autograd.ImagePlan(height=9, width=8, sdd=500.0, method="siddon", samples_per_voxel=2.0)
    assert _runtime.camera_struct(poses, intrinsics, other) is not cam
