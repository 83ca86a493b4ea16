"""Write small HDF5 files with exactly DeepFluoro's layout and a self-consistent geometry, for tests.

Everything is generated in DeepFluoro's own conventions, independently of the loader: the real intrinsics
(fx = fy = −5257.732 px, cx = cy = 767.5, 1536² pixels of 0.194 mm), an extrinsic close to a permutation, a camera
frame with ``+z`` toward the source, ``gt-landmarks = K · E · G⁻¹ · L`` (then ÷ z), and images whose dark spots
(high attenuation) sit where that projection puts a bright voxel blob and the landmarks.
"""

from __future__ import annotations

import math

import h5py
import numpy as np

from mvreg.data.landmarks import DEEPFLUORO_LANDMARKS

FX = -5257.732
C0 = 767.5
SIZE = 1536
PIXEL = 0.194
I0 = 65487.0

#: Voxel index (i, j, k) = (x, y, z) of the bright blob, and the volume's (x, y, z) shape and spacing (mm).
BLOB = (9, 4, 6)
SHAPE_XYZ = (14, 12, 10)
SPACING = (8.0, 10.0, 12.0)
ORIGIN = (-50.0, 30.0, -40.0)

K = np.array([[FX, 0.0, C0], [0.0, FX, C0], [0.0, 0.0, 1.0]])


def _rot(axis, angle):
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    W = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * W + (1 - math.cos(angle)) * W @ W


def extrinsic(proper: bool = True) -> np.ndarray:
    """World ("cam" of cam-to-pelvis-vol) → DeepFluoro camera: a cyclic permutation (det +1) turned by 0.6°,
    with a translation; ``proper=False`` gives a reflection (det −1) for the error test."""
    P = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    if not proper:
        P = P @ np.diag([1.0, 1.0, -1.0])
    E = np.eye(4)
    E[:3, :3] = _rot((1.0, 2.0, 0.5), math.radians(0.6)) @ P
    E[:3, 3] = (3.0, -2.0, -15.0)
    return E


def affine_itk(origin=ORIGIN, spacing=SPACING, D=None) -> np.ndarray:
    """ITK's voxel → physical map ``origin + D · (spacing ⊙ index)`` as a 4 × 4 matrix (``D`` default identity)."""
    D = np.eye(3) if D is None else D
    A = np.eye(4)
    A[:3, :3] = D @ np.diag(spacing)
    A[:3, 3] = origin
    return A


def volume_center(A=None) -> np.ndarray:
    A = affine_itk() if A is None else A
    idx = np.array([(n - 1) / 2 for n in SHAPE_XYZ] + [1.0])
    return (A @ idx)[:3]


def camera_pose_D(center, azimuth: float, tilt: float, sod: float = 700.0, roll: float = 0.0) -> np.ndarray:
    """``T_world_from_D`` of a DeepFluoro camera looking at ``center`` from ``sod`` mm: ``+z_D`` points from the
    scene toward the source (the detector at ``z_D = −f``), ``x_D`` along columns, ``y_D`` along rows, right-handed."""
    toward_source = np.array(
        [math.cos(tilt) * math.sin(azimuth), -math.cos(tilt) * math.cos(azimuth), math.sin(tilt)]
    )
    z = toward_source
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1) @ _rot((0, 0, 1), roll)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = center + sod * toward_source
    return T


def project_deepfluoro(K_, E, G, L) -> np.ndarray:
    """DeepFluoro's projection ``K · E · G⁻¹ · L`` (then ÷ z) of ``(N, 3)`` world points → ``(N, 2)`` (col, row)."""
    Lh = np.concatenate([L, np.ones((L.shape[0], 1))], axis=1)
    cam = (E @ np.linalg.inv(G) @ Lh.T)[:3]
    uvw = K_ @ cam
    return (uvw[:2] / uvw[2:]).T


def landmarks_world(A=None) -> dict[str, np.ndarray]:
    """14 named landmarks inside the volume (deterministic)."""
    A = affine_itk() if A is None else A
    rng = np.random.default_rng(3)
    out = {}
    for name in DEEPFLUORO_LANDMARKS:
        idx = rng.uniform([2, 2, 2], [n - 3 for n in SHAPE_XYZ])
        out[name] = (A @ np.append(idx, 1.0))[:3]
    return out


def hu_zyx() -> np.ndarray:
    """The CT as stored: ``(z, y, x)`` float32 HU; soft tissue with one bright 1-voxel blob at :data:`BLOB`."""
    X, Y, Z = SHAPE_XYZ
    hu = np.full((Z, Y, X), -1000.0, dtype=np.float32)
    hu[1:-1, 1:-1, 1:-1] = 0.0
    i, j, k = BLOB
    hu[k, j, i] = 3000.0
    return hu


