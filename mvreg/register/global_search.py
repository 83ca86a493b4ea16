"""The global stage before the local optimisation: a seeded search over pose offsets around the starting poses,
every candidate scored in one batched low-resolution render by the similarity the local stage ascends.

The local stage (Adam on the similarity, :mod:`.local`) converges only from starts inside the basin of the true
pose; a regressor's estimate may lie outside it. The search samples candidate offsets ``δ`` in the same tangent
coordinates the local stage uses (rotation about the CT centre in the camera's axes, rad; translation along them,
mm), ``T = C · Exp(δ) · C⁻¹ · T_start`` for independent views and ``x = x_start + δ`` for a group's shared twist
(:class:`~mvreg.register.poses.PoseModel`), in rounds:

- round 0: the start itself and ``K − 1`` offsets ``δ = σ ⊙ Φ⁻¹(u)``, ``u`` a scrambled Sobol set of the seed
  (``σ`` = ``rot_deg`` / ``trans_mm`` per component: the spread of the regressor's error); the
  ``M = keep`` best-scoring candidates of each view (of each group, tied) become ``M`` tracks;
- rounds 1 … ``rounds − 1``: around each track's best so far, the track itself and ``K − 1`` new offsets
  at the spread × ``shrink`` per round (elitist: a track's score never falls).

With a translation :class:`~.config.Grid` of ``n`` points (odd) a round comes first: the start and the offsets
of a centred ``n × n × n`` grid of translations ``spacing_mm`` apart (no rotation), scored at the image size /
the grid's ``scale``; the rounds above then search around each of its ``keep`` best local maxima
(:func:`grid_maxima`), round 0 keeping ``M`` tracks per maximum. The regressor's error on a patient CT can
be a translation far outside the rounds' spread (100-300 mm, the rotation within a few degrees): random
offsets in six dimensions rarely land there, a grid over the three translations covers them. (On the chest CT
of docs/results.md its single best at a coarse render did not reduce the gross failures; four maxima refined
in the retries only, ``retries.grid`` of the ``rig`` preset, recovered the one left.)

Every view of every group shares one set of offsets per round, so a group searched in a batch ends exactly as it
would alone, and the whole search is deterministic under its ``seed``. The scores are the local stage's
similarity (its measure with the patch window scaled, the ``border`` mask and, with ``fit_bone``, the
fitted bone factor) at the image size divided by the search's ``scale``; the truth is never used.
(:class:`~.config.GlobalSearch` holds these settings.)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from .. import se3
from ..preprocess import border_mask, resize, resize_detector
from .config import GlobalSearch, Similarity
from .poses import PoseModel
from .similarity import bone_fit, similarity_target


@dataclass
class GlobalSearchResult:
    """What :func:`global_search` found for ``G`` groups of ``N`` views and ``M`` tracks (``search.keep``,
    times ``search.grid.keep`` with the translation grid).

    Attributes:
        model: a :class:`PoseModel` of ``M · G`` groups (track-major: group ``m · G + g``), the ``M`` tracks'
            best candidates as starts for the local stage, parametrised like the input model.
        T_world_from_cam: ``(M, G, N, 4, 4)`` float64, those starts' poses (mm).
        score: ``(M, G, N)`` their low-resolution scores (per group, the mean over its views, repeated, for tied
            models), best track first.
        score_initial: ``(G, N)`` the low-resolution score of the given starts.
        candidates: poses scored per view (every round, every track).
        time_s: wall time of the search (s).
    """

    model: PoseModel
    T_world_from_cam: torch.Tensor
    score: torch.Tensor
    score_initial: torch.Tensor
    candidates: int
    time_s: float


def offset_grid(points: int, spacing: float, axes: str = "translation") -> torch.Tensor:
    """A grid's offsets: ``(points³, 6)`` float64, the three ``axes`` components (``"translation"``, mm, or
    ``"rotation"``, rad) on a centred cubic grid of ``points`` per axis (odd, so that the start itself is row
    ``points³ // 2``) ``spacing`` apart, the other three zero."""
    if points < 3 or points % 2 == 0:
        raise ValueError(f"a grid needs an odd number >= 3 of points per axis, got {points}")
    if axes not in ("translation", "rotation"):
        raise ValueError(f"a grid's axes are 'translation' or 'rotation', got {axes!r}")
    axis = (torch.arange(points, dtype=torch.float64) - (points - 1) / 2) * float(spacing)
    a, b, c = torch.meshgrid(axis, axis, axis, indexing="ij")
    out = torch.zeros(points**3, 6, dtype=torch.float64)
    cols = slice(3, 6) if axes == "translation" else slice(0, 3)
    out[:, cols] = torch.stack([a.flatten(), b.flatten(), c.flatten()], dim=1)
    return out


def grid_offsets(grid) -> torch.Tensor:
    """A :class:`~.config.Grid`'s ``(points³, 6)`` offsets (:func:`offset_grid`; its ``spacing_deg`` in rad)."""
    if grid.axes == "rotation":
        return offset_grid(grid.points, math.radians(grid.spacing_deg), "rotation")
    return offset_grid(grid.points, grid.spacing_mm, "translation")


def translation_grid(points: int, spacing_mm: float) -> torch.Tensor:
    """The translation grid's offsets (:func:`offset_grid` over the translations, ``spacing_mm`` apart)."""
    return offset_grid(points, spacing_mm, "translation")


def candidate_offsets(k: int, rot_deg: float, trans_mm: float, seed: int, rounds: int = 1) -> list[torch.Tensor]:
    """The search's offsets: per round a ``(k, 6)`` float64 tensor, row 0 zero (the round's centre) and ``k − 1``
    rows ``σ ⊙ Φ⁻¹(u)`` of a scrambled Sobol sequence ``u`` seeded by ``seed``, unscaled by the rounds' shrink
    (rotation rad, translation mm; ``σ = (rot_deg in rad,) × 3 + (trans_mm,) × 3``)."""
    if k < 1:
        raise ValueError(f"the global search needs at least 1 candidate per round, got {k}")
    sobol = torch.quasirandom.SobolEngine(6, scramble=True, seed=int(seed))
    sigma = torch.tensor([math.radians(rot_deg)] * 3 + [float(trans_mm)] * 3, dtype=torch.float64)
    out = []
    for _ in range(rounds):
        u = sobol.draw(k - 1, dtype=torch.float64).clamp(1e-6, 1 - 1e-6)
        out.append(torch.cat([torch.zeros(1, 6, dtype=torch.float64), torch.special.ndtri(u) * sigma]))
    return out


def grid_maxima(score: torch.Tensor, points: int, keep: int) -> torch.Tensor:
    """The translation grid's ``keep`` best local maxima per view: ``score`` ``(points³, G, N)`` (the order of
    :func:`translation_grid`) → ``(keep, G, N)`` row indices, best first. A local maximum is at least its 26
    neighbours' score; where a view has fewer than ``keep``, its best other points follow. NaN scores rank
    last. Separate maxima rather than the ``keep`` best points: those mostly crowd one basin."""
    if not 1 <= keep <= points**3:
        raise ValueError(f"the grid keeps 1 to {points ** 3} centres, got {keep}")
    s = score.nan_to_num(-math.inf)
    k, G, N = s.shape
    cube = s.permute(1, 2, 0).reshape(G * N, 1, points, points, points)
    peak = torch.nn.functional.max_pool3d(cube, 3, stride=1, padding=1)  # pads with -inf
    is_max = ((cube >= peak) & torch.isfinite(cube)).reshape(G * N, k).T.reshape(k, G, N)
    order = torch.sort(s, dim=0, descending=True, stable=True).indices
    first = torch.sort((~is_max).gather(0, order).byte(), dim=0, stable=True).indices  # maxima first
    return order.gather(0, first)[:keep]


#: Pixels rendered at once by the translation grid (its candidates are scored in chunks of this size).
GRID_PIXELS_PER_RENDER = 1 << 22


class CandidateScorer:
    """The similarity of candidate poses at one resolution: ``score(T (C, G·N, 4, 4)) → (C, G·N)``, all ``C · G ·
    N`` DRRs in one render, candidate ``c`` of view ``j`` against target ``j``."""

    def __init__(self, problem, targets, cfg: Similarity, factor: int, labels):
        """``problem``: the :class:`~.problem.RegistrationProblem`; ``targets`` ``(G · N, 1, H, W)`` its checked
        targets (or any others on its detector); ``factor`` the downsampling of the render; ``labels`` the bone
        labels with ``cfg.fit_bone``, else ``None``; ``cfg`` the :class:`~.config.Similarity`."""
        detector = problem.detector
        self.GN, _, H, W = targets.shape
        h, w = (H, W) if factor == 1 else (max(2, round(H / factor)), max(2, round(W / factor)))
        det = detector if factor == 1 else resize_detector(detector, h, w)
        self.targets = targets if factor == 1 else resize(targets, (h, w))
        self.patch = max(3, min(round(cfg.patch_size / factor), h, w))
        self.mask = border_mask(h, w, cfg.border, problem.device) if cfg.border > 0 else None
        self.drr = problem.drr(det, labels, factor)
        self.cfg = cfg
        self.fit = labels is not None
        self._sims: dict[int, object] = {}

    def _similarity(self, copies: int):
        if copies not in self._sims:  # one prepared target set per candidate count (at most two per search)
            tgt = self.targets.repeat(copies, 1, 1, 1)
            base = similarity_target(tgt, self.cfg.measure, self.patch, self.cfg.patch_weight, self.mask)
            if self.fit:
                combine = bone_fit(tgt, self.mask, self.cfg.fit_bone_range)
                self._sims[copies] = lambda ch, base=base, combine=combine: base(combine(ch)[0])
            else:
                self._sims[copies] = base
        return self._sims[copies]

    @torch.no_grad()
    def __call__(self, T: torch.Tensor) -> torch.Tensor:
        C = T.shape[0]
        img = self.drr(T.reshape(C * self.GN, 4, 4).to(self.targets.device).float())
        return self._similarity(C)(img).view(C, self.GN).double().cpu()


def global_search(problem, model: PoseModel, search: GlobalSearch, similarity: Similarity) -> GlobalSearchResult:
    """Search around ``model``'s starts for better ones (module docstring).

    Args:
        problem: the :class:`~.problem.RegistrationProblem` (volume, affine, detector, ``(G, N, 1, H, W)``
            targets, renderer, bone voxels).
        model: the starts: an independent :class:`PoseModel` (one twist per view, searched per view) or a tied one
            (one shared twist per group, searched per group by the mean score of its views).
        search: the :class:`~.config.GlobalSearch`; similarity: the :class:`~.config.Similarity` its
            candidates are scored by (the local stage's).

    Returns:
        :class:`GlobalSearchResult`.
    """
    t0 = time.perf_counter()
    K, M, rounds = search.candidates, search.keep, search.rounds
    if M > K:
        raise ValueError(f"global_search.keep ({M}) cannot exceed global_search.candidates ({K})")
    flat = problem.checked_targets(model)
    G, N = problem.shape
    labels = problem.bone_labels() if similarity.fit_bone else None
    score_fn = CandidateScorer(problem, flat, similarity, search.scale, labels)
    offsets = candidate_offsets(K, search.rot_deg, search.trans_mm, search.seed, rounds)
    tied = model.center is None

    if tied:
        A, B, d = (t.double().cpu() for t in (model.A, model.B, model.offsets))
        x_start = model.x0.double().cpu()  # (G, 1, 6)

        def poses_of(x):  # (C, G, 1, 6) → (C, G, N, 4, 4)
            C = x.shape[0]
            return (A[None] @ se3.se3_exp(x.expand(C, G, N, 6) + d[None]) @ B[None]).reshape(C, G, N, 4, 4)

        def candidates(centre, delta):  # centre (T, G, 1, 6), delta (k, 6) → (T, k, G, 1, 6)
            return centre[:, None] + delta[None, :, None, None]

        def score_of(T, fn=score_fn):  # (C, G, N, 4, 4) → (C, G, N): a group's mean score, per view
            s = fn(T.reshape(T.shape[0], G * N, 4, 4)).view(-1, G, N)
            return s.mean(2, keepdim=True).expand(-1, G, N)

        centre = x_start[None]  # (1, G, 1, 6)
    else:
        c = model.center.double().cpu()

        def poses_of(T):
            return T

        def candidates(centre, delta):  # centre (T, G, N, 4, 4) → (T, k, G, N, 4, 4)
            frame = se3.make_transform(centre[..., :3, :3], c.expand(*centre.shape[:-2], 3))
            local = se3.inverse(frame) @ centre
            return frame[:, None] @ se3.se3_exp(delta)[None, :, None, None] @ local[:, None]

        def score_of(T, fn=score_fn):
            return fn(T.reshape(T.shape[0], G * N, 4, 4)).view(-1, G, N)

        centre = model.initial_poses().double().cpu()[None]  # (1, G, N, 4, 4)

    def pick(values, index):  # values (C, G, K', ...) indexed by (M', G, N) along dim 0, per view
        if tied:  # one shared twist per group: every view of a group picks the same candidate
            return values.gather(0, index[:, :, :1, None].expand(-1, -1, -1, 6))
        return values.gather(0, index[..., None, None].expand(-1, -1, -1, 4, 4))

    counted = 0
    best_score = score_initial = None
    grid = search.grid
    if grid is not None:
        # A dense grid first, at a coarser render: a start whose translation (or rotation) is far outside the
        # random rounds' spread (a regressor's estimate can be 100-300 mm off while its rotation is close, or
        # 11-19° off in rotation) is moved next to the right one; the rounds below search around its maxima.
        score_initial = score_of(poses_of(centre))[0].clone()
        grid_fn = score_fn
        if grid.scale != search.scale:
            grid_fn = CandidateScorer(problem, flat, similarity, grid.scale, labels)
        cand = candidates(centre, grid_offsets(grid))[0]  # (k, G, ·, ·)
        h, w = grid_fn.targets.shape[-2:]
        chunk = max(1, GRID_PIXELS_PER_RENDER // (G * N * h * w))
        s = torch.cat([score_of(poses_of(c), grid_fn) for c in cand.split(chunk)])  # (k, G, N)
        best = grid_maxima(s, grid.points, grid.keep)  # (Mg, G, N)
        centre = torch.stack([pick(cand, best[m : m + 1])[0] for m in range(best.shape[0])])  # (Mg, G, ·, ·)
        counted += cand.shape[0]
    for r, delta in enumerate(offsets):
        delta = delta * search.shrink**r
        cand = candidates(centre, delta)  # (tracks, K, G, ·, ·)
        tracks = cand.shape[0]
        flat_cand = cand.reshape(tracks * K, *cand.shape[2:])
        s = score_of(poses_of(flat_cand)).view(tracks, K, G, N)
        counted += tracks * K
        if r == 0:
            if score_initial is None:
                score_initial = s[0, 0].clone()
            # the M best of round 0 per view around each centre (one centre, or the grid's maxima)
            top = s.nan_to_num(-math.inf).topk(M, dim=1)  # (centres, M, G, N)
            best_score = top.values.flatten(0, 1)
            centre = torch.cat([pick(cand[t], top.indices[t]) for t in range(tracks)])  # (centres · M, G, …)
        else:
            order = s.nan_to_num(-math.inf).argmax(1)  # (M, G, N): each track's best (index 0: itself)
            best_score = s.gather(1, order[:, None]).squeeze(1)
            centre = torch.stack([pick(cand[m], order[m : m + 1])[0] for m in range(tracks)])
    # best track first (later rounds, and the grid's several centres, may reorder them)
    M = best_score.shape[0]
    order = torch.sort(best_score, dim=0, descending=True, stable=True).indices
    best_score = best_score.gather(0, order)
    centre = torch.stack([pick(centre, order[m : m + 1])[0] for m in range(M)])
    T_best = poses_of(centre).reshape(M, G, N, 4, 4)
    if tied:
        starts = PoseModel(
            A=A.repeat(M, 1, 1, 1), B=B.repeat(M, 1, 1, 1), offsets=d.repeat(M, 1, 1), x0=centre.reshape(M * G, 1, 6)
        )
    else:
        starts = PoseModel.independent(T_best.reshape(M * G, N, 4, 4), c)
    return GlobalSearchResult(
        model=starts,
        T_world_from_cam=T_best,
        score=best_score,
        score_initial=score_initial,
        candidates=counted,
        time_s=time.perf_counter() - t0,
    )
