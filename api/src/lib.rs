//! Wire types of shearflow: the *case* (one simulation of rigid ellipsoids in planar Couette
//! flow of a Newtonian, Oldroyd-B or Giesekus fluid), read from TOML or JSON, validated with
//! every problem listed at once, and resolved into the form the solver runs and the service
//! stores and hashes.
//!
//! The format is described for users in `docs/case-format.md`. All quantities are
//! dimensionless: length by the gap H, velocity by the wall speed difference U_c, time by
//! H/U_c, stress by eta_0 U_c/H.
//!
//! ```
//! use shearflow_api::{Case, ResolvedFluid};
//!
//! let case = Case::from_toml_str(
//!     r#"
//!     [flow]
//!     re = 0.5
//!     [fluid]
//!     model = "giesekus"
//!     de = 1.0
//!     alpha = 0.2
//!     eta_r = 0.091
//!     [run]
//!     t_end = 10.0
//!     "#,
//! )?;
//! let resolved = case.validate()?;
//! assert_eq!(resolved.cells, 64); // the "standard" preset
//! assert!(matches!(resolved.fluid, ResolvedFluid::Giesekus { .. }));
//! assert!(resolved.hash().starts_with("blake3:"));
//! # Ok::<(), shearflow_api::CaseError>(())
//! ```
//!
//! This crate holds wire types only (serde, and the utoipa schemas of the OpenAPI document):
//! no I/O beyond reading a case file, no async, no solver.

mod canonical;
mod case;
mod parse;
mod problem;
mod resolved;
mod validate;

pub use case::{
    Case, ConformationArithmetic, Domain, Fidelity, Flow, Fluid, FluidModel, Formulation, Initial,
    InitialFlow, Motion, Numerics, Output, Particle, RandomParticles, Run, TimeStep,
    TransferKernel,
};
pub use problem::{CaseError, Problem};
pub use resolved::{ResolvedCase, ResolvedFluid};
pub use validate::{
    DEFAULT_CHECKPOINT_EVERY, DEFAULT_FIDELITY, DEFAULT_LAGRANGIAN_SPACING, DEFAULT_SAMPLE_EVERY,
    MAX_ALPHA, MAX_CELLS, MAX_CHECKPOINTS, MAX_DE, MAX_DE_WITH_PARTICLES, MAX_FIELD_SNAPSHOTS,
    MAX_LAGRANGIAN_SPACING, MAX_PARTICLE_WINDOWS, MAX_PARTICLES, MAX_PERIODIC_CELLS, MAX_PHI_BINS,
    MAX_PROFILES, MAX_RANDOM_PARTICLES, MAX_RE, MAX_SAMPLES, MAX_STEPS, MAX_T_END,
    MAX_VOLUME_FRACTION, MIN_CELLS, MIN_LAGRANGIAN_SPACING, MIN_T_END, WHOLE_CELLS_TOLERANCE,
    intervals,
};

use std::path::Path;

/// Whether `pointer` (RFC 6901) names a field of the case format: a section (`/fluid`), a
/// field (`/fluid/de`) or a field of an explicitly placed particle (`/particles/0/a`),
/// whether or not a given case has it. `Err` says why not. Sweeps use it to refuse a
/// parameter that names nothing.
///
/// ```
/// assert!(shearflow_api::check_case_pointer("/fluid/de").is_ok());
/// assert!(shearflow_api::check_case_pointer("/fluid/dee").is_err());
/// ```
pub fn check_case_pointer(pointer: &str) -> Result<(), String> {
    parse::case_field(pointer)
}

impl Case {
    /// Reads a case from TOML. A parse error (bad syntax, unknown field, wrong type, bad enum
    /// value) carries the JSON pointer of the field and the line and column.
    ///
    /// A document with several structural errors (unknown fields, missing sections, wrong
    /// types) reports them all, as [`CaseError::Structure`].
    pub fn from_toml_str(text: &str) -> Result<Self, CaseError> {
        parse::case_from_toml_str(text)
    }

    /// Reads a case from JSON, with the same error locations as [`Case::from_toml_str`].
    pub fn from_json_str(text: &str) -> Result<Self, CaseError> {
        parse::case_from_json_str(text)
    }

    /// Reads a case file, by its extension: `.toml` or `.json`.
    pub fn from_path(path: &Path) -> Result<Self, CaseError> {
        let format = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        let read = || {
            std::fs::read_to_string(path).map_err(|source| CaseError::Io {
                path: path.to_owned(),
                source,
            })
        };
        match format.as_deref() {
            Some("toml") => Self::from_toml_str(&read()?),
            Some("json") => Self::from_json_str(&read()?),
            _ => Err(CaseError::UnknownFormat {
                path: path.to_owned(),
            }),
        }
    }

    /// Writes the case as TOML (fields left out stay left out).
    pub fn to_toml_string(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(self)
    }

    /// Compact JSON with object keys in sorted order: the submitted case as stored.
    /// Absent optional fields stay absent; defaulted sections are written out.
    pub fn canonical_json(&self) -> String {
        canonical::to_canonical_json(self)
    }

    /// `"blake3:"` followed by the hex BLAKE3 hash of [`Case::canonical_json`]. The identity of a
    /// run is [`ResolvedCase::hash`], which also equates cases that differ only in spelling
    /// out defaults.
    pub fn hash(&self) -> String {
        canonical::hash_str(&self.canonical_json())
    }
}
