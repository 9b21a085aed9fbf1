"""The tuning run: batches, validation, checkpoints, outputs."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

import formation_jax as fj

from . import params as params_mod
from .objective import Objective, RobustObjective
from .optimizer import Feasibility, TunerState, check_feasible, guarded, guarded_lbfgs, make_optimizer
from .sharding import shard_batch
from .surrogate import barrier

__all__ = [
    "TuneConfig",
    "TuneResult",
    "tune",
    "converged",
    "stalled",
    "most_square_mesh",
    "VALIDATION_SEED_OFFSET",
    "METHODS",
]

#: Validation initial states use seed + this offset (disjoint from training).
VALIDATION_SEED_OFFSET = 10_000

#: The largest step of a fixed-step (robust) training loss when neither ``dt`` nor ``train_dt`` is
#: given, h: twice the simulator's default.  RK4 is fourth order, so the training loss moves by
#: 3e-5 (delayed 0.05 h) and 1.2e-3 (estimated 0.05 h) of itself at the paper gains and by 1e-8 or
#: less at tuned ones, and its gradient costs half as much (benchmarks/RESULTS.md).  Validation
#: and the reported loss stay on the simulator's grid.
TRAIN_DT = 0.01

#: The contractivity barrier's weight when ``barrier`` is not given, as a fraction of the training
#: loss at the starting gains (1/60: the 1e-3 the paper's setting was tuned with, 0.061 x 1/60).
#: The losses of the settings differ twenty-fold (0.061 ideal, 1.09 with 0.05 h delays), and a
#: weight fixed in absolute terms left the delayed run next to the boundary, where the barrier's
#: H-infinity peaks meet and the line search crawled: 200 steps without converging at 1e-3,
#: converged after 92 at 0.018 (benchmarks/RESULTS.md).
BARRIER_FRACTION = 1.0 / 60.0

#: The optimisers (``TuneConfig.method``) and their convergence windows when ``window`` is not given.
METHODS = ("lbfgs", "adam")
DEFAULT_WINDOW = {"lbfgs": 5, "adam": 20}

HISTORY_FIELDS = ("step", "loss", "accepted", "shrinks", "margin", "abscissa", "eps", "val_loss", "step_time")


def most_square_mesh(num_agents: int) -> tuple[int, int]:
    """The (r, c) mesh with r * c = N and r <= c as close as possible (64 -> 8x8)."""
    N = int(num_agents)
    if N < 2:
        raise ValueError(f"`agents` must be >= 2, got {num_agents}")
    r = max(d for d in range(1, int(np.sqrt(N)) + 1) if N % d == 0)
    return (r, N // r)


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Everything that defines a run (stored in DIR/config.json for --resume)."""

    mesh: tuple[int, ...] = (8, 8)
    model: str = "nonlinear"
    steps: int = 200  # at most; the run stops earlier once `converged`
    method: str = "lbfgs"  # "lbfgs" (quasi-Newton, line search) or "adam" (learning rate `lr`)
    tol: float = 1e-3  # convergence: relative fall of the training loss over `window` steps
    window: int | None = None  # None: DEFAULT_WINDOW[method]
    batch: int = 4
    val_batch: int = 8
    lr: float = 0.08
    schedule: str = "constant"
    rho: float = 1e-2
    horizon: float | None = None  # hours; None = one orbit
    seed: int = 0
    margin_floor: float = 1e-3
    gains_kind: str = "shared"
    field_degree: int = 1
    val_every: int = 10
    rtol: float = 1e-6
    atol: float = 1e-6
    max_steps: int = 4096
    checkpoints: int | None = None  # given: the checkpointed reverse pass with this many (see Objective)
    max_shrink: int = 6
    barrier: float | None = None  # the barrier's weight; None: BARRIER_FRACTION x the starting training loss
    # The setting the loss is measured in (robust tuning); defaults are the paper's ideal network.
    truth: str | None = None
    comm: str = "ideal"
    delay: float | None = None
    sample_period: float | None = None
    filter_tau: float | None = None
    drop_prob: float = 0.0
    packet_period: float = 0.01
    comm_seed: int = 0
    umax: float | None = None
    saturation: str = "axis"
    noise_q: float = 0.0
    noise_p: float = 0.0
    noise_seed: int = 0
    dt: float | None = None  # the fixed-step simulator's largest step: validation, the reported loss
    train_dt: float | None = None  # the training loss's; None: TRAIN_DT if `dt` is None, else `dt`
    max_link_gain: float | None = None  # hard limit on one link's peak gain (None: no limit)
    command: str = ""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"`method` must be 'lbfgs' or 'adam', got {self.method!r}")
        if self.window is None:
            object.__setattr__(self, "window", DEFAULT_WINDOW[self.method])
        checks = [
            ("steps", self.steps >= 0, ">= 0"),
            ("tol", self.tol >= 0, ">= 0"),
            ("window", self.window >= 1, ">= 1"),
            ("batch", self.batch >= 1, ">= 1"),
            ("val_batch", self.val_batch >= 1, ">= 1"),
            ("lr", self.lr > 0, "> 0"),
            ("rho", self.rho >= 0, ">= 0"),
            ("margin_floor", self.margin_floor > 0, "> 0"),
            ("val_every", self.val_every >= 1, ">= 1"),
            ("rtol", self.rtol > 0, "> 0"),
            ("atol", self.atol > 0, "> 0"),
        ]
        for name, ok, want in checks:
            if not ok:
                raise ValueError(f"`{name}` must be {want}, got {getattr(self, name)!r}")
        b = self.barrier
        if b is not None and not (isinstance(b, (int, float)) and np.isfinite(b) and b >= 0):
            raise ValueError(f"`barrier` (--barrier) must be a number >= 0, got {b!r}")
        t = self.train_dt
        if t is not None and not (isinstance(t, (int, float)) and np.isfinite(t) and t > 0):
            raise ValueError(f"`train_dt` (--train-dt) must be a positive number of hours, got {t!r}")
        if self.horizon is not None and not self.horizon > 0:
            raise ValueError(f"`horizon` must be > 0 hours, got {self.horizon}")
        if self.gains_kind not in ("shared", "per_agent", "field"):
            raise ValueError(f"`gains_kind` must be shared, per_agent or field, got {self.gains_kind!r}")
        for name in ("model", "truth"):
            v = getattr(self, name)
            if v not in ("nonlinear", "cw", "j2") and not (name == "truth" and v is None):
                raise ValueError(f"`{name}` must be 'nonlinear', 'cw' or 'j2', got {v!r}")
        comm = self.setting()[0]  # validates the communication / actuator / sensor fields
        g = self.max_link_gain
        if g is not None:
            name = "`max_link_gain` (--max-link-gain)"
            if not (isinstance(g, (int, float)) and np.isfinite(g) and g > 0):
                raise ValueError(f"{name} must be a positive number, got {g!r}")
            if self.gains_kind != "shared":
                raise ValueError(f"{name} needs shared gains: one link's gain is defined for identical agents")
            if comm.lossy:
                raise ValueError(f"{name}: a lossy link (drop_prob > 0) is not time-invariant and has no link gain")
            if g < 1:
                raise ValueError(
                    f"{name} = {g:g} cannot be met by any gains: every link passes a constant offset with gain "
                    "exactly 1 (T(0) = I), so its peak gain is >= 1"
                )
            if comm.mode == "estimated" and g <= 1:
                raise ValueError(
                    f"{name} = {g:g} cannot be met by any gains with estimated accelerations: one such link's gain "
                    "exceeds 1 at low frequencies for every choice of gains (docs/model.md, one link's transfer)"
                )

    def setting(self):
        """``(comm, saturation, noise)`` of the loss (ValueError naming the field if invalid)."""
        return fj.cli.setting_from_args(self)

    @property
    def training_dt(self) -> float | None:
        """The training loss's largest step (`train_dt`, else `TRAIN_DT` or the given `dt`)."""
        if self.train_dt is not None:
            return float(self.train_dt)
        return TRAIN_DT if self.dt is None else self.dt

    @property
    def robust(self) -> bool:
        """True when the loss is measured off the paper's ideal network (fixed-step simulator)."""
        return fj.needs_discrete(*self.setting())

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["mesh"] = list(self.mesh)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "TuneConfig":
        d = dict(d)
        d["mesh"] = tuple(d["mesh"])
        d.setdefault("method", "adam")  # runs stored before the method was a setting were Adam's
        d.setdefault("train_dt", d.get("dt") or 0.005)  # ... and trained on the simulator's grid
        return cls(**d)


