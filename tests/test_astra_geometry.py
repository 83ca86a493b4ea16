"""The ASTRA row's geometry (benchmarks/_astra_geometry.py), proved on the CPU without ASTRA.

The ``cone_vec`` rows made from ``DRR.rays(T)`` are read back the way ASTRA reads them — its volume window
(``create_vol_geom`` arguments: voxel (s, r, c) centred at ``min + (index + 1/2) * length`` per axis) and its
detector (pixel (r, c) at ``d + (c - (cols-1)/2) u + (r - (rows-1)/2) v``) — written out here independently of the
module, mapped back to the world through the affine, and compared with warp_drr's own rays and projections. A numpy
transcription of ASTRA's cone forward kernel (``cuda/3d/cone_fp.cu``: per view the dominant axis, one bilinear
sample per slice, the ray-length factor) renders the same volume as warp_drr. Only the test marked
``cuda`` imports astra (it is skipped without a GPU, and without astra)."""

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import warp_drr

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("_bench_astra_geometry", ROOT / "benchmarks" / "_astra_geometry.py")
geom = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = geom
_spec.loader.exec_module(geom)

SHAPE = (24, 20, 16)  # distinct sizes: an axis swap cannot pass
SDR, SDD = 510.0, 1020.0


def _rot(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    th = np.linalg.norm(v)
    if th < 1e-15:
        return np.eye(3)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def _affine(linear, offset) -> np.ndarray:
    a = np.eye(4)
    a[:3, :3] = linear
    a[:3, 3] = offset
    return a


AFFINES = {
    # DiffDRR's chest CT: x mirrored, 0.703 x 0.703 x 2.5 mm, not centred on the world origin
    "chest": _affine(np.diag([-0.703125, 0.703125, 2.5]), [166.0, -187.59687805, -340.0]),
    # oblique, anisotropic, axes permuted by the rotation, off-centre
    "oblique": _affine(_rot([0.4, -1.1, 0.7]) @ np.diag([0.8, 1.3, 2.1]), [12.0, -30.0, 7.5]),
    # a reflection (det < 0) with a permutation of the axes
    "permuted": _affine(np.array([[0, 0, 1.7], [0, -0.9, 0], [1.2, 0, 0]]), [-5.0, 40.0, 3.0]),
}
SHEARED = _affine(np.array([[0.9, 0.25, 0.0], [0.0, 1.1, 0.3], [0.1, 0.0, 2.0]]), [4.0, -2.0, 9.0])


def _centre(affine) -> np.ndarray:
    return affine[:3, :3] @ ((np.array(SHAPE) - 1) / 2) + affine[:3, 3]


def _look(direction, centre, shift=(0.0, 0.0, 0.0), roll=0.0) -> np.ndarray:
    """T_world_from_cam: the source SDR mm from ``centre`` against ``direction`` (the camera z), rolled about z."""
    z = np.asarray(direction, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1) @ _rot([0.0, 0.0, roll])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - SDR * z + np.asarray(shift)
    return T


def _poses(affine) -> np.ndarray:
    """Views along each of the three volume axes (ASTRA picks its slice axis per view) and two oblique ones."""
    c = _centre(affine)
    A = affine[:3, :3]
    dirs = [A[:, 0], -A[:, 1], A[:, 2], A @ np.array([1.0, 0.8, -0.3]), A @ np.array([-0.2, 1.0, 0.9])]
    shifts = [(0, 0, 0), (3.0, -2.0, 1.0), (-4.0, 1.5, 2.5), (1.0, 1.0, -3.0), (0.5, -2.5, 0.0)]
    return np.stack([_look(d, c, s, roll=0.3 * k) for k, (d, s) in enumerate(zip(dirs, shifts))])


DETECTOR = warp_drr.Detector(7, 9, SDD, 3.0, 2.5, cx=3.2, cy=4.1)  # H != W, an off-centre principal point


def _rays(affine, T, detector=DETECTOR):
    drr = warp_drr.DRR(torch.zeros(SHAPE), torch.as_tensor(affine), detector, check=False)
    s, t = drr.rays(torch.as_tensor(T, dtype=torch.float64))
    return s.reshape(-1, 3).numpy(), t.numpy()


# -- ASTRA's reading of the geometry, written out independently of the module ----------------------------------


def _astra_pixels(vec, rows, cols) -> np.ndarray:
    """World-independent: ASTRA's pixel centres ``(B, rows, cols, 3)`` in its frame from the cone_vec rows."""
    d, u, v = vec[:, 3:6], vec[:, 6:9], vec[:, 9:12]
    c = np.arange(cols, dtype=np.float64)[None, None, :, None] - (cols - 1) / 2
    r = np.arange(rows, dtype=np.float64)[None, :, None, None] - (rows - 1) / 2
    return d[:, None, None] + c * u[:, None, None] + r * v[:, None, None]


def _world_from_astra(p, vol_geom_args, affine) -> np.ndarray:
    """An ASTRA-frame point -> (slice, row, col) index as ASTRA's window defines it -> our voxel (i, j, k) =
    (slice, row, col) (our (X, Y, Z) tensor is ASTRA's (slices, rows, cols) array) -> world through the affine."""
    n_rows, n_cols, n_slices, minx, maxx, miny, maxy, minz, maxz = vol_geom_args
    col = (p[..., 0] - minx) / ((maxx - minx) / n_cols) - 0.5
    row = (p[..., 1] - miny) / ((maxy - miny) / n_rows) - 0.5
    sl = (p[..., 2] - minz) / ((maxz - minz) / n_slices) - 0.5
    ijk = np.stack([sl, row, col], axis=-1)
    return ijk @ affine[:3, :3].T + affine[:3, 3]


@pytest.mark.parametrize("name", sorted(AFFINES))
@pytest.mark.parametrize("units", ["mm", "voxel"])
def test_cone_vec_rows_trace_warp_drr_rays(name, units):
    affine = AFFINES[name]
    T = _poses(affine)
    sources, targets = _rays(affine, T)
    frame = geom.astra_frame(affine, SHAPE, units)
    vec = geom.cone_vec_rows(sources, targets, frame)
    assert vec.shape == (len(T), 12)
    got_src = _world_from_astra(vec[:, 0:3], frame.vol_geom_args, affine)
    got_pix = _world_from_astra(_astra_pixels(vec, DETECTOR.height, DETECTOR.width), frame.vol_geom_args, affine)
    np.testing.assert_allclose(got_src, sources, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got_pix, targets, rtol=0, atol=1e-9)


def test_the_benchmark_poses_and_a_square_detector():
    """The drr_speed poses (AP with jitter) on the centred chest affine, the detector the benchmark builds."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import _renderers
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    affine = _renderers._centre(AFFINES["chest"], SHAPE)
    T = _renderers.warp_poses(_renderers.diffdrr_poses(4, SDR, 0, 20.0, 10.0))
    det = warp_drr.Detector(32, 32, SDD, 16.0, 16.0)
    sources, targets = _rays(affine, T, det)
    frame = geom.astra_frame(affine, SHAPE)
    vec = geom.cone_vec_rows(sources, targets, frame)
    pix = _world_from_astra(_astra_pixels(vec, 32, 32), frame.vol_geom_args, affine)
    np.testing.assert_allclose(pix, targets, rtol=0, atol=1e-9)
    # centred affine: the astra frame is the world frame up to the axis order and the x mirror
    np.testing.assert_allclose(vec[:, 0:3], sources[:, [2, 1, 0]] * [1, 1, -1], atol=1e-9)


def test_volume_layout_needs_no_transpose():
    frame = geom.astra_frame(AFFINES["oblique"], SHAPE)
    X, Y, Z = SHAPE
    rows, cols, slices = frame.vol_geom_args[:3]
    assert (slices, rows, cols) == (X, Y, Z)  # ASTRA's (slices, rows, cols) array is our (X, Y, Z) tensor
    assert frame.link_dims == (Z, Y, X)  # GPULink(ptr, x, y, z, pitch): x the fastest axis
    # the window is the volume's extent in mm, centred
    sp = np.linalg.norm(AFFINES["oblique"][:3, :3], axis=0)
    np.testing.assert_allclose(frame.vol_geom_args[3:], [-Z * sp[2] / 2, Z * sp[2] / 2, -Y * sp[1] / 2,
                                                         Y * sp[1] / 2, -X * sp[0] / 2, X * sp[0] / 2])
    vox = geom.astra_frame(AFFINES["oblique"], SHAPE, "voxel")
    assert vox.vol_geom_args == (Y, Z, X, -Z / 2, Z / 2, -Y / 2, Y / 2, -X / 2, X / 2)  # ASTRA's own default


def test_sheared_affine_needs_voxel_units():
    with pytest.raises(ValueError, match="orthogonal columns"):
        geom.astra_frame(SHEARED, SHAPE, "mm")
    T = _poses(SHEARED)
    sources, targets = _rays(SHEARED, T)
    frame = geom.astra_frame(SHEARED, SHAPE, "voxel")
    vec = geom.cone_vec_rows(sources, targets, frame)
    pix = _world_from_astra(_astra_pixels(vec, DETECTOR.height, DETECTOR.width), frame.vol_geom_args, SHEARED)
    np.testing.assert_allclose(pix, targets, rtol=0, atol=1e-9)


def test_irregular_targets_and_tiny_detectors_are_refused():
    affine = AFFINES["chest"]
    sources, targets = _rays(affine, _poses(affine))
    frame = geom.astra_frame(affine, SHAPE)
    bent = targets.copy()
    bent[:, 3, 4] += 0.5
    with pytest.raises(ValueError, match="regular planar pixel grid"):
        geom.cone_vec_rows(sources, bent, frame)
    with pytest.raises(ValueError, match="2 x 2"):
        geom.cone_vec_rows(sources, targets[:, :1], frame)


def test_projection_layout_is_rows_views_cols():
    proj = np.arange(3 * 2 * 4).reshape(3, 2, 4)  # (rows, views, cols)
    img = geom.image_from_projection(proj)
    assert img.shape == (2, 1, 3, 4) and img[1, 0, 2, 3] == proj[2, 1, 3]
    timg = geom.image_from_projection(torch.as_tensor(proj))
    assert timg.shape == (2, 1, 3, 4) and int(timg[1, 0, 2, 3]) == proj[2, 1, 3]


# -- line integrals: a constant volume, and ASTRA's kernel transcribed -------------------------------------------


def _chord_astra(vec, vol_geom_args, rows, cols) -> np.ndarray:
    """Length of the whole line source -> pixel inside ASTRA's box (its kernel integrates across the volume)."""
    lo = np.array(vol_geom_args[3::2])
    hi = np.array(vol_geom_args[4::2])
    src = vec[:, None, None, 0:3]
    d = _astra_pixels(vec, rows, cols) - src
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (lo - src) / d, (hi - src) / d
    t0 = np.nanmax(np.minimum(a, b), axis=-1)
    t1 = np.nanmin(np.maximum(a, b), axis=-1)
    return np.clip(t1 - t0, 0, None) * np.linalg.norm(d, axis=-1)


def _chord_world(sources, targets, affine) -> np.ndarray:
    """Length of the segment source -> pixel inside our volume (index box [-1/2, n - 1/2] per axis), in mm."""
    inv = np.linalg.inv(affine)
    s = sources[:, None, None] @ inv[:3, :3].T + inv[:3, 3]
    d = targets @ inv[:3, :3].T + inv[:3, 3] - s
    lo, hi = -0.5 * np.ones(3), np.array(SHAPE) - 0.5
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (lo - s) / d, (hi - s) / d
    t0 = np.clip(np.nanmax(np.minimum(a, b), axis=-1), 0, 1)
    t1 = np.clip(np.nanmin(np.maximum(a, b), axis=-1), 0, 1)
    return np.clip(t1 - t0, 0, None) * np.linalg.norm(targets - sources[:, None, None], axis=-1)


@pytest.mark.parametrize("name", sorted(AFFINES))
def test_constant_volume_chords_agree_in_mm(name):
    affine = AFFINES[name]
    det = warp_drr.Detector(15, 13, SDD, 5.0, 4.0)  # wide enough that some rays miss the volume
    sources, targets = _rays(affine, _poses(affine), det)
    frame = geom.astra_frame(affine, SHAPE)
    vec = geom.cone_vec_rows(sources, targets, frame)
    ours = _chord_world(sources, targets, affine)
    theirs = _chord_astra(vec, frame.vol_geom_args, det.height, det.width)
    assert (ours > 0).mean() > 0.2 and (ours == 0).any()
    np.testing.assert_allclose(theirs, ours, rtol=1e-9, atol=1e-9)


def astra_cone_fp(volume: np.ndarray, vec: np.ndarray, vol_geom_args, rows: int, cols: int) -> np.ndarray:
    """ASTRA's cone forward projection (``cone_FP_t`` of cuda/3d/cone_fp.cu, one ray per pixel) in numpy:
    ``volume`` ``(slices, rows, cols)``, returns ``(rows, views, cols)``.

    As ASTRA does: the geometry is moved to the window's centre and scaled to voxels of side 1
    (``convertAstraGeometry``); per view the slice axis is the largest component of source - detector centre;
    along it every slice is sampled once, bilinearly with zero outside (texture border mode), at the slice
    centre; the sum is multiplied by the ray's length per slice step in window units."""
    n_rows, n_cols, n_slices, minx, maxx, miny, maxy, minz, maxz = vol_geom_args
    n = np.array([n_cols, n_rows, n_slices])  # ASTRA x, y, z voxel counts
    lo, hi = np.array([minx, miny, minz]), np.array([maxx, maxy, maxz])
    scale = (hi - lo) / n  # voxel lengths along x, y, z
    centre = (lo + hi) / 2
    src = (vec[:, 0:3] - centre) / scale
    det = (vec[:, 3:6] - centre) / scale
    u, v = vec[:, 6:9] / scale, vec[:, 9:12] / scale
    vol_xyz = np.transpose(volume, (2, 1, 0))  # index [x, y, z]
    out = np.zeros((rows, len(vec), cols))
    c = np.arange(cols)[None, :, None] - (cols - 1) / 2
    r = np.arange(rows)[:, None, None] - (rows - 1) / 2
    for a in range(len(vec)):
        pix = det[a] + c * u[a] + r * v[a]  # (rows, cols, 3)
        m = int(np.argmax(np.abs(src[a] - det[a])))  # ties: x before y before z, as the kernel's >= tests
        o1, o2 = [(1, 2), (0, 2), (0, 1)][m]
        a1 = (src[a, o1] - pix[..., o1]) / (src[a, m] - pix[..., m])
        a2 = (src[a, o2] - pix[..., o2]) / (src[a, m] - pix[..., m])
        b1, b2 = src[a, o1] - a1 * src[a, m], src[a, o2] - a2 * src[a, m]
        total = np.zeros((rows, cols))
        for s in range(n[m]):
            c0 = s - n[m] / 2 + 0.5
            f1 = a1 * c0 + b1 + n[o1] / 2 - 0.5  # continuous voxel index along o1
            f2 = a2 * c0 + b2 + n[o2] / 2 - 0.5
            plane = np.take(vol_xyz, s, axis=m)  # axes (o1, o2)
            total += _bilinear_zero(plane, f1, f2)
        fs1, fs2 = (scale[o1] / scale[m]) ** 2, (scale[o2] / scale[m]) ** 2
        out[:, a, :] = total * np.sqrt(a1 * a1 * fs1 + a2 * a2 * fs2 + 1.0) * scale[m]
    return out


def _bilinear_zero(plane, f1, f2):
    i0, j0 = np.floor(f1).astype(int), np.floor(f2).astype(int)
    w1, w2 = f1 - i0, f2 - j0
    val = np.zeros(f1.shape)
    for di, wi in ((0, 1 - w1), (1, w1)):
        for dj, wj in ((0, 1 - w2), (1, w2)):
            i, j = i0 + di, j0 + dj
            ok = (i >= 0) & (i < plane.shape[0]) & (j >= 0) & (j < plane.shape[1])
            val += np.where(ok, plane[np.clip(i, 0, plane.shape[0] - 1), np.clip(j, 0, plane.shape[1] - 1)], 0) * wi * wj
    return val


def _smooth_phantom() -> np.ndarray:
    """Smooth (interpolation errors stay small), zero at the border, asymmetric on every axis."""
    i, j, k = np.meshgrid(*(np.arange(n, dtype=np.float64) for n in SHAPE), indexing="ij")
    blob = lambda c, w: np.exp(-(((i - c[0]) / w[0]) ** 2 + ((j - c[1]) / w[1]) ** 2 + ((k - c[2]) / w[2]) ** 2))
    return (blob((10.0, 9.0, 7.0), (4.5, 4.0, 3.5)) + 0.6 * blob((16.0, 6.0, 10.0), (2.5, 2.5, 2.0))).astype(np.float32)


def _agreement(ours, theirs):
    corr = float(np.corrcoef(ours.ravel(), theirs.ravel())[0, 1])
    scale = float((ours * theirs).sum() / (theirs * theirs).sum())
    return corr, scale, float(np.linalg.norm(ours - theirs) / np.linalg.norm(ours))


@pytest.mark.warp_cpu
@pytest.mark.parametrize("name", sorted(AFFINES))
def test_transcribed_astra_kernel_renders_warp_drr_images(name):
    """Same rays, same values, same units (mm: fitted scale 1), pixel for pixel (no flip, no transpose).

    ASTRA's projector integrates an interpolant of the volume: it agrees with warp_drr's trilinear (the line
    integral of the trilinear interpolant, sampled finely here) to a fraction of a percent, and with the exact
    Siddon (the piecewise-constant volume) to the difference of the two models: up to ~10 % per view on this
    coarse 24 x 20 x 16 grid for rays along a volume axis, ~1 % oblique."""
    affine = AFFINES[name]
    det = warp_drr.Detector(24, 20, SDD, 4.0, 4.5)
    T = torch.as_tensor(_poses(affine), dtype=torch.float64)
    vol = _smooth_phantom()
    images = {}
    for method in ("trilinear", "siddon"):
        drr = warp_drr.DRR(torch.from_numpy(vol).double(), torch.as_tensor(affine), det, method=method,
                           samples_per_voxel=16)
        with torch.no_grad():
            images[method] = drr(T)[:, 0].numpy()
    sources, targets = drr.rays(T)
    frame = geom.astra_frame(affine, SHAPE)
    vec = geom.cone_vec_rows(sources.reshape(-1, 3).numpy(), targets.numpy(), frame)
    theirs = geom.image_from_projection(astra_cone_fp(vol, vec, frame.vol_geom_args, det.height, det.width))[:, 0]
    assert theirs.shape == (len(T), 24, 20) and images["siddon"].max() > 1.0

    corr, scale, rel = _agreement(images["trilinear"], theirs)
    assert corr > 0.9999 and abs(scale - 1) < 0.003 and rel < 0.01, (corr, scale, rel)
    for flipped in (theirs[:, ::-1], theirs[:, :, ::-1]):  # the layout is not merely close: a flip is far off
        assert _agreement(images["trilinear"], flipped)[2] > 20 * rel
    corr, scale, rel = _agreement(images["siddon"], theirs)
    assert corr > 0.99 and abs(scale - 1) < 0.03 and rel < 0.1, (corr, scale, rel)


@pytest.mark.cuda
def test_astra_on_the_gpu_matches_warp_drr_and_the_transcription():
    """On a GPU with astra-toolbox: the real FP3D_CUDA (GPULink, cone_vec, as the benchmark's adapter calls it)
    against the numpy transcription above and warp_drr's trilinear, in mm."""
    astra = pytest.importorskip("astra")
    import astra.experimental  # noqa: F401 - a submodule `import astra` leaves out

    if not astra.use_cuda():
        pytest.skip("astra is installed without CUDA")
    affine = AFFINES["oblique"]
    det = warp_drr.Detector(24, 20, SDD, 4.0, 4.5)
    T = torch.as_tensor(_poses(affine), dtype=torch.float64)
    vol = _smooth_phantom()
    volume = torch.from_numpy(vol).cuda()
    frame = geom.astra_frame(affine, SHAPE)
    drr = warp_drr.DRR(volume, torch.as_tensor(affine), det, method="trilinear", samples_per_voxel=16)
    with torch.no_grad():
        ours = drr(T.cuda().float())[:, 0].double().cpu().numpy()
    sources, targets = drr.rays(T.cuda())
    vec = geom.cone_vec_rows(sources.reshape(-1, 3).cpu().numpy(), targets.cpu().numpy(), frame)
    vol_geom = astra.create_vol_geom(*frame.vol_geom_args)
    proj_geom = astra.create_proj_geom("cone_vec", det.height, det.width, vec)
    pid = astra.create_projector("cuda3d", proj_geom, vol_geom)
    proj = torch.zeros((det.height, len(vec), det.width), dtype=torch.float32, device="cuda")
    try:
        x, y, z = frame.link_dims
        astra.experimental.direct_FP3D(
            pid,
            astra.data3d.GPULink(volume.data_ptr(), x, y, z, x * 4),
            astra.data3d.GPULink(proj.data_ptr(), det.width, len(vec), det.height, det.width * 4),
        )
        torch.cuda.synchronize()
    finally:
        astra.projector3d.delete(pid)
    theirs = geom.image_from_projection(proj)[:, 0].double().cpu().numpy()
    emulated = geom.image_from_projection(astra_cone_fp(vol, vec, frame.vol_geom_args, det.height, det.width))[:, 0]
    assert np.linalg.norm(theirs - emulated) / np.linalg.norm(emulated) < 5e-3  # texture weights are 9-bit
    corr, scale, rel = _agreement(ours, theirs)
    assert corr > 0.9999 and abs(scale - 1) < 0.003 and rel < 0.01, (corr, scale, rel)


# -- the benchmark's adapter and rows, driven on the CPU through a stand-in astra module ------------------------


class _FakeAstra:
    """The few astra names the adapter calls, on CPU memory: ``direct_FP3D`` reads the linked buffers by address
    (as ASTRA reads a GPULink: x the fastest axis, ``pitch`` bytes per row) and runs the transcription above."""

    def __init__(self):
        import types

        self.projectors, self.deleted = {}, []
        self.data3d = types.SimpleNamespace(GPULink=lambda ptr, x, y, z, pitch: types.SimpleNamespace(
            ptr=ptr, x=x, y=y, z=z, pitch=pitch))
        self.experimental = types.SimpleNamespace(direct_FP3D=self._fp)
        self.projector3d = types.SimpleNamespace(delete=self.deleted.append)
        self.__version__ = "stand-in"

    def use_cuda(self):
        return True

    def set_gpu_index(self, index):
        pass

    def create_vol_geom(self, *args):
        assert len(args) == 9
        return {"args": args}

    def create_proj_geom(self, kind, rows, cols, vectors):
        assert kind == "cone_vec" and vectors.shape[1] == 12
        return {"rows": rows, "cols": cols, "vectors": np.array(vectors)}

    def create_projector(self, kind, proj_geom, vol_geom):
        assert kind == "cuda3d"
        pid = len(self.projectors) + 1
        self.projectors[pid] = (proj_geom, vol_geom)
        return pid

    @staticmethod
    def _array(link):
        import ctypes

        assert link.pitch == link.x * 4
        buf = (ctypes.c_float * (link.x * link.y * link.z)).from_address(link.ptr)
        return np.ctypeslib.as_array(buf).reshape(link.z, link.y, link.x)

    def _fp(self, pid, vol_link, proj_link):
        proj_geom, vol_geom = self.projectors[pid]
        vol, proj = self._array(vol_link), self._array(proj_link)
        rows, cols = proj_geom["rows"], proj_geom["cols"]
        n_rows, n_cols, n_slices = vol_geom["args"][:3]
        assert vol.shape == (n_slices, n_rows, n_cols) and proj.shape == (rows, len(proj_geom["vectors"]), cols)
        proj[...] = astra_cone_fp(vol, proj_geom["vectors"], vol_geom["args"], rows, cols)


@pytest.fixture
def bench(monkeypatch):
    """benchmarks/drr_speed.py with a stand-in astra on the CPU."""
    fake = _FakeAstra()
    monkeypatch.setitem(sys.modules, "astra", fake)
    monkeypatch.setitem(sys.modules, "astra.experimental", fake.experimental)
    spec = importlib.util.spec_from_file_location("_bench_drr_speed_astra", ROOT / "benchmarks" / "drr_speed.py")
    drr_speed = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = drr_speed
    spec.loader.exec_module(drr_speed)
    renderers = sys.modules["_renderers"]
    monkeypatch.setattr(renderers.AstraRenderer, "require_cuda", False)
    monkeypatch.setattr(drr_speed, "astra_status", lambda device=None: (True, "stand-in"))
    return drr_speed, renderers, fake


@pytest.mark.warp_cpu
def test_adapter_renders_through_links_like_warp_drr(bench):
    drr_speed, renderers, fake = bench
    args = drr_speed.build_parser().parse_args(
        ["--device", "cpu", "--synthetic", "--volume-shape", "40,36,24", "--volume-spacing", "6,6,9"]
    )
    drr_speed._finish_args(args)
    wl = renderers.load_workload(args)
    E = renderers.diffdrr_poses(3, args.sdr, 0, 20.0, 10.0)
    cpu = torch.device("cpu")
    ast = renderers.AstraRenderer(wl, cpu, 24, 16.0, args.sdd)
    views = ast.pose(E)
    assert views.shape[0] == 3 and views.proj.shape == (24, 3, 24)
    img = ast.render(views)
    warp = renderers.WarpRenderer(wl, cpu, 24, 16.0, args.sdd, "siddon", torch.float32, 2.0)
    with torch.no_grad():
        ref = warp.render(warp.pose(E))
    assert img.shape == ref.shape == (3, 1, 24, 24)
    agree = renderers.image_agreement(ref, img)
    assert agree["correlation"] > 0.99 and abs(agree["scale"] - 1) < 0.05, agree
    pid = views.projector_id
    del views
    assert fake.deleted == [pid]  # the projector goes with its batch


@pytest.mark.warp_cpu
def test_drr_speed_records_astra_rows_beside_warp_drr(bench, tmp_path):
    drr_speed = bench[0]
    out = tmp_path / "astra.json"
    got = drr_speed.main(
        ["--device", "cpu", "--synthetic", "--volume-shape", "24,24,16", "--volume-spacing", "8,8,10", "--sizes",
         "24", "--batches", "1,2", "--repeats", "1", "--warmup", "1", "--methods", "siddon,trilinear",
         "--renderers", "warp_drr,astra", "--json", str(out), "--fail-on-error"]
    )  # fmt: skip
    rows = {(r["method"], r["batch"], r["mode"]): r for r in got["rows"] if r["renderer"] == "astra"}
    assert len(rows) == 8
    for b in (1, 2):
        assert rows["siddon", b, "forward"]["status"] == "ok" and rows["siddon", b, "forward"]["median_ms"] > 0
        assert rows["siddon", b, "forward+backward"]["status"] == "not supported"
        assert all(rows["trilinear", b, m]["status"] == "skipped" for m in ("forward", "forward+backward"))
    sanity = got["astra_sanity"]  # a coarse 8 mm phantom: interpolation and Siddon differ by a few percent
    assert sanity["status"] == "ok" and sanity["best_alignment"] == "none" and sanity["correlation"] > 0.99, sanity
    assert sanity["min_correlation"] == 0.999 and "sanity astra" in got["table"]
    comps = [c for c in got["comparisons"] if c["method"] == "siddon" and c["mode"] == "forward"]
    assert len(comps) == 2 and all(c["astra_ratio"] > 0 for c in comps)
    assert "ASTRA FP3D median" in got["table"] and "not supported" in got["table"]
    assert got["astra"] == {"available": True, "detail": "stand-in", "requested": True}


def test_drr_speed_skips_astra_rows_where_it_cannot_run(tmp_path):
    """No astra (CI) or no CUDA: rows recorded as skipped with the reason; astra is then not a default."""
    spec = importlib.util.spec_from_file_location("_bench_drr_speed_noastra", ROOT / "benchmarks" / "drr_speed.py")
    drr_speed = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = drr_speed
    spec.loader.exec_module(drr_speed)
    args = drr_speed.build_parser().parse_args(["--device", "cpu"])
    drr_speed._finish_args(args)
    assert "astra" not in args.renderers
    got = drr_speed.main(
        ["--device", "cpu", "--synthetic", "--volume-shape", "16,16,12", "--volume-spacing", "8,8,10", "--sizes",
         "16", "--repeats", "1", "--warmup", "1", "--methods", "siddon", "--renderers", "warp_drr,astra", "--json",
         str(tmp_path / "a.json")]
    )  # fmt: skip
    astra_rows = [r for r in got["rows"] if r["renderer"] == "astra"]
    assert len(astra_rows) == 2 and all(r["status"] == "skipped" for r in astra_rows)
    assert all("CUDA device" in r["message"] for r in astra_rows)
    assert got["astra"]["available"] is False and got["astra_sanity"] is None
    assert "ASTRA skipped: ASTRA's FP3D_CUDA needs a CUDA device" in got["table"]
