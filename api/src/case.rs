//! The case as submitted: one struct per section of the document (see `docs/case-format.md`).
//!
//! These types only describe the shape of the document. Whether the numbers make a runnable
//! simulation is decided by [`Case::validate`](crate::Case::validate), which turns a `Case` into
//! a [`ResolvedCase`](crate::ResolvedCase) with every default and preset applied.

use serde::de::{self, Unexpected, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use utoipa::ToSchema;
use utoipa::openapi::schema::{ObjectBuilder, OneOfBuilder, SchemaType, Type};
use utoipa::openapi::{RefOr, Schema};

/// One simulation: a scene (domain, walls, fluid, particles) plus numerics and run control.
///
/// `flow`, `fluid` and `run` are required sections; the others have defaults. Unknown fields
/// are refused everywhere, so a typo never goes unnoticed. All quantities are dimensionless:
/// lengths in units of the gap H, velocities of the wall speed difference U_c, times of
/// H/U_c, stresses of eta_0 U_c/H. Which fields a model needs, and the limits that depend on
/// other fields (`sample_every <= t_end`, whole cells along x and z, particles inside the
/// walls, the stability limit of `dt`), are checked by the server, which lists every problem
/// with its JSON pointer (docs/case-format.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(examples(json!({
    "name": "giesekus-couette-de1",
    "domain": {"lx": 0.125, "ly": 1.0, "lz": 0.125},
    "flow": {"re": 0.5},
    "fluid": {"model": "giesekus", "de": 1.0, "alpha": 0.2, "eta_r": 0.091},
    "initial": {"flow": "rest"},
    "numerics": {"cells": 32, "dt": "auto"},
    "run": {"t_end": 20.0, "sample_every": 0.1}
})))]
pub struct Case {
    /// Free text naming the case.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The periodic box between the walls.
    #[serde(default)]
    pub domain: Domain,
    /// The imposed flow.
    pub flow: Flow,
    /// The constitutive model of the suspending fluid.
    pub fluid: Fluid,
    /// The state at t = 0.
    #[serde(default)]
    pub initial: Initial,
    /// Grid and time step.
    #[serde(default)]
    pub numerics: Numerics,
    /// Run control: end time and output intervals.
    pub run: Run,
    /// Optional outputs beyond the series: field snapshots for ParaView, x–z averaged
    /// profiles and the suspension statistics over time windows.
    #[serde(default, skip_serializing_if = "Output::is_empty")]
    pub output: Output,
    /// Explicitly placed particles.
    ///
    /// Pairwise overlap of these particles is not checked by [`Case::validate`]: it needs the
    /// solver's ellipsoid distance, and the solver checks it when the run is planned.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub particles: Vec<Particle>,
    /// Particles placed at random (without overlap) by the solver.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub random_particles: Option<RandomParticles>,
}

/// The computational box: x in `[0, lx)` periodic (flow direction), y in `[-ly/2, ly/2]`
/// between the walls (gradient direction), z in `[0, lz)` periodic (vorticity direction).
/// Lengths are in units of the gap H.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Domain {
    /// Period in x, in units of H: a whole number of cells `h = ly / cells`. Default 1.
    #[serde(default = "one")]
    #[schema(default = 1.0, exclusive_minimum = 0.0)]
    pub lx: f64,
    /// Distance between the walls, in units of H. Default 1.
    #[serde(default = "one")]
    #[schema(default = 1.0, exclusive_minimum = 0.0)]
    pub ly: f64,
    /// Period in z, in units of H: a whole number of cells `h = ly / cells`. Default 1.
    #[serde(default = "one")]
    #[schema(default = 1.0, exclusive_minimum = 0.0)]
    pub lz: f64,
}

fn one() -> f64 {
    1.0
}

impl Default for Domain {
    fn default() -> Self {
        Self {
            lx: 1.0,
            ly: 1.0,
            lz: 1.0,
        }
    }
}

/// The imposed flow. The walls move at +1/2 (top) and -1/2 (bottom) in x: fixed by the scaling.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Flow {
    /// Reynolds number `rho U_c H / eta_0`, in (0, 10000].
    #[schema(exclusive_minimum = 0.0, maximum = 10000.0)]
    pub re: f64,
}

