//! The case with every default and preset applied: what the solver runs and what is hashed.

use crate::case::{
    ConformationArithmetic, Domain, Formulation, InitialFlow, Output, Particle, RandomParticles,
    TimeStep, TransferKernel,
};
use crate::problem::CaseError;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// A validated case with every default and preset applied, as returned by
/// [`Case::validate`](crate::Case::validate).
///
/// Its [`canonical_json`](Self::canonical_json) is the run's identity: two documents that mean
/// the same run (fields in another order, a default written out or left to apply, a preset or
/// the same numbers written explicitly) resolve to the same JSON and the same [`hash`](Self::hash).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ResolvedCase {
    /// Free text naming the case.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The box: `[0, lx) x [-ly/2, ly/2] x [0, lz)`.
    pub domain: Domain,
    /// Reynolds number.
    pub re: f64,
    /// The fluid, with a zero Deborah number resolved to [`ResolvedFluid::Newtonian`].
    pub fluid: ResolvedFluid,
    /// The initial velocity field.
    pub initial_flow: InitialFlow,
    /// Cells across the gap (`= ny`).
    pub cells: u32,
    /// Cells along x (`lx / h`).
    pub nx: u32,
    /// Cells across the gap, along y (`= cells`).
    pub ny: u32,
    /// Cells along z (`lz / h`).
    pub nz: u32,
    /// Cell size `ly / cells`, the same in all three directions.
    pub h: f64,
    /// The time step (`auto` is chosen by the solver when the run is planned).
    pub dt: TimeStep,
    /// Spacing of the Lagrangian nodes on particle surfaces, in units of `h`.
    pub lagrangian_spacing: f64,
    /// The particle–grid transfer kernel. Left out of the canonical form when it is the
    /// default `trilinear`, so the hash of every case that does not name one is unchanged;
    /// another kernel is another run (and another checkpoint identity).
    #[serde(default, skip_serializing_if = "TransferKernel::is_default")]
    pub transfer_kernel: TransferKernel,
    /// The arithmetic of the conformation update. Left out of the canonical form when it is
    /// the default `f64`, so the hash of every case that does not name it is unchanged.
    #[serde(default, skip_serializing_if = "ConformationArithmetic::is_default")]
    pub conformation_arithmetic: ConformationArithmetic,
    /// The formulation of the constitutive equation (`fluid.formulation`). Left out of the
    /// canonical form when it is the default `conformation`, so the hash of every case that
    /// does not name it is unchanged; `log` is another run (and another checkpoint identity).
    #[serde(default, skip_serializing_if = "Formulation::is_default")]
    pub formulation: Formulation,
    /// Simulated time at which the run ends.
    pub t_end: f64,
    /// Time between progress samples.
    pub sample_every: f64,
    /// Time between checkpoints.
    pub checkpoint_every: f64,
    /// Explicit particles, with unit orientation vectors.
    pub particles: Vec<Particle>,
    /// Randomly placed particles.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub random_particles: Option<RandomParticles>,
    /// Field snapshots and profiles asked for (left out of the canonical form when none are,
    /// so the hash of every case without `[output]` is unchanged).
    #[serde(default, skip_serializing_if = "Output::is_empty")]
    pub output: Output,
    /// What validation accepted but changed or ignored (e.g. `eta_r` of a Newtonian fluid).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
}

/// The fluid of a resolved case. Serialized with the model name as the tag:
/// `{"model": "giesekus", "de": 1.0, "alpha": 0.2, "eta_r": 0.091}`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "model", rename_all = "kebab-case", deny_unknown_fields)]
pub enum ResolvedFluid {
    /// A Newtonian fluid of viscosity `eta_0` (also any model with `de = 0`).
    Newtonian,
    /// Oldroyd-B with `de > 0`.
    OldroydB {
        /// Deborah number, > 0.
        de: f64,
        /// Solvent viscosity ratio, in (0, 1].
        eta_r: f64,
    },
    /// Giesekus with `de > 0`.
    Giesekus {
        /// Deborah number, > 0.
        de: f64,
        /// Mobility factor, in (0, 0.5].
        alpha: f64,
        /// Solvent viscosity ratio, in (0, 1].
        eta_r: f64,
    },
}

impl ResolvedFluid {
    /// Deborah number (0 for a Newtonian fluid).
    pub fn de(&self) -> f64 {
        match *self {
            Self::Newtonian => 0.0,
            Self::OldroydB { de, .. } | Self::Giesekus { de, .. } => de,
        }
    }

    /// Solvent viscosity ratio (1 for a Newtonian fluid: all of `eta_0` is solvent).
    pub fn eta_r(&self) -> f64 {
        match *self {
            Self::Newtonian => 1.0,
            Self::OldroydB { eta_r, .. } | Self::Giesekus { eta_r, .. } => eta_r,
        }
    }

    /// Giesekus mobility factor (0 unless Giesekus).
    pub fn alpha(&self) -> f64 {
        match *self {
            Self::Newtonian | Self::OldroydB { .. } => 0.0,
            Self::Giesekus { alpha, .. } => alpha,
        }
    }

    /// Whether the fluid carries no polymer stress.
    pub fn is_newtonian(&self) -> bool {
        matches!(self, Self::Newtonian)
    }
}

impl ResolvedCase {
    /// Compact JSON with object keys in sorted order: the form that is stored and hashed.
    pub fn canonical_json(&self) -> String {
        crate::canonical::to_canonical_json(self)
    }

    /// `"blake3:"` followed by the hex BLAKE3 hash of [`canonical_json`](Self::canonical_json).
    pub fn hash(&self) -> String {
        crate::canonical::hash_str(&self.canonical_json())
    }

    /// Reads a resolved case back from JSON (e.g. a stored `canonical_json`). It is not
    /// validated again: it is trusted to come from [`Case::validate`](crate::Case::validate).
    pub fn from_json_str(text: &str) -> Result<Self, CaseError> {
        crate::parse::from_json_str(text)
    }

    /// Total cells of the grid, `nx * ny * nz`.
    pub fn total_cells(&self) -> u64 {
        u64::from(self.nx) * u64::from(self.ny) * u64::from(self.nz)
    }
}
