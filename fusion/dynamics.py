"""The pivot dynamics prior: one casadi definition of the falling object, giving the discrete
60 Hz step, its Jacobian (for the EKF and the factors) and forward simulation (for the controller).

State x = [α, ω] (rad, rad/s), optionally augmented with the object's unknown gains
[κ, β]: gravity gain κ ≈ m·g·r_c/I (rad/s²) and friction gain β (rad/s² per newton of grip).
Inputs u = [N, φ0]: the measured grip force (the tactile gfZ of both pads, averaged, N) and the
initial tilt of the long axis below horizontal, known from the arm (rad).

    α̇ = ω,   ω̇ = κ·cos(φ0 + α) − d·N·(β + γ·(1 − exp(−d·ω/ω_c))) − c·ω
    (κ, β constant: random walks when augmented)

Friction is a deceleration proportional to the grip force against the direction of motion d
(the sign of ω; at rest, the side gravity pulls to): a constant part β·N, which holds the object
still while |κ·cos φ| < β·N (stiction) and brakes it while sliding, and a part that strengthens
with the sliding speed and saturates (γ, ω_c), as pad rubber does. Not the true stick-slip law,
but the few constants a least-squares fit can find. One sample is integrated by casadi's
fixed-step RK4 (``simpleRK``) with d held at its value at the sample's start; then ω is kept from
crossing zero and α from turning back against d, since friction can stop the object but not push
it back (``friction_stops``; off only for the linear reference model in tests).

``swings``: d follows the motion, so an object that falls past the vertical (cos φ < 0) slows,
stops, and swings back when gravity beats static friction, as the simulator's fast Rotate-To-Stop
falls do, by tens of degrees. Without it d = +1: the object only falls (ω ≥ 0), the model of
checkpoints fitted before it. The constants (and ``swings``) come from :func:`identify` on labelled
training trials, not from code.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from fusion.casadi_calls import BufferedCall, compiled
from fusion.data.channels import global_index
from fusion.data.sequences import TrialSequence
from fusion.data.timing import DT_S
from fusion.data.trial import Trial

RK_STEPS = 2  # RK4 sub-steps per 60 Hz sample
REGULARISED_RK_STEPS = 4  # … of the regularised step (:func:`_regularised`)
MOVING_RAD_S = math.radians(5.0)  # identification fits samples faster than this
_GFZ = [global_index(0, "gfZ"), global_index(1, "gfZ")]
_FRICTION = [global_index(0, "friction_est"), global_index(1, "friction_est")]


def grip_force(tactile: np.ndarray) -> np.ndarray:
    """Measured per-jaw grip force (N) from tactile frames (..., 142): the two pads' gfZ, averaged."""
    return np.asarray(tactile)[..., _GFZ].mean(axis=-1)


def pad_friction_estimate(tactile: np.ndarray) -> np.ndarray:
    """The pads' friction estimates (..., 2; dimensionless), which the sensor updates only when
    incipient slip shows: a change from one frame to the next says the grip is at its limit or slipping."""
    return np.asarray(tactile)[..., _FRICTION]


@dataclasses.dataclass(frozen=True)
class PriorParams:
    """The prior's constants. Gains: mean and spread over training trials; process noise: the
    one-step prediction residual's standard deviation per sample (rad, rad/s), and the
    random-walk step of each gain when the state is augmented. ``noise_scale`` multiplies the
    α, ω process variances; the fusion fit (:func:`fusion.fused.fit`) chooses it, since one-step
    residuals understate a model error that persists over many steps."""

    kappa: float
    beta: float
    damping: float
    kappa_std: float
    beta_std: float
    sigma_alpha: float
    sigma_omega: float
    sigma_kappa_step: float
    sigma_beta_step: float
    n_trials: int = 0
    gamma: float = 0.0  # speed-strengthening friction, rad/s² per newton at saturation
    omega_c: float = 1.0  # its saturation speed, rad/s
    noise_scale: float = 1.0  # variance multiplier on the one-step residuals: model error over many steps
    friction_stops: bool = True  # friction stops the object but never pushes it back (the step's clip)
    swings: bool = False  # friction opposes the motion either way: past the vertical the object can swing back

    def to_json_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> PriorParams:
        d = dict(d)
        if "falls_only" in d:  # checkpoints fitted before ``swings``: the clip's old name
            d["friction_stops"] = d.pop("falls_only")
        return cls(**d)