/// The suspending fluid as written in the case; which fields are required depends on `model`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Fluid {
    /// The constitutive model.
    pub model: FluidModel,
    /// Deborah number `lambda U_c / H`, in [0, 1000]: required for `oldroyd-b` and
    /// `giesekus` (0 is a Newtonian fluid), absent or 0 for `newtonian`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0.0, maximum = 1000.0)]
    pub de: Option<f64>,
    /// Giesekus mobility factor, in (0, 0.5] for `giesekus` (required unless `de = 0`);
    /// absent or 0 for the other models.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0.0, maximum = 0.5)]
    pub alpha: Option<f64>,
    /// Solvent viscosity ratio `eta_s / eta_0`, in (0, 1]: required for `oldroyd-b` and
    /// `giesekus` unless `de = 0`; ignored (with a note) for `newtonian`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eta_r: Option<f64>,
    /// The variable the constitutive equation is solved for: `conformation` (the default,
    /// `C = B - I`) or `log` (`log B`, positive definite by construction at any `de`).
    /// Viscoelastic fluids only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub formulation: Option<Formulation>,
}

/// The variable the polymer's constitutive equation is solved for (docs/accuracy.md,
/// "Log-conformation").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Formulation {
    /// The conformation tensor `C = B - I`, the paper's update (the default).
    #[default]
    Conformation,
    /// Its matrix logarithm `log B` (Fattal & Kupferman): `B` stays positive definite by
    /// construction; `B` is recovered from it for the stress. Double precision only.
    Log,
}

impl Formulation {
    /// The name as written in a case (`"log"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Conformation => "conformation",
            Self::Log => "log",
        }
    }

    /// Whether this is the default, `conformation` (left out of the resolved case's
    /// canonical form, so that the hash of a case that does not name it is what it always
    /// was).
    pub fn is_default(&self) -> bool {
        *self == Self::Conformation
    }
}

impl fmt::Display for Formulation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The constitutive model of the fluid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum FluidModel {
    /// A Newtonian fluid of viscosity `eta_0`.
    Newtonian,
    /// Oldroyd-B: a Newtonian solvent plus an upper-convected Maxwell polymer.
    OldroydB,
    /// Giesekus: Oldroyd-B with the quadratic mobility term `alpha`.
    Giesekus,
}

impl FluidModel {
    /// The name as written in a case (`"oldroyd-b"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Newtonian => "newtonian",
            Self::OldroydB => "oldroyd-b",
            Self::Giesekus => "giesekus",
        }
    }
}

impl fmt::Display for FluidModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The state at t = 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Initial {
    /// The initial velocity field (the conformation tensor starts at `B = I` in both cases).
    #[serde(default)]
    pub flow: InitialFlow,
}

/// The initial velocity field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum InitialFlow {
    /// The undisturbed Couette profile `u = y` (the default).
    #[default]
    Couette,
    /// Fluid at rest, `u = 0`: the start-up of the flow.
    Rest,
}

/// Grid and time step. Explicit fields override the preset named by `fidelity`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Numerics {
    /// A preset for `cells` and `dt`; `standard` when neither it nor the fields are given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fidelity: Option<Fidelity>,
    /// Cells across the gap, 4 to 1024; `h = ly / cells` in all three directions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 4, maximum = 1024)]
    pub cells: Option<u32>,
    /// The time step, in units of H/U_c: a number > 0, or `"auto"` (half the smallest
    /// stability limit). At most 10^7 steps to `t_end`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dt: Option<TimeStep>,
    /// Spacing of the Lagrangian nodes on a particle surface, in units of `h`, in (0.25, 2].
    /// Default 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0.25, maximum = 2.0)]
    pub lagrangian_spacing: Option<f64>,
    /// The regularised delta function that couples the particles to the grid. Default
    /// `trilinear` (the paper's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transfer_kernel: Option<TransferKernel>,
    /// The arithmetic of the conformation update: `f64` (the default) or `f32` (the fluxes,
    /// the velocity gradient and the rate in single precision, the tensor itself kept in
    /// double; faster, with the error docs/accuracy.md states). Viscoelastic fluids only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub conformation_arithmetic: Option<ConformationArithmetic>,
}

/// The floating-point arithmetic of the conformation update (docs/accuracy.md, "Conformation
/// arithmetic").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ConformationArithmetic {
    /// Double precision throughout (the default).
    #[default]
    F64,
    /// The fluxes, the velocity gradient and the rate in single precision, on rounded copies of
    /// the tensor and the velocity; the tensor is accumulated and stored in double precision.
    F32,
}

impl ConformationArithmetic {
    /// The name as written in a case (`"f32"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::F64 => "f64",
            Self::F32 => "f32",
        }
    }

    /// Whether this is the default, `f64` (left out of the resolved case's canonical form, so
    /// that the hash of a case that does not name it is what it always was).
    pub fn is_default(&self) -> bool {
        *self == Self::F64
    }
}

