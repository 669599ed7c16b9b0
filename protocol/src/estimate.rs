//! Wire types of estimates: a machine's calibration (measured once by
//! `shearflow bench --calibrate`, sent by each worker with its lease requests) and the
//! estimate of a case (`POST /v1/estimates`, `shearflow estimate`, `provenance.json`). The
//! estimate itself is computed by `shearflow_runner::estimate`; docs/case-format.md says what
//! each error class means and docs/performance.md how accurate the wall time is.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::FieldProblem;

/// Format tag of a calibration written by this version.
pub const CALIBRATION_FORMAT: &str = "shearflow-calibration/1";

/// Most points one calibration may hold.
pub const MAX_CALIBRATION_POINTS: usize = 64;

/// The fluid models a calibration point may name.
pub const CALIBRATED_MODELS: [&str; 3] = ["newtonian", "oldroyd-b", "giesekus"];

/// A machine's measured speed: per fluid model and grid, the cost of a step, of a sample and
/// of building the model, with the machine and build it was measured on (so that a stale one
/// is noticed: [`Calibration::stale_for`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Calibration {
    /// [`CALIBRATION_FORMAT`].
    pub format: String,
    /// Version of the binary that measured it.
    pub version: String,
    /// Its git commit.
    pub git_commit: String,
    /// CPU model name.
    pub cpu_model: String,
    /// Logical CPUs of the machine.
    pub logical_cpus: u32,
    /// The instruction set of the solver's row kernels (`shearflow_solver::simd::level`).
    pub simd: String,
    /// Solver threads it was measured with.
    pub threads: u32,
    /// When it was measured (RFC 3339, UTC).
    pub measured_at: String,
    /// Checkpoint write speed (temporary file, fsync, rename), bytes per second.
    pub checkpoint_bytes_per_second: f64,
    /// One point per fluid model and grid.
    pub points: Vec<CalibrationPoint>,
    /// The same for the log-conformation formulation (`fluid.formulation = "log"`): its
    /// step, sample and set-up costs per grid, without a particle (a particle costs what it
    /// costs in the conformation form: `points`). Absent in calibrations measured before it
    /// existed, which estimate a log case at the conformation form's cost.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub log_points: Vec<CalibrationPoint>,
}

/// The cost of one fluid model on one cubic grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CalibrationPoint {
    /// `newtonian`, `oldroyd-b` or `giesekus`.
    pub model: String,
    /// Cells per direction of the cubic grid.
    pub cells: u32,
    /// Wall time of a fluid step per cell, ns (the minimum over timed blocks).
    pub ns_per_cell_step: f64,
    /// Wall time of one sample (diagnostics and health check) per cell, ns.
    pub sample_ns_per_cell: f64,
    /// Wall time of building the model and its first step (allocation, FFT plans, the AB2
    /// history) per cell, ns.
    pub setup_ns_per_cell: f64,
    /// Lagrangian nodes of one free particle (the paper's spheroid, a = 1/6, b = 1/24) on
    /// this grid; absent where the grid does not resolve it (under 24 cells).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub particle_nodes: Option<u32>,
    /// Extra wall time per step that particle costs, ns (absent with `particle_nodes`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub particle_ns_per_step: Option<f64>,
}

impl Calibration {
    /// What differs between the calibration and a machine (`cpu_model`, `logical_cpus`,
    /// `simd`) and build (`version`): each difference is one line; empty when it is fresh.
    /// The commit is recorded but not compared: every commit would make every calibration
    /// stale, and a version bump is what marks a change of speed worth measuring again.
    pub fn stale_for(
        &self,
        version: &str,
        cpu_model: &str,
        logical_cpus: u32,
        simd: &str,
    ) -> Vec<String> {
        let mut why = Vec::new();
        let mut differs = |what: &str, was: &str, is: &str| {
            if was != is {
                why.push(format!("{what} was {was:?}, is {is:?}"));
            }
        };
        differs("the format", &self.format, CALIBRATION_FORMAT);
        differs("the version", &self.version, version);
        differs("the CPU", &self.cpu_model, cpu_model);
        differs(
            "the logical CPUs",
            &self.logical_cpus.to_string(),
            &logical_cpus.to_string(),
        );
        differs("the row kernels", &self.simd, simd);
        why
    }