@dataclasses.dataclass
class TuneResult:
    gains: fj.Gains  # best feasible iterate by validation loss
    theta: np.ndarray
    best_step: int
    loss_initial: float  # validation loss of the starting gains
    loss_final: float  # validation loss of the returned gains
    feasibility: Feasibility
    history: list
    scenario: fj.Scenario
    config: TuneConfig
    c_n_start: float | None = None  # robust runs: worst c_N over the validation states, start gains
    c_n_final: float | None = None  # the same for the returned gains
    # "converged", "step limit", "stalled" (no feasible step lowers the loss, L-BFGS) or
    # "interrupted" (stop_after)
    stopped: str = "step limit"
    steps_run: int = 0  # optimiser steps taken in all (with a resumed run's earlier ones)
    # shared gains in the paper's setting: `expected_loss` of the start and returned gains and
    # `best_identical_gains`' loss (keys start, final, best); None elsewhere
    expected: dict | None = None
    barrier_weight: float | None = None  # the contractivity barrier's weight in the training loss


class Problem:
    """The compiled pieces of one configuration (built once, reused every step)."""

    def __init__(self, cfg: TuneConfig, start_gains: fj.Gains | None = None):
        self.cfg = cfg
        self.scenario = fj.paper_sff(cfg.mesh, model=cfg.model, truth=cfg.truth)
        sc = self.scenario
        n = sc.network.n
        if cfg.gains_kind == "shared":
            self.param = params_mod.shared(n)
        elif cfg.gains_kind == "per_agent":
            self.param = params_mod.per_agent(n)
        else:
            self.param = params_mod.field(sc.graph, cfg.field_degree, n)
        self.start_gains = sc.gains if start_gains is None else start_gains
        self.t_final = t_final = sc.t_final if cfg.horizon is None else float(cfg.horizon)
        if cfg.robust:
            comm, saturation, noise = cfg.setting()

            def robust(dt):
                model = fj.FixedStep(
                    sc.network,
                    comm,
                    t_final,
                    saturation=saturation,
                    noise=noise,
                    dt=dt,
                    rho=cfg.rho,
                    max_steps=sys.maxsize,  # `tune` checked the run against its own budget
                )
                return RobustObjective(model)

            self.objective = robust(cfg.dt)  # validation and what the run reports
            self.train_objective = robust(cfg.training_dt)
        else:
            self.objective = Objective(
                sc.network,
                t_final,
                rho=cfg.rho,
                rtol=cfg.rtol,
                atol=cfg.atol,
                max_steps=cfg.max_steps,
                checkpoints=cfg.checkpoints,
            )
            self.train_objective = self.objective
        q, p = sc.initial_states(cfg.seed, cfg.batch)
        self.train = (shard_batch(q, "batch (--batch)"), shard_batch(p, "batch (--batch)"))
        q, p = sc.initial_states(cfg.seed + VALIDATION_SEED_OFFSET, cfg.val_batch)
        self.val = (shard_batch(q, "val_batch (--val-batch)"), shard_batch(p, "val_batch (--val-batch)"))
        obj, train_obj, par = self.objective, self.train_objective, self.param

        def train_loss(th, q0, p0):
            return train_obj(par.gains(th), q0, p0)

        self._vg = jax.jit(jax.value_and_grad(train_loss))
        self._v = jax.jit(train_loss)
        # Robust losses: the forward solve with what its reverse pass needs, and that pass on its
        # own (a jitted `jax.vjp` returns its pullback with the residuals as arrays).  A line
        # search's accepted trial then has its gradient without a second forward solve
        # (`value`, `value_and_grad`).
        self._fwd = jax.jit(lambda th, q0, p0: jax.vjp(lambda t: train_loss(t, q0, p0), th))
        self._bwd = jax.jit(lambda pullback, loss: pullback(jnp.ones_like(loss))[0])
        self._pending = None  # (theta, loss, pullback) of the last robust forward solve
        mu = cfg.barrier
        if mu is None:  # relative to the loss at the start (the same on --resume)
            th0 = self.theta0()
            start = self._forward(th0) if cfg.robust else self._vg(th0, *self.train)[0]
            mu = BARRIER_FRACTION * abs(float(start))
        self.barrier_weight = float(mu)
        # The barrier depends on the gains alone: its own program, on one device.  Inside the
        # program of a batch sharded over several CPU devices its gradient (eigvalsh and complex
        # solves, replicated on every device) never returned (benchmarks/RESULTS.md).
        self._barrier_vg = jax.jit(jax.value_and_grad(lambda th: barrier(par.gains(th), mu))) if mu > 0 else None
        if cfg.robust:  # the validation loss and the worst c_N, one program for both

            def validate(th, q0, p0):
                out = jax.vmap(lambda q, p: obj.model(par.gains(th), q, p))(q0, p0)
                loss = jnp.where(jnp.isfinite(out["loss"]), out["loss"], jnp.inf)  # as RobustObjective
                return jnp.mean(loss), jnp.max(out["c_N"])

            self._val = jax.jit(validate)
        else:
            self._val = jax.jit(lambda th, q0, p0: (obj(par.gains(th), q0, p0), jnp.nan))
        self.link = None if cfg.max_link_gain is None else (cfg.setting()[0], float(cfg.max_link_gain))
        if cfg.method == "adam":
            self.optimizer = make_optimizer(cfg.lr, cfg.schedule, cfg.steps)
            self.tuner = guarded(
                self.value_and_grad, self.optimizer, self.gains_of, cfg.margin_floor, cfg.max_shrink, link=self.link
            )
        else:
            # A fixed-step loss's gradient costs five to seven forward solves: the line search tries
            # candidates by their loss alone (the adaptive loss's gradient costs about two).
            self.tuner = guarded_lbfgs(
                self.value_and_grad,
                self.gains_of,
                cfg.margin_floor,
                cfg.max_shrink,
                link=self.link,
                value=self.value if cfg.robust else None,
            )

    def gains_of(self, theta):
        return self.param.gains(theta)

    def _forward(self, theta):
        """The batch's mean loss at ``theta`` by the robust loss's forward solve; its pullback is
        kept for `value_and_grad` at the same ``theta`` (the last one only)."""
        self._pending = None  # the last trial's residuals go before the next are made
        loss, pullback = self._fwd(theta, *self.train)
        self._pending = (np.asarray(theta), loss, pullback)
        return loss

    def release(self):
        """Drop the last forward solve's residuals (kept for a gradient at its point, `_forward`)."""
        self._pending = None

    def value_and_grad(self, theta):
        """The training loss (the batch's mean loss plus the barrier) and its gradient.

        With a robust loss, the last `value` at the same ``theta`` (a line search's accepted trial)
        has already run the forward solve: only the reverse pass runs (the loss and gradient of one
        value-and-gradient program, to round-off)."""
        if self.cfg.robust:
            if self._pending is None or not np.array_equal(self._pending[0], np.asarray(theta)):
                self._forward(theta)
            _, loss, pullback = self._pending
            self._pending = None
            grad = self._bwd(pullback, loss)
        else:
            loss, grad = self._vg(theta, *self.train)
        if self._barrier_vg is None:
            return loss, grad
        b, gb = self._barrier_vg(np.asarray(theta))  # on this process's default device
        return loss + np.asarray(b), grad + np.asarray(gb)

    def value(self, theta) -> float:
        """The training loss alone (as `value_and_grad`'s)."""
        loss = float(self._forward(theta) if self.cfg.robust else self._v(theta, *self.train))
        if self._barrier_vg is None:
            return loss
        return loss + float(self._barrier_vg(np.asarray(theta))[0])

    def validation(self, theta) -> tuple[float, float]:
        """The validation loss and the worst c_N over the validation states in the loss's setting
        (NaN in the paper's setting), from one run of the validation program."""
        loss, c_n = self._val(theta, *self.val)
        return float(loss), float(c_n)

    def validation_loss(self, theta) -> float:
        return self.validation(theta)[0]

    def validation_amplification(self, theta) -> float:
        """Worst c_N over the validation states in the loss's (non-ideal) setting."""
        return self.validation(theta)[1]

    def theta0(self):
        return jnp.asarray(self.param.theta(self.start_gains, self.scenario.graph.num_agents))


