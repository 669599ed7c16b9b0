//! Typed errors of the solver, and the record of a divergence.

use serde::{Deserialize, Serialize};

/// A configuration the numerics cannot run, with every problem listed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid model configuration: {}", problems.join("; "))]
pub struct ConfigError {
    /// One sentence per problem.
    pub problems: Vec<String>,
}

/// Where and how a run blew up: the one record of a divergence, from the health check
/// (`Model::check_health`) through the runner's `Outcome` and `provenance.json` to the
/// service's wire (`shearflow_protocol`'s `WorkerOutcome`, `RunOutcome`, `SolverOutcome`
/// hold it as it is). `value` is the first value that failed the check (non-finite, or beyond
/// the blow-up bound), or the smallest eigenvalue of B when B lost positive definiteness;
/// serialised as `null` when it is not finite (JSON cannot hold NaN or ±∞), and read back from
/// `null` (or its absence) as NaN.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct Divergence {
    /// Simulated time of detection.
    pub time: f64,
    /// Step of detection.
    pub step: u64,
    /// The quantity that blew up.
    pub field: String,
    /// Cell `(i, j, k)`.
    #[cfg_attr(feature = "schema", schema(value_type = [u64; 3]))]
    pub cell: [usize; 3],
    /// The offending value; `null` when it is not finite (NaN or ±∞, which JSON cannot
    /// hold).
    #[serde(
        default = "not_a_number",
        serialize_with = "finite_or_null::serialize",
        deserialize_with = "finite_or_null::deserialize"
    )]
    #[cfg_attr(feature = "schema", schema(value_type = Option<f64>))]
    pub value: f64,
}

impl std::fmt::Display for Divergence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let Divergence {
            time,
            step,
            field,
            cell,
            value,
        } = self;
        write!(
            f,
            "diverged at t = {time}, step {step}: {field} = {value} at cell {cell:?}"
        )
    }
}

fn not_a_number() -> f64 {
    f64::NAN
}

/// A float that is written as `null` when it is not finite and read from `null` as NaN.
mod finite_or_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub(super) fn serialize<S: Serializer>(value: &f64, s: S) -> Result<S::Ok, S::Error> {
        match value.is_finite() {
            true => s.serialize_some(value),
            false => s.serialize_none(),
        }
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

/// A run that cannot go on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolverError {
    /// A field became non-finite, unbounded, or (the conformation) lost positive definiteness.
    #[error("{0}")]
    Diverged(Divergence),
}
