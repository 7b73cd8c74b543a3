"""Drake's hydroelastic contact as a `ContactModel`: the paper's own simulator behind the dry run.

The scene (docs/physics.md has the figures): the valve is a light body on a frictionless revolute joint
about z_V carrying two compliant hydroelastic spheres ("knobs") at ±r_V on its x axis. The gripper is a
body posed at R_G(n1, n2)·Rz(θ), p_G in {V} (eqs. 1–3); each of its two fingers, at ±r_G on x_G, is four
rigid box pads that sandwich a knob: two along z_G (they carry the misalignment torque) and two along the
tangent (they turn the valve). Friction is zero, gravity off.

"Quasi-static until equilibrium" is a static solve: with every velocity zero (so no damping and no
friction force), the valve angle α is the root of the contact torque about the valve axis, τ_z(α) = 0,
the analogue of eq. 9. Secant steps start from the previous call's offset to the spring model's α*, so a
control tick costs one or two contact evaluations. The answer is the contact wrench on the valve at that
α: Σ (moment + c × f) over the hydroelastic contact surfaces, in {V}, about the valve origin.

pydrake is an optional extra and is imported only when a DrakeContact is built.
"""

from __future__ import annotations

import dataclasses
import math
import time
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Protocol

import numpy as np

from drivers.sim.valve import equilibrium_valve_angle, gripper_frame
from drivers.sim.world import ContactModel, ContactParams, SpringContact

INSTALL_HINT = "pip install -e '.[drake]'"
DEFAULT_PARAMS_PATH = Path(__file__).resolve().with_name("drake-default.toml")  # package data: in a wheel too
PHYSICS_KINDS = ("spring", "drake")

_VALVE_MASS_KG = 0.01  # irrelevant to a static solve; a continuous plant only needs a valid inertia
_VALVE_DAMPING = 0.02  # N·m·s/rad; zero velocities make it inert here
_CAL_STROKE_FRACTION = 0.25  # calibration stroke as a fraction of the axial preload (stays linear)
_CAL_ANGLES_RAD = (0.0, math.pi / 8, math.pi / 4, 3 * math.pi / 8)  # average over the knob's mesh
_MAX_STEP_RAD = 0.2  # a secant step larger than this means a bad slope, not a far root


class _SimValues(Protocol):
    k_n_per_m: float
    r_g_m: float
    r_v_m: float


def _import_pydrake() -> SimpleNamespace:
    """The pydrake names used here, or an ImportError that says how to install the extra."""
    try:
        from pydrake import geometry
        from pydrake import math as drake_math
        from pydrake.multibody import plant, tree
        from pydrake.systems import framework
    except ImportError as exc:
        raise ImportError(
            f"the Drake contact backend needs pydrake, which is not installed: {INSTALL_HINT} ({exc})"
        ) from exc
    return SimpleNamespace(
        AddCompliantHydroelasticProperties=geometry.AddCompliantHydroelasticProperties,
        AddContactMaterial=geometry.AddContactMaterial,
        AddRigidHydroelasticProperties=geometry.AddRigidHydroelasticProperties,
        Box=geometry.Box,
        CollisionFilterDeclaration=geometry.CollisionFilterDeclaration,
        GeometrySet=geometry.GeometrySet,
        HydroelasticContactRepresentation=geometry.HydroelasticContactRepresentation,
        ProximityProperties=geometry.ProximityProperties,
        Sphere=geometry.Sphere,
        RigidTransform=drake_math.RigidTransform,
        RotationMatrix=drake_math.RotationMatrix,
        AddMultibodyPlantSceneGraph=plant.AddMultibodyPlantSceneGraph,
        ContactModel=plant.ContactModel,
        CoulombFriction=plant.CoulombFriction,
        RevoluteJoint=tree.RevoluteJoint,
        SpatialInertia=tree.SpatialInertia,
        DiagramBuilder=framework.DiagramBuilder,
    )


def require_pydrake() -> None:
    """Raise the install hint (ImportError) now, before a session is created, when pydrake is missing."""
    _import_pydrake()