_PROBLEMS: dict = {}


def estimate(cfg: TuneConfig):
    """`formation_jax.resources.Estimate` of one tuning run: the network, and for the training batch
    the forward working set and what reverse mode keeps (for a fixed-step loss its carry at every
    step, `formation_jax._discrete.estimate`; for the adaptive loss up to 1024 checkpoints of eight
    state copies, at most ``Objective.memory_budget``, 1 GiB).  Its ``steps`` are the fixed-step
    loss's (None for the adaptive loss, bounded by ``max_steps``)."""
    res = fj.resources
    N, n, f = int(np.prod(cfg.mesh)), 3, 8
    B = max(cfg.batch, cfg.val_batch)
    if cfg.robust:
        comm, _, noise = cfg.setting()
        T = fj.orbit_period(fj.N0) if cfg.horizon is None else float(cfg.horizon)
        plan = res.fixed_step_plan(comm, T, 2, cfg.dt, noise)
        one = res.estimate_fixed_step(N, n, plan, comm, noise, edges=len(cfg.mesh) * N, save=False, gradient=True)
        return one.batched(B, "`batch`")
    state = (2 * N * n + 1) * f
    est = res.Estimate()
    est.add("network", res.NETWORK_BYTES_PER_AGENT * N, "`net`")
    est.add("batch state", B * res.STATE_COPIES * state, "`batch`")
    est.add("batch checkpoints", min(2**30, cfg.batch * min(1024, cfg.max_steps) * 8 * state), "`batch`")
    return est