def _strengthening(speed, omega_c: float):
    """The speed-strengthening friction's shape 1 − exp(−v/ω_c) at the speed v along the motion,
    zero at rest (numpy or casadi)."""
    lib = ca if isinstance(speed, (ca.SX, ca.MX)) else np
    return 1.0 - lib.exp(-lib.fmax(speed, 0.0) / omega_c)


def _direction(x, u, kappa, swings: bool):
    """The direction friction acts against at state x, input u (casadi or numpy, state on the last
    axis): +1 falling, −1 swinging back, at rest the side gravity pulls to; always +1 unless ``swings``."""
    if isinstance(x, (ca.SX, ca.MX)):
        if not swings:
            return 1.0
        return ca.if_else(x[1] > 0, 1.0, ca.if_else(x[1] < 0, -1.0, ca.sign(kappa * ca.cos(u[1] + x[0]))))
    x, u = np.asarray(x), np.asarray(u)
    if not swings:
        return np.ones(x.shape[:-1])
    gravity = np.sign(kappa * np.cos(u[..., 1] + x[..., 0]))
    return np.where(x[..., 1] > 0, 1.0, np.where(x[..., 1] < 0, -1.0, gravity))


@lru_cache(maxsize=8)
def _functions(augmented: bool, kappa: float, beta: float, damping: float, gamma: float,
               omega_c: float, friction_stops: bool, swings: bool) -> tuple[ca.Function, ...]:
    n = 4 if augmented else 2
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", 2)
    d = ca.SX.sym("d")  # the direction friction acts against, fixed over a sample
    k, b = (x[2], x[3]) if augmented else (kappa, beta)
    accel_along = (k * ca.cos(u[1] + x[0]) - d * u[0] * (b + gamma * _strengthening(d * x[1], omega_c))
                   - damping * x[1])
    rhs = ca.vertcat(x[1], accel_along, *([0, 0] if augmented else []))
    ode = ca.Function("pivot_ode", [x, ca.vertcat(u, d)], [rhs])
    accel = ca.substitute(accel_along, d, _direction(x, u, k, swings))
    # casadi's fixed-step RK4 as one SX expression: mapped over a trial it is a few µs a step
    xs, us, ds = ca.SX.sym("x", n), ca.SX.sym("u", 2), ca.SX.sym("d")
    x_along = ca.simpleRK(ode, RK_STEPS, 4)(xs, ca.vertcat(us, ds), DT_S)
    if friction_stops:  # within a sample that comes to rest, RK4 would let friction push the object back
        x_along = ca.vertcat(xs[0] + ds * ca.fmax(ds * (x_along[0] - xs[0]), 0.0), ds * ca.fmax(ds * x_along[1], 0.0),
                             x_along[2:])
    f_along = ca.jacobian(x_along, xs)
    # the step along a given direction (the smoother holds it while it iterates), and along the state's own
    jac_along = ca.Function("pivot_step_jac_along", [xs, us, ds], [x_along, f_along], ["x", "u", "d"], ["x_next", "F"])
    own = _direction(xs, us, xs[2] if augmented else kappa, swings)
    x_next, f = (ca.substitute(e, ds, own) for e in (x_along, f_along))
    step = ca.Function("pivot_step", [xs, us], [x_next], ["x", "u"], ["x_next"])
    jac = ca.Function("pivot_step_jac", [xs, us], [x_next, f], ["x", "u"], ["x_next", "F"])
    accel_jac = ca.Function("pivot_accel_jac", [x, u], [accel, ca.jacobian(accel, x)], ["x", "u"], ["accel", "H"])
    return step, jac, accel_jac, jac_along, _regularised(x, u, d, rhs)