# Parameters ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class DrakeContactParams:
    """The Drake scene. k, r_G, r_V are the protocol's; the rest is drivers/sim/drake-default.toml's."""

    k_n_per_m: float  # the spring model's k that this scene matches (eq. 8)
    r_g_m: float  # finger centres at ±r_G on x_G
    r_v_m: float  # knob centres at ±r_V on x_V
    knob_radius_m: float = 0.012
    resolution_hint_m: float = 0.006
    axial_preload_m: float = 0.0045
    side_preload_m: float = 0.002
    pad_margin_m: float = 0.003
    calibrate: bool = True
    hydroelastic_modulus_pa: float | None = None  # None: from k (calibrated, or the sphere formula)
    tau_z_tol_nm: float = 1e-6
    tau_z_rel_tol: float = 1e-4
    max_evaluations: int = 12

    def __post_init__(self) -> None:
        for name in ("k_n_per_m", "r_g_m", "r_v_m", "knob_radius_m", "resolution_hint_m", "axial_preload_m",
                     "side_preload_m", "pad_margin_m"):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"drake contact: {name} must be a finite number > 0, got {v!r}")
        for name in ("tau_z_tol_nm", "tau_z_rel_tol"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"drake contact: {name} must be a finite number >= 0, got {v!r}")
        e = self.hydroelastic_modulus_pa
        if e is not None and not (math.isfinite(e) and e > 0.0):
            raise ValueError(f"drake contact: hydroelastic_modulus_pa must be > 0 when set, got {e!r}")
        if not isinstance(self.calibrate, bool):
            raise ValueError(f"drake contact: calibrate must be true or false, got {self.calibrate!r}")
        if not (isinstance(self.max_evaluations, int) and self.max_evaluations >= 2):
            raise ValueError(f"drake contact: max_evaluations must be an integer >= 2, got {self.max_evaluations!r}")
        r = self.knob_radius_m
        if r >= self.r_v_m:
            raise ValueError(f"drake contact: knob_radius_m = {r} must be below r_v_m = {self.r_v_m} (knobs apart)")
        for name in ("axial_preload_m", "side_preload_m"):
            if getattr(self, name) >= 0.8 * r:
                raise ValueError(f"drake contact: {name} must be below 0.8 × knob_radius_m = {0.8 * r:g} m")

    @property
    def krr_nm_per_rad(self) -> float:
        """k·r_G·r_V of the spring model this scene stands in for (N·m/rad)."""
        return self.k_n_per_m * self.r_g_m * self.r_v_m

    @property
    def axial_stiffness_n_per_m(self) -> float:
        """One finger's axial stiffness that makes the torque slope 2·k·r_G·r_V.

        The pads' mid-plane passes through the gripper origin, so the knob at r_V sits r_V·(n·v̂) from it,
        not r_G·(n·v̂) as the spring model's finger point: k_ax·r_V² must equal k·r_G·r_V.
        """
        return self.k_n_per_m * self.r_g_m / self.r_v_m

    def sphere_modulus_pa(self) -> float:
        """E for a smooth sphere: pads at ±(d + δ) give F = π·E·((d+δ)² − (d−δ)²)·(1 − d/R) ≈ 4π·E·d·(1 − d/R)·δ."""
        d, r = self.axial_preload_m, self.knob_radius_m
        return self.axial_stiffness_n_per_m / (4.0 * math.pi * d * (1.0 - d / r))

    @classmethod
    def from_sim(
        cls, k_n_per_m: float, r_g_m: float, r_v_m: float, *, path: str | Path | None = None, **keys: Any
    ) -> DrakeContactParams:
        """From the protocol's sim values, the data file (`path`, default drivers/sim/drake-default.toml)
        and explicit drake keys (which win over the file)."""
        values = dict(load_params_file(path))
        values.update(keys)
        _check_keys(values, str(path or DEFAULT_PARAMS_PATH))
        return cls(k_n_per_m=float(k_n_per_m), r_g_m=float(r_g_m), r_v_m=float(r_v_m), **values)

    @classmethod
    def from_sim_config(cls, sim: _SimValues, *, path: str | Path | None = None, **keys: Any) -> DrakeContactParams:
        """From a protocols.schema.SimConfig (or anything with k_n_per_m, r_g_m, r_v_m)."""
        return cls.from_sim(sim.k_n_per_m, sim.r_g_m, sim.r_v_m, path=path, **keys)


_PROTOCOL_KEYS = ("k_n_per_m", "r_g_m", "r_v_m")


def drake_keys() -> tuple[str, ...]:
    """The keys a drake parameter file may hold."""
    return tuple(f.name for f in dataclasses.fields(DrakeContactParams) if f.name not in _PROTOCOL_KEYS)


