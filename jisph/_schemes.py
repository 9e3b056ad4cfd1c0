"""Numerical schemes: named bundles of the step's stage choices (decisions.md D1).

A `Scheme` says, for each stage of the step (`_step.make_step`), which pure stage function
runs: the PPE source, the pressure operator, the free-surface rule, the wall condition (what
the wall rows' source holds and what pressure the dummies carry), particle shifting, the
time-step rule and the safeguards. The stage functions themselves live in `_stages.py`; a
scheme holds their names only, so it is hashable, static (decided at trace time) and printable.
Scene data (the gate, the parking lattice, the bed polyline) are not part of a scheme: they
live in `SceneConfig`.

Two schemes are registered:

  flood        the default for flood waves: a density-restoring source with a Δt-independent
               relaxation, compression only in the surface band (`_stages.ppe_source`);
               the free surface carried by the operator, the cut part of each support held
               at P = 0 (`PPESystem.ext`), with rule (11) smoothed on top for spray and
               thin tips (β acts, differentiable);
               hydrostatic dummies (Adami et al. 2012) in a symmetric PPE
               (`_stages.dummy_offset`); wall rows with the normal divergence only;
               Fickian shifting at the strength of Skillen et al. (2013), tangential in the
               surface band, with the Taylor correction of the velocity (`_stages.shift`);
               an adaptive time step from velocity, acceleration and viscous limits, with a
               rejected and halved step past the list's reach (`_stages.next_time_step`).
  farmani2019  the paper as printed: source (19), Brookshaw operator (8), hard rule (11),
               dummies copying their wall particle, the CFL rule (10) with its factor 0.1, no
               shifting and no safeguards. Kept for comparison (docs/validation.md gives both).

A case selects one with ``[scheme] name = "..."`` and may override single stages there
(``[scheme] shifting = false``); `get_scheme` does the same in code::

    scheme = get_scheme("flood", shifting=False)
    config = SceneConfig(dr=0.01, scheme=scheme)
"""

from __future__ import annotations

import dataclasses

SOURCES = ("relaxed", "mixed", "density_invariant", "divergence_free", "compression")
DIVERGENCE_FORMS = ("difference", "paper")
SURFACE_RULES = ("hard", "smooth", "exterior", "kernel")
LAPLACIANS = ("projection", "brookshaw")
WALL_SOURCES = ("full", "normal")
WALL_UNKNOWNS = ("wetted", "density")
DUMMY_PRESSURES = ("copy", "hydrostatic")
TIME_STEPS = ("paper", "adaptive")


