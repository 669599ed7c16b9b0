//! Typed errors of the solver.

/// A configuration the numerics cannot run, with every problem listed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid model configuration: {}", problems.join("; "))]
pub struct ConfigError {
    /// One sentence per problem.
    pub problems: Vec<String>,
}

/// A run that cannot go on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolverError {
    /// A field became non-finite, unbounded, or (the conformation) lost positive definiteness.
    #[error("diverged at t = {time}, step {step}: {field} = {value} at cell {cell:?}")]
    Diverged {
        /// Simulated time.
        time: f64,
        /// Step.
        step: u64,
        /// Field name.
        field: String,
        /// Cell `(i, j, k)` of the first offending value.
        cell: [usize; 3],
        /// The value (or the smallest eigenvalue of B).
        value: f64,
    },
}