def _check_keys(values: Mapping[str, Any], source: str) -> None:
    allowed = drake_keys()
    unknown = sorted(set(values) - set(allowed))
    if unknown:
        raise ValueError(f"{source}: unknown drake contact key(s) {', '.join(unknown)}; known: {', '.join(allowed)}")


def load_params_file(path: str | Path | None = None) -> dict[str, Any]:
    """The drake keys of a TOML file. The default file may be absent (a wheel install): the defaults hold."""
    p = Path(path) if path is not None else DEFAULT_PARAMS_PATH
    if path is None and not p.exists():
        return {}
    try:
        values = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"{p}: cannot read the drake contact parameters: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{p}: invalid TOML: {exc}") from exc
    _check_keys(values, str(p))
    return values


# The scene ---------------------------------------------------------------------------------------


@dataclass
class DrakeStats:
    """What the backend has done (for benchmarks and the compare table; nothing here is printed)."""

    calls: int = 0  # wrench_on_valve calls
    repeats: int = 0  # calls answered from the previous call's result (same pose)
    evaluations: int = 0  # contact evaluations (one geometry query + contact results each)
    unconverged: int = 0  # solves that hit max_evaluations with |τ_z| above tolerance
    solve_s: float = 0.0  # wall time in solves
    build_s: float = 0.0  # wall time building (and calibrating) the scene

    @property
    def ms_per_solve(self) -> float:
        solves = self.calls - self.repeats
        return 1e3 * self.solve_s / solves if solves else math.nan

    @property
    def evaluations_per_solve(self) -> float:
        solves = self.calls - self.repeats
        return self.evaluations / solves if solves else math.nan


@dataclass(frozen=True, slots=True)
class Equilibrium:
    """One static solve: the valve angle and the wrench on the valve there ({V}, about its origin)."""

    alpha_rad: float
    force_n: np.ndarray
    torque_nm: np.ndarray
    evaluations: int
    converged: bool