def _expected_losses(cfg: TuneConfig, start: fj.Gains, final: fj.Gains, horizon: float) -> dict:
    """The start and returned gains' expected loss against the best identical gains' (closed forms).

    ``best`` is None (and ``best_note`` says why) when `best_identical_gains` finds no optimum: its
    least expected loss is at infeasible gains (the best feasible ones lie on the boundary, which it
    does not search) or its search did not converge.  Those are the ValueErrors it can raise here
    (the horizon and rho were checked by `expected_loss` above); the run's result is then reported
    without the comparison rather than lost."""
    from ._expected import best_identical_gains, expected_loss

    kw = dict(horizon=horizon, rho=cfg.rho, model=cfg.model)
    out = dict(start=expected_loss(start, **kw), final=expected_loss(final, **kw))
    try:
        out["best"] = best_identical_gains(margin_floor=cfg.margin_floor, **kw).loss
    except ValueError as exc:
        out.update(best=None, best_note=str(exc))
    return out


def _problem(cfg: TuneConfig) -> Problem:
    """A cached Problem per configuration, so repeated or resumed runs in one
    process reuse the compiled loss and gradient."""
    key = dataclasses.replace(cfg, command="", tol=0.0, window=1)  # the stop test builds nothing
    if key not in _PROBLEMS:
        if len(_PROBLEMS) >= 4:
            _PROBLEMS.pop(next(iter(_PROBLEMS)))
        _PROBLEMS[key] = Problem(cfg)
    return _PROBLEMS[key]


