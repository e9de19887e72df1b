"""Objects the simulator can pivot: the paper's ten and user-defined ones, from TOML.

TOML layout (one table per object)::

    [[object]]
    name = "mybox"
    shape = "box"            # or "cylinder"
    length_mm = 150          # long axis (cylinder: height)
    width_mm = 50            # box only
    depth_mm = 20            # box only: the size across the jaws
    radius_mm = 20           # cylinder only
    mass_g = 60
    grip_to_com_mm = 45      # grip point to centre of mass, along the long axis
    mu_static = 0.5
    mu_kinetic = 0.38
    stiffness_n_per_mm = 30  # optional; default from `deformable`
    deformable = false
    textured = false
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

G_M_S2 = 9.81
RIGID_STIFFNESS_N_PER_MM = 30.0
DEFORMABLE_STIFFNESS_N_PER_MM = 4.0
# Masking tape (the paper's second friction level) covers every object with the same paper surface.
TAPE_MU_STATIC = 0.80
TAPE_MU_KINETIC = 0.62


_POSITIVE_FIELDS = ("length_mm", "mass_g", "grip_to_com_mm", "mu_static", "mu_kinetic", "width_mm", "depth_mm",
                    "radius_mm", "stiffness_n_per_mm")


class Shape(enum.Enum):
    BOX = "box"
    CYLINDER = "cylinder"


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """A prism-like object held away from its centre of mass. Sizes mm, mass g (as in the paper)."""

    name: str
    shape: Shape
    length_mm: float
    mass_g: float
    grip_to_com_mm: float
    mu_static: float
    mu_kinetic: float
    deformable: bool = False
    textured: bool = False
    width_mm: float | None = None
    depth_mm: float | None = None
    radius_mm: float | None = None
    stiffness_n_per_mm: float | None = None
    taped: bool = False

    def __post_init__(self) -> None:
        where = f"object {self.name!r}"
        if self.shape is Shape.BOX and (self.width_mm is None or self.depth_mm is None):
            raise ValueError(f"{where}: a box needs width_mm and depth_mm")
        if self.shape is Shape.CYLINDER and self.radius_mm is None:
            raise ValueError(f"{where}: a cylinder needs radius_mm")
        for field in _POSITIVE_FIELDS:
            value = getattr(self, field)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{where}: {field} must be a number, got {value!r}")
            if not value > 0:
                raise ValueError(f"{where}: {field} must be positive, got {value}")
        if self.mu_kinetic > self.mu_static:
            raise ValueError(f"{where}: mu_kinetic ({self.mu_kinetic}) must not exceed mu_static ({self.mu_static})")
        if self.grip_to_com_mm >= self.length_mm / 2:
            raise ValueError(f"{where}: grip_to_com_mm must be less than half the length ({self.length_mm / 2} mm)")
        if self.thickness_mm >= 85.0:
            raise ValueError(f"{where}: {self.thickness_mm} mm across the jaws does not fit the 85 mm gripper")

    @property
    def thickness_mm(self) -> float:
        """Size across the jaws: a box's depth, a cylinder's diameter."""
        return self.depth_mm if self.shape is Shape.BOX else 2.0 * self.radius_mm

    @property
    def mass_kg(self) -> float:
        return self.mass_g / 1000.0

    @property
    def grip_to_com_m(self) -> float:
        return self.grip_to_com_mm / 1000.0

    @property
    def stiffness(self) -> float:
        """Object compliance across the jaws, N/mm."""
        if self.stiffness_n_per_mm is not None:
            return self.stiffness_n_per_mm
        return DEFORMABLE_STIFFNESS_N_PER_MM if self.deformable else RIGID_STIFFNESS_N_PER_MM

    @property
    def inertia_kg_m2(self) -> float:
        """Moment of inertia about the grip axis (through the grip point, across the jaws)."""
        length = self.length_mm / 1000.0
        if self.shape is Shape.BOX:
            i_com = self.mass_kg * (length**2 + (self.width_mm / 1000.0) ** 2) / 12.0
        else:
            i_com = self.mass_kg * (3.0 * (self.radius_mm / 1000.0) ** 2 + length**2) / 12.0
        return i_com + self.mass_kg * self.grip_to_com_m**2

    @property
    def gravity_torque_max_nm(self) -> float:
        """m·g·r_c: the gravity torque about the grip with the long axis horizontal, N·m."""
        return self.mass_kg * G_M_S2 * self.grip_to_com_m

    def with_tape(self) -> ObjectSpec:
        """The same object wrapped in masking tape: the tape's friction instead of the bare surface's."""
        return dataclasses.replace(self, mu_static=TAPE_MU_STATIC, mu_kinetic=TAPE_MU_KINETIC, taped=True)

    def to_json_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["shape"] = self.shape.value
        return {k: v for k, v in d.items() if v is not None}

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, source: str = "") -> ObjectSpec:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        name = d.get("name", "?")
        if unknown:
            raise ValueError(f"{source}object {name!r}: unknown field(s) {unknown}; known fields: {sorted(known)}")
        try:
            shape = Shape(d.get("shape"))
        except ValueError:
            raise ValueError(f"{source}object {name!r}: shape must be 'box' or 'cylinder', got {d.get('shape')!r}") from None
        missing = [f for f in ("name", "length_mm", "mass_g", "grip_to_com_mm", "mu_static", "mu_kinetic") if f not in d]
        if missing:
            raise ValueError(f"{source}object {name!r}: missing field(s) {missing}")
        try:
            return cls(**{**d, "shape": shape})
        except ValueError as err:
            raise ValueError(f"{source}{err}") from None


def load_objects(path: Path) -> list[ObjectSpec]:
    """Objects from a TOML file of ``[[object]]`` tables (layout in this module's docstring)."""
    try:
        doc = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"object file {path} does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML ({err})") from None
    tables = doc.get("object")
    if not isinstance(tables, list) or not tables:
        raise ValueError(f"{path}: no [[object]] tables found")
    specs = [ObjectSpec.from_dict(t, source=f"{path}: ") for t in tables]
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: object names must be unique, got {names}")
    return specs


