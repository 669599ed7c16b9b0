//! Numerics of shearflow: the incompressible Navier–Stokes equations on a uniform MAC grid,
//! periodic in x (flow) and z (vorticity), between walls in y moving at ±½, for Newtonian,
//! Oldroyd-B and Giesekus fluids, with rigid spheroids by the direct-forcing fictitious
//! domain method and DEM contact ([`particles`]; `../shared/design/solver.md` has the
//! equations and reference values).
//!
//! One step ([`Model::step`], its stages the table [`STAGES`]): explicit terms `G = −∇·(uu) + (1 − η_r)/(Re De) ∇·C` (AB2),
//! Crank–Nicolson viscous terms solved by [`spectral::SpectralSolver`] (FFT in x, z;
//! tridiagonal in y), an incremental-pressure projection, then the conformation update of the
//! paper's eq. 15 with MUSCL convection ([`conformation`]).
//!
//! This crate does no I/O and knows nothing of HTTP, SQL or async runtimes. Parallel loops use
//! rayon over y-planes, and every reduction combines per-plane results in plane order, so
//! results are bit-identical for any thread count.

pub mod checkpoint;
pub mod conformation;
pub mod diagnostics;
pub mod eigen;
mod error;
pub mod fields;
pub mod grid;
pub mod lanes;
pub mod logconf;
mod model;
mod momentum;
pub mod params;
pub mod particles;
mod real;
mod rows;
pub mod simd;
pub mod spectral;
pub mod stages;
#[cfg(test)]
mod testing;

pub use checkpoint::{
    OLDEST_STATE_CODEC_VERSION, PAIR_STATE_BYTES, RestoreError, STATE_CODEC_VERSION,
    encoded_state_len_of,
};
pub use diagnostics::Sample;
pub use error::{ConfigError, Divergence, SolverError};
pub use fields::{CellFields, Profiles};
pub use grid::Grid;
pub use model::{
    FieldInfo, MIN_CELLS_Y, Model, Plan, PlannedStage, STARTUP_IMPLICIT_STEPS, Scene, StageTimes,
    State,
};
pub use params::{
    COUPLING_CRITICAL, COUPLING_DRIFT, ConformationArithmetic, CouplingAccuracy, CouplingDrift,
    Fluid, Formulation, InitialFlow, Limit, ModelConfig, Polymer, StepLimit, auto_dt,
    coupling_accuracy, coupling_limit, coupling_ratio, step_limits,
};
pub use stages::{STAGE_COUNT, STAGES, Stage, StageInfo};