def image_with_spots(uv_list, sigma: float = 6.0, depth: float = 1.0) -> np.ndarray:
    """A 1536² raw-intensity image: ``I0 · exp(−a)`` with Gaussian attenuation spots at the given (col, row)."""
    r = np.arange(SIZE, dtype=np.float64)
    att = np.zeros((SIZE, SIZE))
    for u, v in uv_list:
        gx = np.exp(-0.5 * ((r - u) / sigma) ** 2)
        gy = np.exp(-0.5 * ((r - v) / sigma) ** 2)
        att += depth * gy[:, None] * gx[None, :]
    return (I0 * np.exp(-att) * 0.9).astype(np.float32)  # 0.9: below the data set's maximum


#: Per projection: (azimuth deg, tilt deg, roll deg, rot-180-for-up).
VIEWS = ((0.0, 0.0, 0.0, 0), (8.0, -5.0, 3.0, 1), (-12.0, 6.0, -4.0, 0))


def write_deepfluoro(path, *, specimens=("17-1882", "18-1109"), proper=True, omit=None, scalar_shape=(1,)):
    """Write the file; returns ``{specimen: {"G": [...], "E": E, "landmarks": {...}, "blob_world": (3,)}}``.

    Args:
        specimens: group names to write (each the same synthetic CT and views).
        proper: ``False`` writes an extrinsic with determinant −1.
        omit: a path inside the file (e.g. ``"17-1882/vol/origin"``) to leave out, for the error tests.
        scalar_shape: shape of the scalar datasets (``num-rows``, spacings, ``rot-180-for-up``).
    """
    E = extrinsic(True)
    E_stored = E if proper else extrinsic(False)  # poses stay proper; only the stored extrinsic is mirrored
    A = affine_itk()
    c = volume_center(A)
    marks = landmarks_world(A)
    blob = (A @ np.append(np.array(BLOB, dtype=np.float64), 1.0))[:3]
    info = {}

    def put(group, name, data, **kw):
        full = f"{group.name.strip('/')}/{name}".strip("/")
        if omit is not None and full == omit:
            return
        group.create_dataset(name, data=data, **kw)

    with h5py.File(path, "w") as f:
        pp = f.create_group("proj-params")
        put(pp, "intrinsic", K)
        put(pp, "extrinsic", E_stored)
        put(pp, "num-rows", np.full(scalar_shape, SIZE, dtype=np.int64))
        put(pp, "num-cols", np.full(scalar_shape, SIZE, dtype=np.int64))
        put(pp, "pixel-row-spacing", np.full(scalar_shape, PIXEL))
        put(pp, "pixel-col-spacing", np.full(scalar_shape, PIXEL))
        for name in specimens:
            g = f.create_group(name)
            vol = g.create_group("vol")
            put(vol, "pixels", hu_zyx())
            put(vol, "spacing", np.array(SPACING).reshape(3, 1))
            put(vol, "origin", np.array(ORIGIN).reshape(3, 1))
            put(vol, "dir-mat", np.eye(3))
            seg = g.create_group("vol-seg").create_group("image")
            labels = np.zeros(hu_zyx().shape, dtype=np.uint8)
            labels[1:-1, 1:-1, 1:-1] = 1
            put(seg, "pixels", labels)
            lm = g.create_group("vol-landmarks")
            for k in sorted(marks):
                put(lm, k, marks[k].reshape(3, 1))
            projs = g.create_group("projections")
            Gs = []
            for n, (az, tilt, roll, flag) in enumerate(VIEWS):
                T_world_from_D = camera_pose_D(
                    c, math.radians(az), math.radians(tilt), roll=math.radians(roll)
                )
                G = T_world_from_D @ E  # cam-to-pelvis-vol, so that G · E⁻¹ = T_world_from_D
                Gs.append(G)
                p = projs.create_group(f"{n:03d}")
                names = sorted(marks)
                uv = project_deepfluoro(K, E, G, np.stack([marks[k] for k in names]))
                uv_blob = project_deepfluoro(K, E, G, blob[None])[0]
                put(p.create_group("image"), "pixels", image_with_spots([uv_blob]), compression="gzip")
                put(p["image"], "spacing", np.array([PIXEL, PIXEL]).reshape(2, 1))
                gl = p.create_group("gt-landmarks")
                for k, q in zip(names, uv):
                    put(gl, k, q.reshape(2, 1))
                gp = p.create_group("gt-poses")
                put(gp, "cam-to-pelvis-vol", G)
                put(p, "rot-180-for-up", np.full(scalar_shape, flag, dtype=np.uint8))
                put(p.create_group("gt-seg"), "pixels", np.zeros((4, 4), dtype=np.uint8))
            info[name] = {"G": Gs, "E": E, "landmarks": marks, "blob_world": blob, "affine": A}
    return info