class _Scene:
    """A continuous MultibodyPlant at zero velocity: set the gripper pose and the valve angle, read forces."""

    def __init__(self, pd: SimpleNamespace, p: DrakeContactParams, modulus_pa: float) -> None:
        builder = pd.DiagramBuilder()
        plant, scene_graph = pd.AddMultibodyPlantSceneGraph(builder, 0.0)
        plant.set_contact_model(pd.ContactModel.kHydroelastic)
        plant.set_contact_surface_representation(pd.HydroelasticContactRepresentation.kPolygon)
        plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, 0.0])
        no_friction = pd.CoulombFriction(0.0, 0.0)

        def soft() -> Any:
            props = pd.ProximityProperties()
            pd.AddCompliantHydroelasticProperties(p.resolution_hint_m, modulus_pa, props)
            pd.AddContactMaterial(dissipation=0.0, friction=no_friction, properties=props)
            return props

        def rigid() -> Any:
            props = pd.ProximityProperties()
            pd.AddRigidHydroelasticProperties(props)
            pd.AddContactMaterial(dissipation=0.0, friction=no_friction, properties=props)
            return props

        radius = p.knob_radius_m
        valve = plant.AddRigidBody("valve", pd.SpatialInertia.SolidSphereWithMass(_VALVE_MASS_KG, p.r_v_m))
        self.joint = plant.AddJoint(
            pd.RevoluteJoint("valve_axis", plant.world_frame(), valve.body_frame(), [0.0, 0.0, 1.0], _VALVE_DAMPING)
        )
        gripper = plant.AddRigidBody("gripper", pd.SpatialInertia.SolidSphereWithMass(10 * _VALVE_MASS_KG, p.r_g_m))
        knobs = [
            plant.RegisterCollisionGeometry(valve, pd.RigidTransform([s * p.r_v_m, 0.0, 0.0]), pd.Sphere(radius),
                                            f"knob{s:+d}", soft())
            for s in (1, -1)
        ]  # fmt: skip
        # Pads: thick (a knob radius) so the knob never reaches their far face, and overhanging the knob by
        # the margin (plus |r_G − r_V| radially) so only the face towards the knob lies inside it.
        thick = radius
        half_radial = radius + abs(p.r_g_m - p.r_v_m) + p.pad_margin_m
        half_wide = radius + p.pad_margin_m
        pads: dict[int, list[Any]] = {1: [], -1: []}
        for s in (1, -1):
            x = s * p.r_g_m
            for side in (1, -1):
                z = side * (radius - p.axial_preload_m + thick / 2)
                pads[s].append(plant.RegisterCollisionGeometry(
                    gripper, pd.RigidTransform([x, 0.0, z]), pd.Box(2 * half_radial, 2 * half_wide, thick),
                    f"axial_pad{s:+d}{side:+d}", rigid()))  # fmt: skip
                y = side * (radius - p.side_preload_m + thick / 2)
                pads[s].append(plant.RegisterCollisionGeometry(
                    gripper, pd.RigidTransform([x, y, 0.0]), pd.Box(2 * half_radial, thick, 2 * half_wide),
                    f"side_pad{s:+d}{side:+d}", rigid()))  # fmt: skip
        plant.Finalize()
        # Each finger holds its own knob only: a pad near the axis must not reach the other knob.
        filters = scene_graph.collision_filter_manager()
        for s, knob in zip((1, -1), knobs, strict=True):
            filters.Apply(pd.CollisionFilterDeclaration().ExcludeBetween(pd.GeometrySet(pads[-s]),
                                                                          pd.GeometrySet([knob])))  # fmt: skip
        self._diagram = builder.Build()
        self._root = self._diagram.CreateDefaultContext()
        self._ctx = plant.GetMyMutableContextFromRoot(self._root)
        self._plant = plant
        self._gripper = gripper
        self._knobs = frozenset(knobs)
        self._pd = pd

    def set_gripper(self, rotation: np.ndarray, position: Sequence[float]) -> None:
        pd = self._pd
        x_vg = pd.RigidTransform(pd.RotationMatrix(rotation), np.asarray(position, dtype=float))
        self._plant.SetFreeBodyPose(self._ctx, self._gripper, x_vg)

    def wrench(self, alpha: float) -> tuple[np.ndarray, np.ndarray]:
        """(F, τ) on the valve at angle α: τ about the valve origin, which is the world origin."""
        self.joint.set_angle(self._ctx, alpha)
        results = self._plant.get_contact_results_output_port().Eval(self._ctx)
        force, torque = np.zeros(3), np.zeros(3)
        for i in range(results.num_hydroelastic_contacts()):
            info = results.hydroelastic_contact_info(i)
            surface = info.contact_surface()
            f_c = info.F_Ac_W()  # on the body of geometry M, at the surface centroid
            sign = 1.0 if surface.id_M() in self._knobs else -1.0
            f = sign * f_c.translational()
            force += f
            torque += sign * f_c.rotational() + np.cross(surface.centroid(), f)
        return force, torque