def paper_objects() -> list[ObjectSpec]:
    """The paper's ten objects, in the paper's order."""
    with resources.as_file(resources.files("fusion.sim") / "paper_objects.toml") as path:
        return load_objects(path)


def select_objects(names: str, *, extra: list[ObjectSpec] = ()) -> list[ObjectSpec]:
    """Resolve ``"all"`` or ``"a,b,c"`` against the paper's library plus ``extra`` objects.

    With extra objects, ``"all"`` means the extra ones only (a user's own object file).
    """
    library = {o.name: o for o in (*paper_objects(), *extra)}
    if names == "all":
        return list(extra) if extra else paper_objects()
    chosen = []
    for name in (n.strip().lower() for n in names.split(",") if n.strip()):
        if name not in library:
            raise ValueError(f"unknown object {name!r}; known: {', '.join(library)} (pivot simulate --list-objects)")
        chosen.append(library[name])
    return chosen


def describe(obj: ObjectSpec) -> dict[str, Any]:
    """One row for ``--list-objects``."""
    size = (
        f"{obj.length_mm:g}x{obj.width_mm:g}x{obj.depth_mm:g}"
        if obj.shape is Shape.BOX
        else f"r{obj.radius_mm:g}x{obj.length_mm:g}"
    )
    return {
        "object": obj.name,
        "shape": obj.shape.value,
        "size_mm": size,
        "mass_g": obj.mass_g,
        "grip_to_com_mm": obj.grip_to_com_mm,
        "mu_static": obj.mu_static,
        "mu_kinetic": obj.mu_kinetic,
        "deformable": obj.deformable,
        "textured": obj.textured,
        "inertia_g_cm2": obj.inertia_kg_m2 * 1e7,
        "peak_free_omega_deg_s": math.degrees(math.sqrt(2 * obj.gravity_torque_max_nm / obj.inertia_kg_m2)),
    }