impl fmt::Display for ConformationArithmetic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The regularised delta function of the particle–grid transfer (interpolation of the velocity
/// at the Lagrangian nodes, spreading of their forces onto the grid).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum TransferKernel {
    /// The paper's trilinear function, 2h wide: 8 grid points per node and velocity component.
    #[default]
    Trilinear,
    /// Roma, Peskin & Berger's (1999) three-point function, 3h wide: 27 points.
    Roma3,
    /// Peskin's four-point function, 4h wide: 64 points.
    Peskin4,
}

impl TransferKernel {
    /// The name as written in a case (`"roma3"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Trilinear => "trilinear",
            Self::Roma3 => "roma3",
            Self::Peskin4 => "peskin4",
        }
    }

    /// Whether this is the default, `trilinear` (left out of the resolved case's canonical
    /// form, so that the hash of a case that does not name a kernel is what it always was).
    pub fn is_default(&self) -> bool {
        *self == Self::Trilinear
    }
}

impl fmt::Display for TransferKernel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A named set of numerics: cells across the gap and time step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Fidelity {
    /// 32 cells across the gap, `dt = "auto"`: quick looks.
    Draft,
    /// 64 cells across the gap, `dt = "auto"`: the default.
    Standard,
    /// The paper's resolution: 128 cells across the gap, `dt = 5e-4`.
    Paper,
}

impl Fidelity {
    /// Cells across the gap of this preset.
    pub fn cells(self) -> u32 {
        match self {
            Self::Draft => 32,
            Self::Standard => 64,
            Self::Paper => 128,
        }
    }

    /// Time step of this preset.
    pub fn dt(self) -> TimeStep {
        match self {
            Self::Draft | Self::Standard => TimeStep::Auto,
            Self::Paper => TimeStep::Fixed(5e-4),
        }
    }

    /// The name as written in a case (`"paper"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Draft => "draft",
            Self::Standard => "standard",
            Self::Paper => "paper",
        }
    }
}

/// The time step: written as the string `"auto"` or as a number.
///
/// Its schema is written by hand (serde reads it with its own visitor): `"auto"` or a number
/// above 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TimeStep {
    /// The largest stable step, chosen by the solver when the run is planned.
    Auto,
    /// A fixed step (must be positive; checked by validation).
    Fixed(f64),
}

impl Serialize for TimeStep {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match *self {
            Self::Auto => serializer.serialize_str("auto"),
            Self::Fixed(dt) => serializer.serialize_f64(dt),
        }
    }
}

impl<'de> Deserialize<'de> for TimeStep {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        deserializer.deserialize_any(TimeStepVisitor)
    }
}

struct TimeStepVisitor;

impl Visitor<'_> for TimeStepVisitor {
    type Value = TimeStep;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("the string \"auto\" or a positive number")
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<TimeStep, E> {
        if v == "auto" {
            Ok(TimeStep::Auto)
        } else {
            Err(E::invalid_value(Unexpected::Str(v), &self))
        }
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<TimeStep, E> {
        Ok(TimeStep::Fixed(v))
    }

    // Integers are accepted as numbers (`dt = 1` in TOML is an integer), as serde does for
    // every `f64` field.
    fn visit_i64<E: de::Error>(self, v: i64) -> Result<TimeStep, E> {
        Ok(TimeStep::Fixed(v as f64))
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<TimeStep, E> {
        Ok(TimeStep::Fixed(v as f64))
    }
}

impl utoipa::PartialSchema for TimeStep {
    fn schema() -> RefOr<Schema> {
        OneOfBuilder::new()
            .description(Some(
                "The time step, in units of H/U_c: \"auto\" (half the smallest stability limit, chosen when the run is planned) or a fixed step > 0",
            ))
            .item(
                ObjectBuilder::new()
                    .schema_type(SchemaType::Type(Type::String))
                    .enum_values(Some(["auto"])),
            )
            .item(
                ObjectBuilder::new()
                    .schema_type(SchemaType::Type(Type::Number))
                    .format(Some(utoipa::openapi::SchemaFormat::KnownFormat(
                        utoipa::openapi::KnownFormat::Double,
                    )))
                    .exclusive_minimum(Some(0.0)),
            )
            .into()
    }
}

impl ToSchema for TimeStep {}

impl fmt::Display for TimeStep {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Auto => f.write_str("auto"),
            Self::Fixed(dt) => write!(f, "{dt:?}"),
        }
    }
}