def _regularised(x: ca.SX, u: ca.SX, d: ca.SX, rhs: ca.SX) -> ca.Function:
    """The step (and its Jacobian) of the ODE ``rhs`` in x, u with friction regularised, a smooth
    stand-in for the prior: the direction d friction acts against is tanh(ω/v) throughout the sample
    instead of the sign at its start, and nothing is clipped, so the object creeps at a speed of order
    v where friction would hold it. RK4 on ``REGULARISED_RK_STEPS`` sub-steps, stable while friction's
    slope at rest N·β/v stays below about 2.8 a sub-step: N·β up to 670 rad/s² at v = 1 rad/s."""
    v = ca.SX.sym("v")  # the regularisation's speed scale, rad/s
    ode = ca.Function("pivot_ode_regularised", [x, ca.vertcat(u, v)], [ca.substitute(rhs, d, ca.tanh(x[1] / v))])
    xs, us, vs = ca.SX.sym("x", x.numel()), ca.SX.sym("u", 2), ca.SX.sym("v")
    x_next = ca.simpleRK(ode, REGULARISED_RK_STEPS, 4)(xs, ca.vertcat(us, vs), DT_S)
    return ca.Function("pivot_step_regularised", [xs, us, vs], [x_next, ca.jacobian(x_next, xs)], ["x", "u", "v"],
                       ["x_next", "F"])


_BUFFERED: dict[tuple, BufferedCall] = {}  # this process's in-place evaluations, per thread (PivotModel._call)


