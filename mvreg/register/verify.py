"""The verdict on a registered view: a score computed once more at its final pose, independent of what the
optimisation ascended (:class:`Verifier`), and the status rule it sets (:func:`flag_unverified`).

The similarity an optimisation ascends cannot tell its own failures: it was driven up, wherever it ended (on
simulated temporal pairs the paper's global NCC ended 0.98-0.999 at poses up to 279 mm from the truth, docs/
results.md). The verification scores each view at full resolution by ``Checks.verify_measure`` (the local
stage's similarity settings — border, patch window, fitted bone contrast — with that measure); a view below
``Checks.verify_below`` is never ``"ok"``."""

from __future__ import annotations

import dataclasses

import torch

from .config import Checks, Similarity
from .global_search import CandidateScorer


class Verifier:
    """``verifier(T (G, N, 4, 4)) → (G, N)`` float64: each view's verification score at poses ``T`` against
    ``problem``'s targets (``problem``: a :class:`~.problem.RegistrationProblem`)."""

    def __init__(self, problem, similarity: Similarity, checks: Checks):
        sim = dataclasses.replace(similarity, measure=checks.verify_measure)
        labels = problem.bone_labels() if sim.fit_bone else None
        self.shape = problem.shape
        self.scorer = CandidateScorer(problem, problem.checked_targets(), sim, verify_factor(problem, checks), labels)

    def __call__(self, T: torch.Tensor) -> torch.Tensor:
        G, N = self.shape
        return self.scorer(T.reshape(1, G * N, 4, 4)).view(G, N)


def verify_factor(problem, checks: Checks) -> int:
    """The downsampling factor of the verification's render: the whole factor nearest the working size /
    ``checks.verify_size`` (1 without one, or where the working size is already smaller)."""
    if not checks.verify_size:
        return 1
    H, W = problem.targets.shape[-2:]
    return max(1, round(min(H, W) / checks.verify_size))


def unverified(score: torch.Tensor, checks: Checks) -> torch.Tensor:
    """``(G, N)`` bool: the views whose verification ``score`` is below ``checks.verify_below`` or not finite
    (none when the check is off, ``verify_below = -1``)."""
    if checks.verify_below <= -1:
        return torch.zeros(score.shape, dtype=torch.bool)
    return ~(torch.isfinite(score) & (score >= checks.verify_below))


def flag_unverified(res, score: torch.Tensor, checks: Checks) -> None:
    """Record ``score`` (``res.verification``) and turn the views below the threshold that did not fail into
    ``"warning"``s whose reason starts ``"not verified"`` (in place)."""
    res.verification = score
    for g, i in unverified(score, checks).nonzero().tolist():
        if res.status[g][i] == "failed":
            continue
        why = (
            f"not verified: {checks.verify_measure} {float(score[g, i]):.3f} at the final pose is below "
            f"checks.verify_below = {checks.verify_below:g}; likely not captured, check the overlay"
        )
        res.status[g][i] = "warning"
        res.reasons[g][i] = f"{res.reasons[g][i]}; {why}" if res.reasons[g][i] else why
