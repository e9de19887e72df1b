"""A PapillArray-like tactile model: the 142 channels from the contact's physical state.

Per pad, 9 pillars on a 3×3 grid. Normal load: each pillar is a spring (``PILLAR_KZ`` N/mm)
pressed against the object surface, whose local gap differs per pillar (a box face is flat up to
small irregularities and a tilt; a cylinder curves away from its middle column, so the side
pillars only touch under a firm grip). Tangential load: the translational load shared by normal
force, plus the torsional field the transmitted torque needs — tangential to circles about the
contact centre, elastic (∝ r) while stuck, saturating at the friction limit (∝ fZ) as slip sets in,
with stick-slip chatter that grows with ω and a locked-in residue after a slip that relaxes
slowly (internal stress: it carries no net torque, so an object at rest carries its gravity
torque). Sensor noise: white per channel, per-trial tare bias, slow drift, repeated frames.

Sensor frames: x, y in the pad plane, z the normal into the object. Sensor 1 faces sensor 0, so its
x axis is mirrored. Forces N, displacements mm, torques N·mm.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
from scipy.signal import lfilter

from fusion.data.channels import (
    GLOBAL_FIELDS,
    N_CHANNELS,
    N_PILLARS,
    N_SENSORS,
    PER_SENSOR,
    PILLAR_FIELDS,
    global_index,
    pillar_index,
)
from fusion.data.timing import DT_S
from fusion.sim.gripper import PressModel
from fusion.sim.objects import ObjectSpec, Shape

_G = {f: i for i, f in enumerate(GLOBAL_FIELDS)}  # a sensor's global fields by name
_P = {f: i for i, f in enumerate(PILLAR_FIELDS)}  # a pillar's fields by name

PITCH_MM = 4.5
PRESS_TABLE_POINTS = 400
PRESS_TABLE_SOLID_MM = 2.0  # how far past the pillars' travel the press table reaches
_ROW, _COL = np.divmod(np.arange(N_PILLARS), 3)
PILLAR_XY_MM = np.stack([(_COL - 1) * PITCH_MM, (_ROW - 1) * PITCH_MM], axis=1)  # (9, 2) sensor 0
PILLAR_R_MM = np.hypot(PILLAR_XY_MM[:, 0], PILLAR_XY_MM[:, 1])
_TANGENT = np.divide(
    np.stack([-PILLAR_XY_MM[:, 1], PILLAR_XY_MM[:, 0]], axis=1),
    PILLAR_R_MM[:, None],
    out=np.zeros((N_PILLARS, 2)),
    where=PILLAR_R_MM[:, None] > 0,
)  # unit vectors of counter-clockwise rotation about the contact centre


_PILLARS = [(s, p) for s in range(N_SENSORS) for p in range(N_PILLARS)]
_CONTACT_COLUMNS = np.array([pillar_index(s, p, "in_contact") for s, p in _PILLARS])
_FZ_COLUMNS = np.array([pillar_index(s, p, "fZ") for s, p in _PILLARS])


@dataclasses.dataclass(frozen=True)
class TactileConfig:
    """Pillar mechanics, contact thresholds and noise levels (per-field scales in ``noise_scale``)."""

    pillar_kz_n_per_mm: float = 0.35
    pillar_kt_n_per_mm: float = 0.25
    pillar_travel_mm: float = 3.0  # tangential
    pillar_z_travel_mm: float = 6.0  # normal: beyond it a pillar is solid
    pillar_solid_kz_n_per_mm: float = 20.0
    contact_threshold_n: float = 0.08
    surface_rough_mm: float = 0.10
    textured_rough_mm: float = 0.20
    regrasp_rough_mm: float = 0.03
    tilt_mm_per_mm: float = 0.01
    share_jitter: float = 0.04
    incipient_from: float = 0.6  # |τ|/capacity where the outer pillars start to saturate
    chatter_gain: float = 0.3
    chatter_omega_rad_s: float = 4.0
    chatter_pole: float = 0.6
    residue_relax_s: float = 2.0
    # the residue is internal stress that carries no net torque, so that at rest the pads' net torque is gravity's
    # (False; the pillars still show it), or adds to it (True: a net torque statics does not allow)
    residue_carries_torque: bool = False
    friction_lag_s: float = 0.25
    friction_noise: float = 0.08
    grip_safety_factor: float = 1.3
    white: float = 1.0
    tare: float = 2.5
    drift_per_sqrt_s: float = 0.7
    repeat_prob: float = 0.01
    noise_scale: tuple[tuple[str, float], ...] = (
        ("dX", 0.01), ("dY", 0.01), ("dZ", 0.01), ("fX", 0.015), ("fY", 0.015), ("fZ", 0.02),
        ("gfX", 0.03), ("gfY", 0.03), ("gfZ", 0.04), ("gtX", 0.3), ("gtY", 0.3), ("gtZ", 0.3),
        ("target_grip_force", 0.1),
    )


class Contact:
    """One pad's footprint on the object: per-pillar surface gaps (mm) and the load they share.

    The gaps are the object's own surface (fixed per object and face: a warped carton, a moulding
    seam), a little regrasp variation, and a per-trial tilt of the face against the pad.
    """

    def __init__(self, obj: ObjectSpec, config: TactileConfig, rng: np.random.Generator, *, mirrored: bool) -> None:
        x = PILLAR_XY_MM[:, 0] * (-1.0 if mirrored else 1.0)
        rough = config.textured_rough_mm if obj.textured else config.surface_rough_mm
        face = np.random.default_rng([zlib.crc32(obj.name.encode()), int(mirrored)])
        gaps = rough * face.standard_normal(N_PILLARS) + config.regrasp_rough_mm * rng.standard_normal(N_PILLARS)
        gaps += config.tilt_mm_per_mm * (rng.standard_normal() * x + rng.standard_normal() * PILLAR_XY_MM[:, 1])
        if obj.shape is Shape.CYLINDER:  # the surface curves away from the middle column
            gaps += x**2 / (2.0 * obj.radius_mm)
        self.gaps_mm = gaps - gaps.min()
        self.kz = config.pillar_kz_n_per_mm

    def pillar_forces(self, normal_n: np.ndarray) -> np.ndarray:
        """Normal force per pillar (n, 9) for per-jaw loads ``normal_n`` (n,): springs over gaps."""
        g = np.sort(self.gaps_mm)
        k = np.arange(1, N_PILLARS + 1)
        # With the k lowest-gap pillars touching: depth = (N/kz + Σ g_j)/k, valid if it lies in [g_k, g_k+1).
        depth = (np.asarray(normal_n)[:, None] / self.kz + np.cumsum(g)[None, :]) / k[None, :]
        upper = np.append(g[1:], np.inf)
        valid = (depth >= g[None, :]) & (depth < upper[None, :])
        chosen = np.where(valid.any(axis=1), np.argmax(valid, axis=1), 0)
        d = depth[np.arange(len(depth)), chosen]
        forces = self.kz * np.clip(d[:, None] - self.gaps_mm[None, :], 0.0, None)
        return np.where(np.asarray(normal_n)[:, None] > 0, forces, 0.0)

    def friction_radius_mm(self, normal_n: float) -> float:
        """Effective friction radius Σ fZ·r / Σ fZ at a load (mm)."""
        f = self.pillar_forces(np.array([normal_n]))[0]
        return float(f @ PILLAR_R_MM / f.sum())

    def pad_force(self, depth_mm: np.ndarray, config: TactileConfig) -> np.ndarray:
        """The pad's load (N) when the object is ``depth_mm`` (k,) into it: every touching pillar a
        spring until it bottoms out, solid beyond."""
        into = np.asarray(depth_mm)[:, None] - self.gaps_mm[None, :]
        travel = config.pillar_z_travel_mm
        soft = self.kz * np.clip(into, 0.0, travel).sum(axis=1)
        return soft + config.pillar_solid_kz_n_per_mm * np.clip(into - travel, 0.0, None).sum(axis=1)


@dataclasses.dataclass(frozen=True)
class ContactRecord:
    """The physical contact state per 60 Hz frame (all arrays (n,) unless noted).

    normal_n: per-jaw grip force, N; torque_nm: friction torque the pads carry together (N·m,
    positive resisting the fall); load_n (n, 2): force the object puts on the pads together, in
    sensor-0 coordinates, N; omega_rad_s; slipping; capacity_ratio: |τ| over static capacity.
    """

    normal_n: np.ndarray
    torque_nm: np.ndarray
    load_n: np.ndarray
    omega_rad_s: np.ndarray
    slipping: np.ndarray
    capacity_ratio: np.ndarray


class TactileSensorModel:
    """Both pads of one trial, with that trial's tare, drift and chatter realisations."""

    def __init__(self, obj: ObjectSpec, config: TactileConfig, rng: np.random.Generator) -> None:
        self.obj = obj
        self.config = config
        self.rng = rng
        self.contacts = [Contact(obj, config, rng, mirrored=s == 1) for s in range(N_SENSORS)]
        share = 0.5 + config.share_jitter * rng.standard_normal()
        self.shares = (share, 1.0 - share)
        lookup = dict(config.noise_scale)
        scale = np.zeros(N_CHANNELS)
        for s in range(N_SENSORS):
            for f in GLOBAL_FIELDS:
                scale[global_index(s, f)] = lookup.get(f, 0.0)
            for p in range(N_PILLARS):
                for f in PILLAR_FIELDS:
                    scale[pillar_index(s, p, f)] = lookup.get(f, 0.0)
        self.noise_scale = scale  # per-channel noise unit
        self.tare = config.tare * scale * rng.standard_normal(N_CHANNELS)  # this trial's zero offset

    def friction_radius_m(self, normal_n: float) -> float:
        """Mean friction radius of the two pads at a grip force, m (what the physics uses)."""
        return float(np.mean([c.friction_radius_mm(normal_n) for c in self.contacts])) / 1000.0

    def press_model(self) -> PressModel:
        """Grip force against jaw squeeze: the two pads and the object in series (squeeze = both
        pads' depth at that force + force / the object's stiffness)."""
        cfg = self.config
        depth = np.linspace(0.0, cfg.pillar_z_travel_mm + PRESS_TABLE_SOLID_MM, PRESS_TABLE_POINTS)
        loads = [c.pad_force(depth, cfg) for c in self.contacts]
        force = np.linspace(0.0, min(n[-1] for n in loads), PRESS_TABLE_POINTS)
        squeeze = sum(np.interp(force, n, depth) for n in loads) + force / self.obj.stiffness
        return PressModel(squeeze_mm=squeeze, force_n=force)

    def frames(self, rec: ContactRecord) -> np.ndarray:
        """The (n, 142) tactile frames for a trial's contact record, noise included."""
        return self.stream().push(rec)

    def stream(self) -> TactileStream:
        """A causal frame generator for this trial: push contact records as they happen."""
        return TactileStream(self)