# -- checkpoints ----------------------------------------------------------------------
def _save_checkpoint(path, state: TunerState, extra: dict):
    extra = dict(extra)
    leaves = jax.tree_util.tree_leaves(state)
    arrays = {f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["best_theta"] = np.asarray(extra.pop("best_theta"))
    arrays["extra"] = np.frombuffer(json.dumps(extra).encode(), dtype=np.uint8)
    tmp = path + ".tmp.npz"
    with fj.resources.writing():  # an interrupt waits for the checkpoint to be complete
        np.savez(tmp, **arrays)
        os.replace(tmp, path)


def _load_checkpoint(path, template: TunerState):
    data = np.load(path)
    treedef = jax.tree_util.tree_structure(template)
    n = treedef.num_leaves
    leaves = [jnp.asarray(data[f"leaf_{i}"]) for i in range(n)]
    state = jax.tree_util.tree_unflatten(treedef, leaves)
    extra = json.loads(bytes(data["extra"]).decode())
    extra["best_theta"] = np.asarray(data["best_theta"])
    return state, extra


def _write_history(path, rows):
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=HISTORY_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in HISTORY_FIELDS})
    os.replace(tmp, path)


def converged(history: list, window: int, tol: float, full_steps: bool = True) -> bool:
    """The stop criterion on the run's history (rows as `tune` records them, step 0 first).

    Converged when the last ``window`` steps were all accepted and the training loss fell by at
    most ``tol`` relative over them: ``L[k - window] - L[k] <= tol * |L[k]|``.  A rise counts as
    no fall.  With ``full_steps`` (Adam) the steps must also have been taken at their full
    length (no guard shrank one, so the constraints are not what holds the loss): Adam's
    constant steps keep the gradient from vanishing (at the default run's plateau its norm stays
    at about 0.3 of the first), so the test is on the loss.  L-BFGS's line search shortens steps
    as a matter of course, so it is run with ``full_steps=False``.
    """
    if len(history) < window + 1:
        return False
    last = history[-window:]
    if not all(int(r["accepted"]) == 1 and (not full_steps or int(r["shrinks"]) == 0) for r in last):
        return False
    before, now = float(history[-window - 1]["loss"]), float(history[-1]["loss"])
    return before - now <= tol * abs(now)