@dataclasses.dataclass(frozen=True)
class Scheme:
    """A named bundle of stage choices (all static; see the module docstring).

    Attributes:
      name: the registered name it was built from (overrides keep it; `describe` lists them).
      source: PPE right-hand side (`_stages.ppe_source`). "relaxed" (flood):
        ∇·u*/Δt + (ρ0 − ρ*)/(ρ0 Δt τ), τ = Params.density_relaxation · √(h/g), the density
        term on compressed particles only in the surface band. "density_invariant": eq. (19)
        as printed, (ρ0 − ρ*)/(ρ0 Δt²). "divergence_free": ∇·u*/Δt (Cummins & Rudman 1999).
        "mixed": ∇·u*/Δt + α (ρ0 − ρ*)/(ρ0 Δt²), α = Params.source_relaxation (Asai et al.
        2012). "compression": "mixed" on compressed particles only.
      laplacian: "brookshaw" (eq. 8) or "projection" (exact D∘G, `_pressure.ProjectionSystem`).
      projection_stabilisation: ε ≥ 0 of the projection operator (+ ε ρ0³ L of eq. 8).
      divergence_form: "difference" or "paper" (eq. 7 as printed).
      free_surface: "hard" (eq. 11), "smooth" (eq. 11 with a C¹ ramp of width
        Params.surface_width), "exterior" (flood; Brookshaw only: "smooth", and each fluid
        row's cut support, the part of a full lattice's Σ a_ij it lacks, held at P = 0 as
        a diagonal term: decisions.md D5), "kernel" (no detection; projection only).
      wall_unknowns: "wetted" (every wall particle with a fluid neighbour) or "density".
      wall_source: divergence source of the wall rows: "full" or "normal" (only the velocity
        differences along the wall normal: no numerical wall friction).
      dummy_pressure: "copy" (the paper: P_d = P_w) or "hydrostatic" (Adami et al. 2012:
        P_d = P_w + ρ0 (g − a_w)·(x_d − x_w), solved inside the symmetric PPE).
      shifting: Fickian particle shifting after the correction (`_stages.shift`).
      clamp_negative_pressure: P < 0 set to 0 after the solve: false, true (everywhere) or
        "surface_band" (only within 2h of a cut support, weighted by the band: a free surface
        holds no tension, so spray and thin sheets are not pulled together; decisions.md D22).
      wall_guard: fluid nearer than dr/2 to the wall loses its velocity into it.
      bed_guard: fluid below the bed polyline (where the scene has one) is put back on it.
      time_step: "paper" (eq. 10: Δt = 0.1 dr / v_max, the factor as printed) or "adaptive"
        (Params.cfl dr / v_max, 0.25 √(h/|a|max), the viscous bound; a step that would move a
        particle past the list's reach is rejected and retried with half the Δt).
    """

    name: str
    source: str
    laplacian: str = "brookshaw"
    projection_stabilisation: float = 0.0
    divergence_form: str = "difference"
    free_surface: str = "smooth"
    wall_unknowns: str = "wetted"
    wall_source: str = "full"
    dummy_pressure: str = "copy"
    shifting: bool = False
    clamp_negative_pressure: bool | str = False  # False, True or "surface_band"
    wall_guard: bool = False
    bed_guard: bool = False
    time_step: str = "paper"

    def __post_init__(self):
        def need(name, allowed):
            value = getattr(self, name)
            if value not in allowed:
                raise ValueError(f"scheme {self.name!r}: {name} = {value!r}; allowed: "
                                 f"{', '.join(allowed)}")

        need("source", SOURCES)
        need("laplacian", LAPLACIANS)
        need("divergence_form", DIVERGENCE_FORMS)
        need("free_surface", SURFACE_RULES)
        need("wall_unknowns", WALL_UNKNOWNS)
        need("wall_source", WALL_SOURCES)
        need("dummy_pressure", DUMMY_PRESSURES)
        need("time_step", TIME_STEPS)
        clamp = self.clamp_negative_pressure
        if not (isinstance(clamp, bool) or clamp == "surface_band"):
            raise ValueError(f"scheme {self.name!r}: clamp_negative_pressure = "
                             f"{clamp!r}; allowed: true, false, "
                             "'surface_band'")
        for name in ("shifting", "wall_guard", "bed_guard"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"scheme {self.name!r}: {name} = {getattr(self, name)!r}; "
                                 "allowed: true, false")
        if not float(self.projection_stabilisation) >= 0:
            raise ValueError(f"scheme {self.name!r}: projection_stabilisation must be >= 0, "
                             f"got {self.projection_stabilisation!r}")
        proj = self.laplacian == "projection"
        if proj and self.wall_source != "full":
            raise ValueError(f"scheme {self.name!r}: wall_source must be 'full' with "
                             "laplacian='projection': D∘G implies its own divergence on every "
                             "row (measured with 'normal': a still tank blows up at step 49)")
        if proj and self.divergence_form != "difference":
            raise ValueError(f"scheme {self.name!r}: divergence_form must be 'difference' with "
                             "laplacian='projection' (its adjoint pair)")
        if proj and self.dummy_pressure != "copy":
            raise ValueError(f"scheme {self.name!r}: dummy_pressure = 'hydrostatic' needs "
                             "laplacian = 'brookshaw' (the offset enters the PPE as L c)")
        if self.free_surface == "exterior" and proj:
            raise ValueError(f"scheme {self.name!r}: free_surface = 'exterior' needs "
                             "laplacian = 'brookshaw' (the projection operator has 'kernel')")
        if self.free_surface == "kernel" and not proj:
            raise ValueError(f"scheme {self.name!r}: free_surface = 'kernel' needs laplacian = "
                             "'projection': with no Dirichlet row the Brookshaw operator (8) "
                             "has the constant pressure as a null vector")

    def replace(self, **changes) -> "Scheme":
        unknown = sorted(set(changes) - set(stage_names()))
        if unknown:
            raise ValueError(f"unknown scheme key(s) {', '.join(unknown)}; allowed: "
                             f"{', '.join(stage_names())}")
        return dataclasses.replace(self, **changes)

    def describe(self) -> str:
        """One line: the name and every stage that differs from the registered bundle."""
        base = SCHEMES.get(self.name)
        diff = [f"{f}={getattr(self, f)!r}" for f in stage_names()
                if base is None or getattr(self, f) != getattr(base, f)]
        return self.name + (f" ({', '.join(diff)})" if diff else "")


def stage_names() -> tuple:
    """The keys a case's ``[scheme]`` section (or `get_scheme`) may override."""
    return tuple(f.name for f in dataclasses.fields(Scheme) if f.name != "name")


SCHEMES = {
    "flood": Scheme(
        name="flood", source="relaxed", free_surface="exterior", wall_source="normal",
        dummy_pressure="hydrostatic", shifting=True, wall_guard=True, bed_guard=True,
        time_step="adaptive"),
    "farmani2019": Scheme(
        name="farmani2019", source="density_invariant", free_surface="hard",
        wall_source="full", dummy_pressure="copy", time_step="paper"),
}
DEFAULT_SCHEME = "flood"


def get_scheme(name=DEFAULT_SCHEME, **overrides) -> Scheme:
    """The registered scheme `name` (a `Scheme` passes through) with `overrides` applied.

    Raises ValueError naming the scheme or key and what is allowed.
    """
    if isinstance(name, Scheme):
        base = name
    else:
        if name not in SCHEMES:
            raise ValueError(f"unknown scheme {name!r}; allowed: {', '.join(SCHEMES)}")
        base = SCHEMES[name]
    return base.replace(**overrides) if overrides else base