class TactileStream:
    """The sensor model one chunk of frames at a time, for the closed loop, where the contact
    depends on what the controller did with the frames before.

    Every stateful part (chatter filter, slip residue, friction estimate, drift, repeated frames)
    carries its state across chunks, and every noise source draws from its own generator, so
    pushing a record frame by frame gives the frames of one push of the whole record (to the
    last bit but BLAS rounding).
    """

    def __init__(self, model: TactileSensorModel) -> None:
        self.model = model
        cfg = model.config
        self._chatter_rng = model.rng.spawn(N_SENSORS)
        self._friction_rng = model.rng.spawn(N_SENSORS)
        self._white_rng, self._drift_rng, self._repeat_rng = model.rng.spawn(3)
        self._chatter_state = [np.zeros((1, N_PILLARS)) for _ in range(N_SENSORS)]
        self._chatter_filter = ([1.0], [1.0, -cfg.chatter_pole])
        self._locked = [np.zeros(N_PILLARS) for _ in range(N_SENSORS)]
        self._last_slipping = False
        self._last_magnitude = [np.zeros(N_PILLARS) for _ in range(N_SENSORS)]
        self._friction = [0.0] * N_SENSORS
        self._drift = np.zeros(N_CHANNELS)
        self._last_frame: np.ndarray | None = None

    def push(self, rec: ContactRecord) -> np.ndarray:
        """The (n, 142) frames of the next n samples of contact."""
        cfg = self.model.config
        n = len(rec.normal_n)
        out = np.zeros((n, N_CHANNELS))
        chatter_amp = cfg.chatter_gain * np.minimum(np.abs(rec.omega_rad_s) / cfg.chatter_omega_rad_s, 1.5)
        chatter_amp = np.where(rec.slipping, chatter_amp, 0.0)
        blend = np.where(
            rec.slipping, 1.0,
            np.clip((rec.capacity_ratio - cfg.incipient_from) / (1.0 - cfg.incipient_from), 0.0, 1.0),
        )
        for s, (contact, share) in enumerate(zip(self.model.contacts, self.model.shares)):
            out[:, s * PER_SENSOR:(s + 1) * PER_SENSOR] = self._pad(s, contact, share, rec, blend, chatter_amp)
        self._last_slipping = bool(rec.slipping[-1]) if n else self._last_slipping
        out += self._noise(n)
        out[:, _CONTACT_COLUMNS] = out[:, _FZ_COLUMNS] > cfg.contact_threshold_n
        return self._repeat_frames(out)

    def _pad(self, s: int, contact: Contact, share: float, rec: ContactRecord, blend: np.ndarray,
             chatter_amp: np.ndarray) -> np.ndarray:
        cfg = self.model.config
        mirrored = s == 1
        n = len(rec.normal_n)
        fz = contact.pillar_forces(rec.normal_n)  # (n, 9)
        total = fz.sum(axis=1, keepdims=True)
        w = np.divide(fz, total, out=np.zeros_like(fz), where=total > 0)
        r = PILLAR_R_MM
        stiffness = (w * r**2).sum(axis=1)  # of the elastic field ∝ w·r: its torque per unit of it
        elastic = w * r / np.maximum(stiffness, 1e-12)[:, None]
        saturated = w / np.maximum((w * r).sum(axis=1, keepdims=True), 1e-12)
        weight = (1.0 - blend[:, None]) * elastic + blend[:, None] * saturated  # (n, 9), 1/mm
        chatter, self._chatter_state[s] = lfilter(*self._chatter_filter, self._chatter_rng[s].standard_normal((n, N_PILLARS)),
                                                  axis=0, zi=self._chatter_state[s])
        chatter *= np.sqrt(1.0 - cfg.chatter_pole**2) * chatter_amp[:, None]
        torsion = share * rec.torque_nm * 1000.0  # N·mm carried by this pad
        magnitude = torsion[:, None] * weight * (1.0 + chatter)
        residue = self._residue(s, magnitude, rec.slipping)
        if not cfg.residue_carries_torque:  # less the elastic field (∝ w·r) that carries its torque
            share_of_torque = np.divide(residue @ r, stiffness, out=np.zeros(n), where=stiffness > 0)
            residue -= share_of_torque[:, None] * w * r
        magnitude += residue
        tangential = magnitude[:, :, None] * _TANGENT[None, :, :]  # (n, 9, 2), sensor-0 frame
        tangential += share * rec.load_n[:, None, :] * w[:, :, None]
        if mirrored:  # sensor 1 faces the other way: its x axis (and so its torque sign) flips
            tangential[:, :, 0] *= -1.0
        xy = PILLAR_XY_MM * np.array([-1.0 if mirrored else 1.0, 1.0])
        travel = cfg.pillar_travel_mm
        pillar = np.zeros((n, N_PILLARS, len(PILLAR_FIELDS)))
        pillar[:, :, [_P["dX"], _P["dY"]]] = np.clip(tangential / cfg.pillar_kt_n_per_mm, -travel, travel)
        pillar[:, :, _P["dZ"]] = fz / cfg.pillar_kz_n_per_mm
        pillar[:, :, [_P["fX"], _P["fY"]]] = tangential
        pillar[:, :, _P["fZ"]] = fz
        pad = np.zeros((n, PER_SENSOR))
        pad[:, len(GLOBAL_FIELDS):] = pillar.reshape(n, -1)
        fx, fy = tangential[:, :, 0], tangential[:, :, 1]
        pad[:, _G["gfX"]] = fx.sum(axis=1)
        pad[:, _G["gfY"]] = fy.sum(axis=1)
        pad[:, _G["gfZ"]] = fz.sum(axis=1)
        pad[:, _G["gtX"]] = fz @ xy[:, 1]
        pad[:, _G["gtY"]] = -(fz @ xy[:, 0])
        pad[:, _G["gtZ"]] = (xy[None, :, 0] * fy - xy[None, :, 1] * fx).sum(axis=1)
        mu_est = self._friction_estimate(s, blend)
        pad[:, _G["friction_est"]] = mu_est
        # the load the pad carries, its torque as an edge force
        load = np.hypot(pad[:, _G["gfX"]], pad[:, _G["gfY"]]) + np.abs(pad[:, _G["gtZ"]]) / PITCH_MM
        pad[:, _G["target_grip_force"]] = np.where(mu_est > 0, cfg.grip_safety_factor * load / np.maximum(mu_est, 1e-3),
                                                   pad[:, _G["gfZ"]])
        return pad

    def _residue(self, s: int, magnitude: np.ndarray, slipping: np.ndarray) -> np.ndarray:
        """Shear locked into the pillars when a slip ends, relaxing with ``residue_relax_s``."""
        residue = np.zeros_like(magnitude)
        decay = np.exp(-DT_S / self.model.config.residue_relax_s)
        locked, was_slipping, before = self._locked[s], self._last_slipping, self._last_magnitude[s]
        for k in range(len(magnitude)):
            if was_slipping and not slipping[k]:
                locked = before - magnitude[k]
            elif slipping[k]:
                locked = np.zeros_like(locked)
            else:
                locked = locked * decay
            residue[k] = locked
            was_slipping, before = bool(slipping[k]), magnitude[k]
        self._locked[s], self._last_magnitude[s] = locked, before.copy()
        return residue

    def _friction_estimate(self, s: int, blend: np.ndarray) -> np.ndarray:
        """The sensor's friction coefficient estimate: 0 until incipient slip shows, then lagged and noisy."""
        cfg, mu = self.model.config, self.model.obj.mu_static
        gain = 1.0 - np.exp(-DT_S / cfg.friction_lag_s)
        est = np.zeros(len(blend))
        current = self._friction[s]
        for k, b in enumerate(blend):
            if b > 0.5:
                observed = mu * (1.0 + cfg.friction_noise * self._friction_rng[s].standard_normal())
                current = observed if current == 0.0 else current + gain * (observed - current)
            est[k] = current
        self._friction[s] = current
        return est

    def _noise(self, n: int) -> np.ndarray:
        cfg = self.model.config
        white = cfg.white * self._white_rng.standard_normal((n, N_CHANNELS))
        steps = self._drift_rng.standard_normal((n, N_CHANNELS)) * cfg.drift_per_sqrt_s * np.sqrt(DT_S)
        drift = self._drift + np.cumsum(steps, axis=0)
        if n:
            self._drift = drift[-1]
        return (white + drift) * self.model.noise_scale + self.model.tare

    def _repeat_frames(self, out: np.ndarray) -> np.ndarray:
        """The driver now and then publishes the previous frame again (never the trial's first)."""
        repeat = self._repeat_rng.random(len(out)) < self.model.config.repeat_prob
        if self._last_frame is None and len(out):
            repeat[0] = False
        for k in np.flatnonzero(repeat):
            out[k] = out[k - 1] if k > 0 else self._last_frame
        if len(out):
            self._last_frame = out[-1].copy()
        return out