class PivotModel:
    """The discrete prior for one set of constants. Build once; every call is one casadi evaluation."""

    def __init__(self, params: PriorParams, *, augmented: bool = False) -> None:
        self.params = params
        self.augmented = augmented
        self.n = 4 if augmented else 2
        self._step, self._jac, self._accel, self._jac_along, self._regularised = _functions(augmented, *(getattr(params, f) for f in (
            "kappa", "beta", "damping", "gamma", "omega_c", "friction_stops", "swings")))
        for key, function in (("step", self._step), ("step_jacobian", self._jac), ("acceleration_jacobian", self._accel)):
            self._call(key, lambda f=function: f)  # built now, not in the first frame that steps

    def _call(self, key: Any, function: Callable[[], ca.Function]) -> BufferedCall:
        """``function()`` as a :class:`BufferedCall`, built once per thread, constants and ``key``
        (about 0.4 ms: a fixed-lag window that grows by a step each frame would pay it every frame)."""
        full_key = (threading.get_ident(), self.params, self.augmented, key)
        if full_key not in _BUFFERED:
            _BUFFERED[full_key] = BufferedCall(function())
        return _BUFFERED[full_key]

    def initial_state(self) -> np.ndarray:
        """At rest at α = 0 (the trial's start), with the prior gains when augmented."""
        x = np.zeros(self.n)
        if self.augmented:
            x[2:] = self.params.kappa, self.params.beta
        return x

    def initial_covariance(self, *, alpha_var: float = 1e-6, omega_var: float = 1e-6) -> np.ndarray:
        p = [alpha_var, omega_var]
        if self.augmented:
            p += [self.params.kappa_std**2, self.params.beta_std**2]
        return np.diag(p)

    def direction(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The direction friction acts against (...,: ±1) at states x (..., n) and inputs u (..., 2):
        the sign of ω, at rest the side gravity pulls to; +1 unless the prior ``swings``."""
        return _direction(x := np.asarray(x, dtype=float), u, x[..., 2] if self.augmented else self.params.kappa,
                          self.params.swings)

    def process_noise(self) -> np.ndarray:
        """Q per sample."""
        p = self.params
        q = [p.noise_scale * p.sigma_alpha**2, p.noise_scale * p.sigma_omega**2]
        if self.augmented:
            q += [p.sigma_kappa_step**2, p.sigma_beta_step**2]
        return np.diag(q)

    def step(self, x: np.ndarray, u: Sequence[float]) -> np.ndarray:
        """x_{k+1} from x_k and u_k = [N, φ0]."""
        return self._call("step", lambda: self._step)(x, u)[0].ravel()

    def step_jacobian(self, x: np.ndarray, u: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """(x_{k+1}, ∂x_{k+1}/∂x_k)."""
        x_next, f = self._call("step_jacobian", lambda: self._jac)(x, u)
        return x_next.ravel(), f

    def acceleration_jacobian(self, x: np.ndarray, u: Sequence[float]) -> tuple[float, np.ndarray]:
        """(ω̇, ∂ω̇/∂x) of the continuous model at x, u: how a measured acceleration informs the state."""
        a, h = self._call("acceleration_jacobian", lambda: self._accel)(x, u)
        return float(a[0, 0]), h.ravel()

    def simulate_each(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """One step from each of many states (T, n) with its input (T, 2), in one casadi call."""
        t = len(states)
        return self._call(("step_each", t), lambda: self._step.map(t))(np.asarray(states, float).T,
                                                                       np.asarray(inputs, float).T)[0].T

    def step_jacobian_each(self, states: np.ndarray, inputs: np.ndarray,
                           directions: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(x_{k+1} (T, n), ∂x_{k+1}/∂x_k (T, n, n)) from each of many states (T, n) with its input
        (T, 2), in one casadi call; friction against ``directions`` (T,: ±1, what the smoother holds)
        where given, else against each state's own (:meth:`direction`)."""
        if directions is None:
            return self._jacobian_each(("step_jacobian", False), self._jac, states, inputs)
        return self._jacobian_each(("step_jacobian", True), self._jac_along, states, inputs,
                                   np.asarray(directions, float)[None, :])

    def regularised_step_jacobian_each(self, states: np.ndarray, inputs: np.ndarray,
                                       speed_scale_rad_s: float) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`step_jacobian_each`, on the step with friction regularised at the speed scale v
        (:func:`_regularised`): smooth in the state, the smoother's way to a start that does not
        depend on its own."""
        return self._jacobian_each(("regularised",), self._regularised, states, inputs,
                                   np.array([speed_scale_rad_s]))

    def _jacobian_each(self, key: tuple, function: ca.Function, states: np.ndarray, inputs: np.ndarray,
                       *extra: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A step ``function`` (x, u, *extra) → (x_{k+1}, F) mapped over T states (T, n) and inputs
        (T, 2), ``extra`` one column per state or one for all; compiled, as the smoother's hot path."""
        t = len(states)
        jac = compiled((self.params, self.augmented, *key), lambda: function)
        x_next, f = self._call((*key, "each", t), lambda: jac.map(t))(np.asarray(states, float).T,
                                                                     np.asarray(inputs, float).T, *extra)
        return x_next.T, f.reshape(self.n, t, self.n).transpose(1, 0, 2)

    def simulate_final(self, x0s: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """The state (m, n) after all of ``inputs`` from each of m starts (m, n), in one casadi call
        (the controller's sigma points through the close pipeline). ``inputs``: (T, 2), the same
        for every start, or (m, T, 2), one sequence per start."""
        x0s, inputs = np.asarray(x0s, dtype=float), np.asarray(inputs, dtype=float)
        key = (inputs.shape[-2], len(x0s))
        # fold: only the last state; map: every start with its own inputs
        final = self._call(("final", *key), lambda: compiled((self.params, self.augmented, *key),
                                                              lambda: self._step.fold(key[0]).map(key[1])))
        per_start = np.broadcast_to(inputs, (len(x0s), *inputs.shape[-2:]))
        return final(x0s.T, per_start.transpose(2, 0, 1).reshape(2, -1))[0].T

    def simulate(self, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """States (T, n) after each of T steps driven by ``inputs`` (T, 2), in one casadi call.

        Only the prior's own clip applies (no measurement, no other constraint): what the
        controller's forward prediction uses.
        """
        inputs = np.asarray(inputs, dtype=float)
        out = self._step.mapaccum("pivot_sim", len(inputs))(x0, inputs.T)
        return np.asarray(out).T


@dataclasses.dataclass(frozen=True)
class PivotRecord:
    """What identification needs of one labelled trial: labels (rad, rad/s, relative to the
    start), the measured grip force (N) and the initial tilt (rad)."""

    alpha_rad: np.ndarray
    omega_rad_s: np.ndarray
    normal_n: np.ndarray
    phi0_rad: float

    @classmethod
    def from_trial(cls, trial: Trial) -> PivotRecord:
        if trial.meta.phi0_deg is None:
            raise ValueError(f"trial of {trial.meta.object_name!r} has no phi0_deg in its metadata; "
                             "the prior needs the initial tilt (from the arm, or the simulator)")
        alpha, omega = trial.relative_labels()
        return cls(alpha_rad=np.radians(alpha), omega_rad_s=np.radians(omega), normal_n=grip_force(trial.tactile),
                   phi0_rad=math.radians(trial.meta.phi0_deg))

    @classmethod
    def from_sequence(cls, seq: TrialSequence) -> PivotRecord:
        """A loaded sequence (labels already relative, in degrees) as identification sees it."""
        if seq.phi0_rad is None:
            raise ValueError(f"trial {seq.name} has no initial tilt φ0; the dynamics prior cannot use it")
        return cls(alpha_rad=np.radians(seq.alpha_deg), omega_rad_s=np.radians(seq.omega_deg_s),
                   normal_n=grip_force(seq.frames.astype(np.float64)), phi0_rad=seq.phi0_rad)

    @property
    def inputs(self) -> np.ndarray:
        """(T, 2) prior inputs [N, φ0]."""
        return np.stack([self.normal_n, np.full(len(self.normal_n), self.phi0_rad)], axis=1)


OMEGA_C_GRID_RAD_S = (0.5, 1.0, 2.0, 4.0, 8.0)  # candidate saturation speeds of the strengthening


def identify(records: Sequence[PivotRecord]) -> PriorParams:
    """Fit the prior's constants to labelled trials by least squares.

    Per trial, while the object slides one way,
    (ω_{k+1} − ω_k)/dt ≈ κ·cos(φ0 + α) − d·N·(β + γ·s(d·ω)) − c·ω at the step's midpoint (d the direction, s the strengthening shape) gives κ, β, γ, c; the prior
    (which ``swings``: friction opposes the motion both ways) takes their
    medians and the gains' spread. ω_c is the candidate of ``OMEGA_C_GRID_RAD_S`` whose median
    model predicts the labels' next step best. Process noise: the spread of that model's
    one-step residuals against the labels; the gains' random walk: their spread over a typical
    trial's length.
    """
    candidates = [_fit_for(records, omega_c) for omega_c in OMEGA_C_GRID_RAD_S]
    draft, res = min(candidates, key=lambda c: float(np.mean(c[1][:, 1] ** 2)))
    steps = math.sqrt(float(np.median([len(r.alpha_rad) for r in records])))
    return dataclasses.replace(
        draft, sigma_alpha=float(res[:, 0].std()), sigma_omega=float(res[:, 1].std()),
        sigma_kappa_step=draft.kappa_std / steps, sigma_beta_step=draft.beta_std / steps)


def _fit_for(records: Sequence[PivotRecord], omega_c: float) -> tuple[PriorParams, np.ndarray]:
    """The median per-trial fit for one saturation speed, and its one-step residuals (T, 2)."""
    fits = []
    for rec in records:
        # Forward differences against midpoint values, while the object slides one way (|ω| above
        # MOVING_RAD_S at both ends, the same sign).
        w, a = rec.omega_rad_s, rec.alpha_rad
        moving = (np.abs(w[:-1]) > MOVING_RAD_S) & (np.abs(w[1:]) > MOVING_RAD_S) & (w[:-1] * w[1:] > 0)
        if moving.sum() < 10:
            continue
        accel = np.diff(w)[moving] / DT_S
        a_mid, w_mid = (0.5 * (v[:-1] + v[1:])[moving] for v in (a, w))
        along = np.sign(w_mid) * rec.normal_n[:-1][moving]
        design = np.stack([np.cos(rec.phi0_rad + a_mid), -along, -along * _strengthening(np.abs(w_mid), omega_c),
                           -w_mid], axis=1)
        fits.append(np.linalg.lstsq(design, accel, rcond=None)[0])
    if len(fits) < 3:
        raise ValueError(f"identification needs at least 3 trials in which the object moves, got {len(fits)}")
    fits = np.array(fits)
    kappa, beta, gamma, damping = np.median(fits, axis=0)
    draft = PriorParams(kappa=float(kappa), beta=float(beta), damping=float(max(damping, 0.0)),
                        kappa_std=float(fits[:, 0].std()), beta_std=float(fits[:, 1].std()),
                        sigma_alpha=0.0, sigma_omega=0.0, sigma_kappa_step=0.0, sigma_beta_step=0.0,
                        n_trials=len(fits), gamma=float(max(gamma, 0.0)), omega_c=omega_c, swings=True)
    model = PivotModel(draft)
    residuals = []
    for rec in records:
        x = np.stack([rec.alpha_rad, rec.omega_rad_s], axis=1)
        predicted = model.simulate_each(x[:-1], rec.inputs[:-1])
        residuals.append(x[1:] - predicted)
    return draft, np.concatenate(residuals)