def stalled(history: list) -> bool:
    """L-BFGS refused two steps in a row: after the first its memory restarted, so the second
    was steepest descent, and no feasible step along it lowered the loss."""
    return len(history) >= 3 and not any(int(r["accepted"]) for r in history[-2:])


def _stop(cfg: TuneConfig, history: list) -> str | None:
    """Why the run stops after ``history`` (None: it goes on)."""
    if converged(history, cfg.window, cfg.tol, full_steps=cfg.method == "adam"):
        return "converged"
    if cfg.method == "lbfgs" and stalled(history):
        return "stalled"
    if int(history[-1]["step"]) >= cfg.steps:
        return "step limit"
    return None


# -- the run ----------------------------------------------------------------------------
def tune(
    cfg: TuneConfig,
    out_dir: str | None = None,
    resume: bool = False,
    start_gains: fj.Gains | None = None,
    progress: Callable | None = None,
    stop_after: int | None = None,
    memory_limit=None,
    max_steps: int | None = None,
) -> TuneResult:
    """Run the guarded optimiser; returns the best feasible iterate by validation loss.

    Args:
        cfg: the run's configuration.
        out_dir: where the checkpoint (every step), history.csv and config.json go (process 0 writes).
        resume: continue from ``out_dir``'s checkpoint (same config).
        start_gains: starting gains (default the paper's).
        progress: ``progress(step, total, row)``, called after every step.
        stop_after: stop (as if interrupted) after this many steps of this call.
        memory_limit: the memory the run may take (GiB or a size; default the memory available).
        max_steps: step budget of a fixed-step (robust) loss (default 1000000).

    The run takes at most ``cfg.steps`` steps and stops earlier once `converged` (``cfg.window``,
    ``cfg.tol``) or, with L-BFGS, `stalled`; ``TuneResult.stopped`` says which.  The run is sized
    first (`estimate`): one that cannot fit or finish raises ``ValueError``.
    """
    fj.resources.check(estimate(cfg), memory_limit, max_steps)
    prob = _problem(cfg) if start_gains is None else Problem(cfg, start_gains)
    ckpt = os.path.join(out_dir, "checkpoint.npz") if out_dir else None
    writes = ckpt is not None and fj.distributed.is_main()  # in a run of several processes, process 0 writes
    if resume:
        if not (ckpt and os.path.exists(ckpt)):
            raise ValueError(f"--resume: no checkpoint in {out_dir!r}")
        state, extra = _load_checkpoint(ckpt, prob.tuner.template(prob.theta0()))
        history = extra["history"]
        best = (extra["best_val"], extra["best_step"], jnp.asarray(extra["best_theta"]))
        loss_initial = extra["loss_initial"]
        c_n_start = None
    else:
        theta0 = prob.theta0()
        state = prob.tuner.init(theta0)  # raises a clear error on an infeasible start
        loss_initial, c_n_start = prob.validation(theta0)  # the start's c_N is reported at the end
        feas = check_feasible(prob.gains_of(theta0), cfg.margin_floor, link=prob.link)
        history = [
            dict(
                step=0,
                loss=float(state.loss),
                accepted=1,
                shrinks=0,
                margin=feas.margin,
                abscissa=feas.abscissa,
                eps=feas.eps,
                val_loss=loss_initial,
                step_time=0.0,
            )
        ]
        best = (loss_initial, 0, theta0)
    done_here = 0
    interrupted = False
    while _stop(cfg, history) is None:
        if stop_after is not None and done_here >= stop_after:
            interrupted = True
            break
        t0 = time.perf_counter()
        state, info = prob.tuner.update(state)
        k = int(state.step)
        val = ""
        if info.accepted and k % cfg.val_every == 0:
            val = prob.validation_loss(state.theta)
            if val < best[0]:
                best = (val, k, state.theta)
        row = dict(
            step=k,
            loss=info.loss,
            accepted=int(info.accepted),
            shrinks=info.shrinks,
            margin=info.feasibility.margin,
            abscissa=info.feasibility.abscissa,
            eps=info.feasibility.eps,
            val_loss=val,
            step_time=time.perf_counter() - t0,
        )
        history.append(row)
        done_here += 1
        if writes:
            _save_checkpoint(
                ckpt,
                state,
                dict(
                    history=history,
                    best_val=best[0],
                    best_step=best[1],
                    best_theta=np.asarray(best[2]),
                    loss_initial=loss_initial,
                ),
            )
            _write_history(os.path.join(out_dir, "history.csv"), history)
        if progress:
            progress(k, cfg.steps, row)
    stopped = "interrupted" if interrupted else _stop(cfg, history)
    prob.release()
    # The final iterate is always validated (it may be the best).
    if not interrupted and history[-1]["val_loss"] == "" and history[-1]["accepted"]:
        val = prob.validation_loss(state.theta)
        history[-1]["val_loss"] = val
        if val < best[0]:
            best = (val, int(state.step), state.theta)
    best_val, best_step, best_theta = best
    gains = prob.gains_of(best_theta)
    extra = {}
    if not cfg.robust and cfg.gains_kind == "shared" and cfg.truth in (None, cfg.model):
        extra["expected"] = _expected_losses(cfg, prob.gains_of(prob.theta0()), gains, prob.t_final)
    if cfg.robust:
        extra.update(
            c_n_start=prob.validation_amplification(prob.theta0()) if c_n_start is None else c_n_start,
            c_n_final=prob.validation_amplification(best_theta),
        )
    return TuneResult(
        gains=gains,
        theta=np.asarray(best_theta),
        best_step=int(best_step),
        loss_initial=float(loss_initial),
        loss_final=float(best_val),
        feasibility=check_feasible(gains, cfg.margin_floor, link=prob.link),
        history=history,
        scenario=prob.scenario,
        config=cfg,
        stopped=stopped,
        steps_run=int(state.step),
        barrier_weight=prob.barrier_weight,
        **extra,
    )