/// Run control. Times are in units of `H / U_c`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Run {
    /// Simulated time at which the run ends, in (0, 10^7].
    #[schema(exclusive_minimum = 0.0, maximum = 10_000_000.0)]
    pub t_end: f64,
    /// Time between progress samples (series rows, SSE events), in (0, t_end], at most
    /// 100 000 samples. Default `min(0.1, t_end)` (or `t_end / 100000` where longer).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0.0)]
    pub sample_every: Option<f64>,
    /// Time between checkpoints of a service run, > 0, at most 10 000 checkpoints. Default 10
    /// (or `t_end / 10000` where longer).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0.0)]
    pub checkpoint_every: Option<f64>,
}

/// Optional outputs: nothing is written unless asked for. Times are in units of `H / U_c`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Output {
    /// Time between field snapshots (VTK XML files in `fields/`: the grid as ImageData, the
    /// particles as PolyData, a `.pvd` time series), the first at t = 0 and the last at
    /// `t_end`; in (0, t_end], at most 1000 snapshots. None by default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0.0)]
    pub fields_every: Option<f64>,
    /// Time between x–z averaged profiles (`profiles.csv`: one block of rows per time), the
    /// first at t = 0 and the last at `t_end`; in (0, t_end], at most 10 000 blocks. None by
    /// default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0.0)]
    pub profiles_every: Option<f64>,
    /// Time windows `[t_start, t_end]` of the suspension statistics of the paper's §3.2
    /// (`alpha_pdf.csv`, `phi_profile.csv`, `window_particles.csv`): each over every sample
    /// with `t_start <= t <= t_end`. With particles only; `0 <= t_start < t_end <= run.t_end`,
    /// in increasing order, each starting at or after the end of the one before, at most 100.
    /// None by default.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    #[schema(max_items = 100)]
    pub particle_windows: Vec<[f64; 2]>,
    /// Bins of the volume-fraction profile φ(y) across the gap (`phi_profile.csv`), 1 to
    /// 1024; with `particle_windows` only. Default: one bin per cell across the gap.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 1024)]
    pub phi_bins: Option<u32>,
}

impl Output {
    /// Whether nothing beyond the series is asked for (the section is then left out of the
    /// canonical form, so the hash of a case without it does not change).
    pub fn is_empty(&self) -> bool {
        self.fields_every.is_none()
            && self.profiles_every.is_none()
            && self.particle_windows.is_empty()
            && self.phi_bins.is_none()
    }
}

/// One explicitly placed rigid prolate spheroid (`a = b` is a sphere).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Particle {
    /// Semi-major axis (along the symmetry axis), in units of H.
    #[schema(exclusive_minimum = 0.0)]
    pub a: f64,
    /// Semi-minor axis, in units of H, in (0, a].
    #[schema(exclusive_minimum = 0.0)]
    pub b: f64,
    /// Centre `[x, y, z]`, in units of H; clear of both walls.
    #[schema(min_items = 3, max_items = 3)]
    pub position: [f64; 3],
    /// Direction of the major axis (not the zero vector); normalised by validation.
    #[schema(min_items = 3, max_items = 3)]
    pub orientation: [f64; 3],
    /// Which motions the particle is free to make. Default free.
    #[serde(default)]
    pub motion: Motion,
    /// Density of the particle over that of the fluid, `ρ_p/ρ_f`. Default 1 (neutrally
    /// buoyant, the paper's cases); must be > 0.5, where the explicit coupling is stable.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0.5)]
    pub density_ratio: Option<f64>,
}

/// Which motions a particle is free to make.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Motion {
    /// Translates and rotates with the flow (the default).
    #[default]
    Free,
    /// Rotates freely; the centre is held in place.
    FixedCenter,
    /// Neither translates nor rotates.
    Fixed,
}

/// `count` identical particles placed at random, without overlap, by the solver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RandomParticles {
    /// How many particles, 1 to 10 000 (a volume fraction below 0.3).
    #[schema(minimum = 1, maximum = 10_000)]
    pub count: u32,
    /// Semi-major axis, in units of H.
    #[schema(exclusive_minimum = 0.0)]
    pub a: f64,
    /// Semi-minor axis, in units of H, in (0, a].
    #[schema(exclusive_minimum = 0.0)]
    pub b: f64,
    /// Seed of the placement, 0 to 2^63 - 1: the same seed gives the same placement on any
    /// machine.
    #[schema(maximum = 9_223_372_036_854_775_807_u64)]
    pub seed: u64,
}