    /// Every problem of a calibration as received (under `pointer`, e.g.
    /// `/capacity/calibration`): the format, finite positive figures, known models, at most
    /// [`MAX_CALIBRATION_POINTS`] points and at least one.
    pub fn problems(&self, pointer: &str) -> Vec<FieldProblem> {
        let mut problems = Vec::new();
        let mut bad = |at: String, message: String| {
            problems.push(FieldProblem {
                pointer: format!("{pointer}{at}"),
                message,
            })
        };
        if self.format != CALIBRATION_FORMAT {
            bad(
                "/format".into(),
                format!(
                    "format {:?} is not {CALIBRATION_FORMAT:?}; measure again with `shearflow bench --calibrate`",
                    self.format
                ),
            );
        }
        if self.threads == 0 {
            bad("/threads".into(), "threads must be at least 1".into());
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !positive(self.checkpoint_bytes_per_second) {
            bad(
                "/checkpoint_bytes_per_second".into(),
                format!(
                    "must be finite and positive, not {}",
                    self.checkpoint_bytes_per_second
                ),
            );
        }
        if self.points.is_empty() || self.points.len() > MAX_CALIBRATION_POINTS {
            bad(
                "/points".into(),
                format!(
                    "{} points; a calibration has 1 to {MAX_CALIBRATION_POINTS}",
                    self.points.len()
                ),
            );
        }
        if self.log_points.len() > MAX_CALIBRATION_POINTS {
            bad(
                "/log_points".into(),
                format!(
                    "{} points; a calibration has at most {MAX_CALIBRATION_POINTS} log points",
                    self.log_points.len()
                ),
            );
        }
        for (list, n, p) in self
            .points
            .iter()
            .enumerate()
            .map(|(n, p)| ("points", n, p))
            .chain(
                self.log_points
                    .iter()
                    .enumerate()
                    .map(|(n, p)| ("log_points", n, p)),
            )
        {
            if p.particle_nodes.is_some() != p.particle_ns_per_step.is_some() {
                bad(
                    format!("/{list}/{n}/particle_ns_per_step"),
                    "particle_nodes and particle_ns_per_step come together".into(),
                );
            }
            if !CALIBRATED_MODELS.contains(&p.model.as_str()) {
                bad(
                    format!("/{list}/{n}/model"),
                    format!(
                        "{:?} is not a model ({})",
                        p.model,
                        CALIBRATED_MODELS.join(", ")
                    ),
                );
            }
            if p.cells == 0 {
                bad(
                    format!("/{list}/{n}/cells"),
                    "cells must be at least 1".into(),
                );
            }
            for (name, x) in [
                ("ns_per_cell_step", p.ns_per_cell_step),
                ("sample_ns_per_cell", p.sample_ns_per_cell),
                ("setup_ns_per_cell", p.setup_ns_per_cell),
            ]
            .into_iter()
            .chain(p.particle_ns_per_step.map(|x| ("particle_ns_per_step", x)))
            {
                // A particle's extra time may be measured as zero within the noise.
                let ok = if name == "particle_ns_per_step" {
                    x.is_finite() && x >= 0.0
                } else {
                    positive(x)
                };
                if !ok {
                    bad(
                        format!("/{list}/{n}/{name}"),
                        format!("must be finite and positive, not {x}"),
                    );
                }
            }
        }
        problems
    }
}

/// How far the result of a case is expected to be from the converged one, from its
/// resolution (docs/case-format.md, "Error classes").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum ErrorClass {
    /// Every particle's semi-minor axis spans at least 3 cells (fluid only: at least 16 cells
    /// across the gap) and the step keeps every accuracy limit.
    Resolved,
    /// A particle's semi-minor axis spans 2 to 3 cells, a fluid-only case has fewer than 16
    /// cells across the gap, or a fixed step exceeds an accuracy limit: right in kind,
    /// errors of a few percent to about 15 % in orientation periods.
    Coarse,
    /// A particle's semi-minor axis spans fewer than 2 cells: orientation dynamics
    /// qualitatively wrong (lattice-locked orientations, periods 16 % short).
    Unresolved,
}

impl ErrorClass {
    /// `resolved`, `coarse` or `unresolved`.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorClass::Resolved => "resolved",
            ErrorClass::Coarse => "coarse",
            ErrorClass::Unresolved => "unresolved",
        }
    }
}

/// What a case will cost and how good its result will be, before it runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Estimate {
    /// Wall-clock seconds on the calibrated machine (absent: no calibration).
    pub wall_seconds: Option<f64>,
    /// Time steps to `t_end`.
    pub steps: u64,
    /// Samples written (the one at t = 0 included).
    pub samples: u64,
    /// Cells of the grid.
    pub cells: u64,
    /// Memory the run needs (fields and solver buffers), bytes.
    pub memory_bytes: u64,
    /// Checkpoints the run writes.
    pub checkpoints: u64,
    /// Checkpoints kept at a time (the newest).
    pub checkpoints_kept: u64,
    /// Bytes of one checkpoint: the solver state and the outputs embedded in it (those up to
    /// `t_end`, an upper bound).
    pub checkpoint_file_bytes: u64,
    /// Disk the kept checkpoints take at most: `checkpoint_file_bytes × checkpoints_kept`.
    pub checkpoint_bytes: u64,
    /// The expected error class.
    pub error_class: ErrorClass,
    /// Why it is that class: one line per reason, each naming the measurement behind it.
    pub error_notes: Vec<String>,
    /// The calibration the wall time is for (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub basis: Option<EstimateBasis>,
}

/// The machine an estimate's wall time is for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EstimateBasis {
    /// `worker` (a registered worker's calibration), `local` (this machine's calibration
    /// file) or `given` (one passed in).
    pub source: String,
    /// The worker, where `source` is `worker`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worker_id: Option<String>,
    /// CPU model of the calibration.
    pub cpu_model: String,
    /// Solver threads of the calibration.
    pub threads: u32,
    /// When it was measured.
    pub measured_at: String,
    /// Why it may not describe the machine and build any more (empty: fresh).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub stale: Vec<String>,
}

/// The answer of `POST /v1/estimates`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EstimateView {
    /// The case's hash (`blake3:` + hex of its canonical form).
    pub case_hash: String,
    /// The estimate for the fastest registered worker with a calibration, else for the
    /// server's machine, else without a wall time.
    pub estimate: Estimate,
    /// Why there is no wall time, when there is none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}
