"""One scale of the optimisation as a static-state program: every quantity an iteration reads or writes lives
in a tensor allocated once, and one call of :meth:`StaticLevel.step` performs a whole iteration (the renders of
every view of every group, the similarity, its gradient, the tangent-space step, Adam, the schedule, the
best-iterate bookkeeping, the divergence check and the trajectory record) without reading anything back to the
host. That makes the iteration capturable as a CUDA graph (``engine="graph"``): the host then launches one graph
per iteration and touches the data only between scales. ``engine="static"`` runs the same step eagerly (any
device), and the host loop (``engine="loop"``) too, ending a scale early on the host once no group runs: one
iteration body for the three engines.
"""

from __future__ import annotations

import logging
import time

import torch

from .optim import adam_update
from .similarity import view_weights

log = logging.getLogger("mvreg.register")

ENGINES = ("auto", "loop", "static", "graph")
_TIMED_CALLS = 32  # iterations whose host time is taken one by one (see StaticLevel.run)


def resolve_engine(engine: str, device: torch.device) -> str:
    """The engine a registration on ``device`` runs: ``"auto"`` is ``"graph"`` on CUDA and ``"loop"`` on CPU."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if engine == "auto":
        return "graph" if device.type == "cuda" else "loop"
    if engine == "graph" and device.type != "cuda":
        raise ValueError(f"engine 'graph' (a CUDA graph) needs a CUDA device, got {device}; use 'static' or 'loop'")
    return engine


class StaticLevel:
    """The iterations of one scale on static tensors (module docstring).

    Args:
        steps: the ``LocalSteps`` / ``TiedSteps`` whose ``state`` ``(G, rows, ...)`` the scale starts from.
        similarity: ``T (G, N, 4, 4) float32 → (G, N)`` the differentiable similarity of every view at this scale.
        cfg: the :class:`~.config.LocalConfig`.
        lr: ``(6,)`` float64 learning rates (rad, mm).
        n_it: the scale's iterations.
        G, N: groups and views; ``active`` ``(G,)`` bool and ``done_its`` ``(G,)`` long: the groups that run and
            the iterations done so far (both carried over from the previous scale).
        moments: Adam's ``(m, v, steps taken)`` to continue from (``cfg.optimizer.carry_moments``); ``None``: a fresh
            Adam.
    """

    def __init__(self, steps, similarity, cfg, lr, n_it: int, G: int, N: int, active, done_its, moments=None):
        self.steps, self.similarity, self.cfg, self.n_it, self.G, self.N = steps, similarity, cfg, n_it, G, N
        device = steps.state.device
        self.rows = steps.shape[1]
        self.lr = lr
        self.state0 = steps.state.detach().clone()
        self.active0, self.done0 = active.clone(), done_its.clone()
        self.state = torch.empty_like(self.state0)
        self.best_state = torch.empty_like(self.state0)
        self.m = torch.empty(steps.shape, dtype=torch.float64, device=device)
        self.v = torch.empty_like(self.m)
        self.moments0 = None if moments is None else (moments[0].clone(), moments[1].clone())
        self.t0 = 0 if moments is None else int(moments[2])  # Adam's steps before this scale (a constant)
        self.it = torch.empty((), dtype=torch.long, device=device)
        self.running = torch.empty((), dtype=torch.bool, device=device)
        self.active = torch.empty(G, dtype=torch.bool, device=device)
        self.done_its = torch.empty(G, dtype=torch.long, device=device)
        self.lr_scale = torch.empty(G, dtype=torch.float64, device=device)
        self.plateau_best = torch.empty(G, device=device)
        self.plateau_bad = torch.empty(G, device=device)
        self.plateaus = torch.empty(G, device=device)
        self.best_score = torch.empty(G, self.rows, device=device)
        # the trajectory of every iteration, written in place by the step (a host list would need the host)
        self.sim_log = torch.empty(n_it, G, N, device=device)
        self.lr_log = torch.empty(n_it, G, dtype=torch.float64, device=device)
        self.pose_log = torch.empty(n_it, G, N, 4, 4, device=device)
        self.stop_log = torch.empty(n_it, dtype=torch.bool, device=device)
        self.reset()

    def reset(self) -> None:
        """Back to the scale's start (after warm-up iterations, or to run it again)."""
        self.state.copy_(self.state0)
        self.best_state.copy_(self.state0)
        if self.moments0 is None:
            self.m.zero_()
            self.v.zero_()
        else:
            self.m.copy_(self.moments0[0])
            self.v.copy_(self.moments0[1])
        self.it.zero_()
        self.running.fill_(True)
        self.active.copy_(self.active0)
        self.done_its.copy_(self.done0)
        self.lr_scale.fill_(1.0)
        self.plateau_best.fill_(float("inf"))
        self.plateau_bad.zero_()
        self.plateaus.zero_()
        self.best_score.fill_(-float("inf"))
        self.sim_log.zero_()
        self.lr_log.zero_()
        self.pose_log.zero_()
        self.stop_log.zero_()

    def step(self) -> None:
        """One iteration, on the static tensors: no host synchronisation, no Python branch on a tensor value."""
        cfg, steps, G, N, rows = self.cfg, self.steps, self.G, self.N, self.rows
        opt = cfg.optimizer
        steps.state = self.state
        T, leaf = steps.poses()
        sim = self.similarity(T)
        weights = view_weights(sim.detach(), cfg.weighting, cfg.worst_weight)
        loss_g = (weights * (1 - sim)).sum(1)
        grad = steps.grad(loss_g.sum(), leaf)
        with torch.no_grad():
            it = self.it
            it_f = it.double()
            active = self.active.clone()
            s = sim.detach()
            score = s if rows == N else s.mean(1, keepdim=True)
            better = (score > self.best_score) & active[:, None]
            self.best_score.copy_(torch.where(better, score, self.best_score))
            mask = better.view(G, rows, *([1] * (self.state.ndim - 2)))
            self.best_state.copy_(torch.where(mask, self.state, self.best_state))
            factor_it = self.lr_scale.clone()
            if opt.schedule == "step":
                factor_it = factor_it * torch.pow(opt.step_gamma, torch.floor(it_f / opt.step_size))
            idx = it.view(1)
            self.sim_log.index_copy_(0, idx, s[None])
            self.lr_log.index_copy_(0, idx, factor_it[None])
            self.pose_log.index_copy_(0, idx, T.detach().float()[None])
            delta = torch.zeros_like(self.m)
            adam_update(delta, grad.double(), self.m, self.v, it_f + (self.t0 + 1),
                        self.lr * factor_it.view(G, 1, 1), active=active.view(G, 1, 1))  # fmt: skip
            steps.apply(delta)
            new_state = steps.state
            self.done_its.add_(active.long())
            held = ~active  # groups that no longer move (they took a zero step)
            if opt.schedule == "plateau":
                lv = loss_g.detach()
                best = self.plateau_best
                improved = lv < best - opt.plateau_threshold * best.abs().clamp_max(1e30)
                self.plateau_best.copy_(torch.where(improved & active, lv, best))
                bad = torch.where(improved | ~active, torch.zeros_like(self.plateau_bad), self.plateau_bad + 1)
                hit = bad > opt.plateau_patience
                self.lr_scale.copy_(torch.where(hit, self.lr_scale * opt.plateau_factor, self.lr_scale))
                self.plateaus.add_(hit.float())
                self.plateau_bad.copy_(torch.where(hit, torch.zeros_like(bad), bad))
                active = active & (self.plateaus < opt.max_plateaus)
            # the host loop's check every check_every iterations (and at the scale's last): a diverged group,
            # or one stopped early, goes back to its best iterate of the scale and stops; when no group runs any
            # more, the scale ends
            is_check = ((it + 1) % cfg.check_every == 0) | (it == self.n_it - 1)
            finite = torch.isfinite(new_state).flatten(1).all(1)
            keep = (finite & ~held) | ~is_check
            new_state = torch.where(keep.view(G, *([1] * (new_state.ndim - 1))), new_state, self.best_state)
            active = active & (finite | ~is_check)
            stop = is_check & ~active.any()
            # after the scale has ended the remaining iterations change nothing (the host loop breaks)
            self.state.copy_(torch.where(self.running, new_state, self.state))
            self.active.copy_(active)
            self.stop_log.index_copy_(0, idx, (stop & self.running).view(1))
            self.running.copy_(self.running & ~stop)
            it.add_(1)
        steps.state = self.state

    def run(self, engine: str, on_iteration=None) -> str:
        """All the scale's iterations: replayed as a CUDA graph (``"graph"``), called eagerly (``"static"``), or
        called eagerly by the host loop (``"loop"``), which reads on the host at every check whether a group
        still runs and ends the scale when none does, calling ``on_iteration(k)`` after iteration ``k``.
        Returns what ran: ``"graph"``, ``"static"``, ``"loop"``, or ``"static (...)"`` naming why the graph
        could not be captured (logged as a warning).

        Timing, for the benchmarks: ``capture_s`` (warm-up and capture), ``launch_s`` (host time spent issuing
        the iterations, measured without synchronising), ``call_s`` (the median host time of one of the first
        32 iterations' launch or replay) and, on CUDA, :meth:`device_s` (CUDA events around them)."""
        cuda = self.state.device.type == "cuda"
        t0 = time.perf_counter()
        graph = None
        if engine == "graph":
            graph, why = self._capture()
            if graph is None:
                log.warning("mvreg.register: CUDA graph capture failed (%s); running the iterations eagerly", why)
                engine = f"static (CUDA graph capture failed: {why})"
        self.capture_s = time.perf_counter() - t0
        self._events = None
        if cuda:
            self._events = (torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True))
            self._events[0].record()
        calls = []
        t1 = time.perf_counter()
        for k in range(self.n_it):
            t = time.perf_counter()
            if graph is not None:
                graph.replay()
            else:
                self.step()
            if k < _TIMED_CALLS:
                calls.append(time.perf_counter() - t)
            if engine == "loop":
                if on_iteration is not None:
                    on_iteration(k)
                if ((k + 1) % self.cfg.check_every == 0 or k == self.n_it - 1) and not bool(self.running):
                    break
        self.launch_s = time.perf_counter() - t1
        # the host's own cost of one iteration: the median of the first calls, before a GPU slower than the host
        # fills the launch queue and the host waits in it (the total above then tends to the device time)
        self.call_s = sorted(calls)[len(calls) // 2]
        if cuda:
            self._events[1].record()
        self.steps.state = self.state
        return "graph" if graph is not None else engine

    def device_s(self) -> float | None:
        """Device time of the iterations (CUDA events; synchronises), ``None`` on CPU."""
        if self._events is None:
            return None
        self._events[1].synchronize()
        return self._events[0].elapsed_time(self._events[1]) / 1e3

    def _capture(self):
        """``(graph, None)``, or ``(None, reason)`` when capture fails; the state is at the scale's start either way.

        Two eager iterations on a side stream first (PyTorch's recipe): they load Warp's kernels, fill the
        renderer's caches and the autograd / cuBLAS workspaces, none of which may happen during capture."""
        device = self.state.device
        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        try:
            with torch.cuda.stream(side):
                for _ in range(min(2, self.n_it)):
                    self.step()
            torch.cuda.current_stream(device).wait_stream(side)
            self.reset()
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                self.step()
        except Exception as exc:  # capture is an optimisation: any failure falls back to the eager step
            try:
                torch.cuda.synchronize(device)
            except Exception:  # pragma: no cover - a sticky CUDA error surfaces on the eager path
                pass
            self.reset()
            return None, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        self.reset()
        return graph, None

    def executed(self) -> int:
        """How many iterations ran before the scale ended (one host read)."""
        stops = self.stop_log.nonzero()
        return int(stops[0, 0]) + 1 if stops.numel() else self.n_it