def _gripper_rotation(theta: float, n1: float, n2: float) -> np.ndarray:
    """R_G(n)·Rz(θ): the actual gripper orientation in {V} (docs/model.md)."""
    c, s = math.cos(theta), math.sin(theta)
    return gripper_frame(n1, n2) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class DrakeContact:
    """Hydroelastic contact between two fingers and a freely turning valve, solved to rest at every call.

    Implements drivers.sim.world.ContactModel. Keeps per-trial state (the last solution as a warm start
    and the learnt slope dτ_z/dα), so build one per trial.
    """

    def __init__(self, params: DrakeContactParams) -> None:
        pd = _import_pydrake()
        t0 = time.perf_counter()
        self.params = params
        self.stats = DrakeStats()
        self._offset = 0.0  # α − α*_spring of the last solve: the valve sits there again next tick
        self._last: tuple[tuple[float, ...], Equilibrium] | None = None
        self.sphere_modulus_pa = params.sphere_modulus_pa()
        if params.hydroelastic_modulus_pa is not None:
            modulus = params.hydroelastic_modulus_pa
        elif params.calibrate:
            probe = _Scene(pd, params, self.sphere_modulus_pa)
            self._scene, self.modulus_pa = probe, self.sphere_modulus_pa
            self._slope = self._slope_guess()
            measured = self.measure_axial_stiffness()
            # Pressure is E times a geometric extent: forces scale exactly with E on a fixed mesh.
            modulus = self.sphere_modulus_pa * params.axial_stiffness_n_per_m / measured
        else:
            modulus = self.sphere_modulus_pa
        self.modulus_pa = modulus
        self._scene = _Scene(pd, params, modulus)
        self._slope = self._slope_guess()
        self._offset = 0.0
        self._last = None
        self.stats = DrakeStats(build_s=time.perf_counter() - t0)

    @property
    def mesh_factor(self) -> float:
        """E used / E of the smooth-sphere formula: how much softer the meshed knob is than a sphere."""
        return self.modulus_pa / self.sphere_modulus_pa

    def _slope_guess(self) -> float:
        """dτ_z/dα from the side pads as smooth spheres: −2·r_V²·4π·E·d_s·(1 − d_s/R) (N·m/rad)."""
        p = self.params
        k_side = 4.0 * math.pi * self.modulus_pa * p.side_preload_m * (1.0 - p.side_preload_m / p.knob_radius_m)
        return -2.0 * p.r_v_m**2 * k_side

    def measure_axial_stiffness(self) -> float:
        """One finger's axial stiffness on the mesh (N/m): both fingers stroked ±δ along z_V at n = 0."""
        stroke = _CAL_STROKE_FRACTION * self.params.axial_preload_m
        values = []
        for theta in _CAL_ANGLES_RAD:
            up = self.equilibrium(theta, 0.0, 0.0, (0.0, 0.0, stroke)).force_n[2]
            down = self.equilibrium(theta, 0.0, 0.0, (0.0, 0.0, -stroke)).force_n[2]
            values.append((up - down) / (2.0 * stroke) / 2.0)  # two fingers
        return float(np.mean(values))

    def equilibrium(self, theta: float, n1: float, n2: float, p_g: Sequence[float] = (0.0, 0.0, 0.0)) -> Equilibrium:
        """Solve τ_z(α) = 0 for the gripper at R_G(n)·Rz(θ), p_G; the wrench on the valve there."""
        p, scene = self.params, self._scene
        scene.set_gripper(_gripper_rotation(theta, n1, n2), p_g)
        reference = equilibrium_valve_angle(theta, n1, n2)
        alpha = reference + self._offset
        force, torque = scene.wrench(alpha)
        evaluations = 1
        prev: tuple[float, float] | None = None
        while True:
            tol = max(p.tau_z_tol_nm, p.tau_z_rel_tol * math.hypot(torque[0], torque[1]))
            tz = float(torque[2])
            if abs(tz) <= tol or evaluations >= p.max_evaluations:
                break
            if prev is not None and alpha != prev[0]:
                secant = (tz - prev[1]) / (alpha - prev[0])
                if secant < 0.0 and math.isfinite(secant):  # τ_z restores: a positive slope is a mesh kink
                    self._slope = secant
            step = max(-_MAX_STEP_RAD, min(_MAX_STEP_RAD, -tz / self._slope))
            prev = (alpha, tz)
            alpha += step
            force, torque = scene.wrench(alpha)
            evaluations += 1
        converged = abs(float(torque[2])) <= max(p.tau_z_tol_nm, p.tau_z_rel_tol * math.hypot(torque[0], torque[1]))
        self._offset = math.remainder(alpha - reference, 2.0 * math.pi)
        self.stats.evaluations += evaluations
        self.stats.unconverged += 0 if converged else 1
        return Equilibrium(alpha, force, torque, evaluations, converged)

    def wrench_at_angle(
        self, alpha: float, theta: float, n1: float, n2: float, p_g: Sequence[float] = (0.0, 0.0, 0.0)
    ) -> tuple[np.ndarray, np.ndarray]:
        """(F, τ) on the valve held at angle α (not at rest): to inspect τ_z(α) around the equilibrium."""
        self._scene.set_gripper(_gripper_rotation(theta, n1, n2), p_g)
        self._last = None  # the scene no longer holds the last solve's pose
        return self._scene.wrench(alpha)

    def wrench_on_valve(self, theta: float, n1: float, n2: float, p_g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ContactModel: (F, τ) on the valve in {V}, τ about the valve origin, at the valve's rest angle."""
        key = (float(theta), float(n1), float(n2), *(float(c) for c in p_g))
        self.stats.calls += 1
        if self._last is not None and self._last[0] == key:  # the grasp hold: the pose does not change
            self.stats.repeats += 1
            eq = self._last[1]
        else:
            t0 = time.perf_counter()
            eq = self.equilibrium(theta, n1, n2, p_g)
            self.stats.solve_s += time.perf_counter() - t0
            self._last = (key, eq)
        return eq.force_n.copy(), eq.torque_nm.copy()


# Choosing a backend -------------------------------------------------------------------------------


def make_contact_model(kind: str, sim_config: _SimValues, *, params_path: str | Path | None = None) -> ContactModel:
    """The valve world's contact physics: "spring" (eqs. 1–13, the default) or "drake" (needs the extra).

    sim_config is the protocol's protocols.schema.SimConfig; params_path a drake parameter file (default
    drivers/sim/drake-default.toml). Raises ValueError for an unknown kind, ImportError (with the install
    command) for "drake" without pydrake.
    """
    if kind == "spring":
        return SpringContact(ContactParams(sim_config.k_n_per_m, sim_config.r_g_m, sim_config.r_v_m))
    if kind == "drake":
        require_pydrake()  # before reading the file: the missing extra is the first thing to fix
        return DrakeContact(DrakeContactParams.from_sim_config(sim_config, path=params_path))
    raise ValueError(f"unknown physics {kind!r}: choose one of {', '.join(PHYSICS_KINDS)}")


# Comparing the backends ---------------------------------------------------------------------------


@dataclass
class LociComparison:
    """Both backends' torque over one turn of θ at one misalignment (N·m, {V})."""

    tilt_deg: float
    n: tuple[float, float]
    theta_rad: np.ndarray
    tau_reference: np.ndarray  # (samples, 3), the spring model
    tau_model: np.ndarray  # (samples, 3), the backend under test
    krr_reference: float  # k·r_G·r_V of the reference (N·m/rad)
    solve_ms: float = math.nan  # mean wall time per solve of the backend under test
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def correlation(self) -> float:
        """Pearson correlation of the stacked (τx, τy) samples."""
        a, b = self.tau_reference[:, :2].ravel(), self.tau_model[:, :2].ravel()
        return float(np.corrcoef(a, b)[0, 1])

    @property
    def relative_rms(self) -> float:
        """RMS of the (τx, τy) difference over the RMS of the reference."""
        a, b = self.tau_reference[:, :2], self.tau_model[:, :2]
        return float(np.sqrt(np.mean((b - a) ** 2)) / np.sqrt(np.mean(a**2)))

    @property
    def scale(self) -> float:
        """Least-squares s in τ_model ≈ s·τ_reference over (τx, τy)."""
        a, b = self.tau_reference[:, :2].ravel(), self.tau_model[:, :2].ravel()
        return float(np.dot(a, b) / np.dot(a, a))

    @property
    def krr_fitted(self) -> float:
        """The backend's effective k·r_G·r_V (N·m/rad): the reference's, scaled by the fit."""
        return self.scale * self.krr_reference

    @property
    def max_abs_tau_z(self) -> float:
        return float(np.max(np.abs(self.tau_model[:, 2])))


def compare_loci(
    reference: ContactModel,
    model: ContactModel,
    tilts_deg: Iterable[float],
    *,
    krr_reference: float,
    samples: int = 72,
    direction_deg: float = 0.0,
) -> list[LociComparison]:
    """Sweep θ over a turn at each tilt (‖n‖ = tan tilt, n along `direction_deg` from n1) with both models."""
    if samples < 8:
        raise ValueError(f"samples must be at least 8, got {samples}")
    theta = np.linspace(0.0, 2.0 * math.pi, samples, endpoint=False)
    phi = math.radians(direction_deg)
    zero = np.zeros(3)
    out = []
    for tilt in tilts_deg:
        if not 0.0 < tilt < 45.0:
            raise ValueError(f"tilts must be in (0, 45) degrees, got {tilt:g}")
        m = math.tan(math.radians(tilt))
        n1, n2 = m * math.cos(phi), m * math.sin(phi)
        ref = np.array([reference.wrench_on_valve(float(t), n1, n2, zero)[1] for t in theta])
        stats = getattr(model, "stats", None)
        t0, calls0 = time.perf_counter(), getattr(stats, "calls", 0)
        tau = np.array([model.wrench_on_valve(float(t), n1, n2, zero)[1] for t in theta])
        elapsed = time.perf_counter() - t0
        solves = getattr(stats, "calls", calls0 + samples) - calls0
        out.append(LociComparison(float(tilt), (n1, n2), theta, ref, tau, krr_reference,
                                  1e3 * elapsed / max(solves, 1)))  # fmt: skip
    return out
