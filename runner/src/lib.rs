//! From a validated case to a finished run: the plan (grid, fluid, time step and which
//! stability limit binds it, memory), the time loop with health checks, and the outputs of the
//! contract (`series.csv`, `provenance.json`, and on request field snapshots and `profiles.csv`),
//! and the estimate of a run before it starts (`estimate`). Used by the `shearflow` CLI and, later, by the
//! worker; it is the one place where `shearflow_api` types become `shearflow_solver` types.

mod accuracy;
mod checkpoint;
mod estimate;
mod output;
mod plan;
mod provenance;
mod run;
mod suspension;

pub use checkpoint::{
    CHECKPOINT_DIR, CHECKPOINT_EXTENSION, CHECKPOINT_FORMAT_VERSION, CHECKPOINT_MAGIC,
    CheckpointError, CheckpointHeader, CheckpointInfo, CheckpointPolicy, DEFAULT_KEEP, Restored,
    RunOutputs, SkippedCheckpoint, checkpoint_name, checkpoint_path, checkpoint_step,
    list_checkpoints, newest_valid_checkpoint, restore_checkpoint, verify_checkpoint,
    write_checkpoint,
};
pub use estimate::{
    COARSE_CELLS_PER_SEMI_MINOR_AXIS, FLUID_RESOLVED_CELLS, RESOLVED_CELLS_PER_SEMI_MINOR_AXIS,
    checkpoint_file_bytes, describe as describe_estimate, error_class, estimate, model_name,
    stale_here,
};
pub use output::{
    FIELDS_DIR, FIELDS_EXTENSION, PARTICLE_SNAPSHOT_EXTENSION, PARTICLES_NAME, PROFILES_HEADER,
    PROFILES_NAME, PROVENANCE_NAME, PVD_NAME, SERIES_NAME, fields_name, is_snapshot_output,
    particles_name, snapshot_bytes,
};
pub use plan::{
    DtChoice, MIN_CELLS_PER_SEMI_MINOR_AXIS, PlanWarning, Resources, RunPlan, Schedule,
    WindowSteps, plan, plan_portable, plan_warnings,
};
pub use provenance::{BuildInfo, HostInfo, OutputFile, Provenance, ResumedFrom};
pub use run::{
    CheckpointHook, FieldsHook, Outcome, PARTICLE_COLUMNS, PARTICLES_HEADER, RunError, RunOptions,
    RunReport, SERIES_HEADER, SampleHook, progress_sample, run,
};
/// The record of a blow-up, as the solver defines it ([`Outcome::Diverged`]).
pub use shearflow_solver::Divergence;
pub use suspension::{
    ALPHA_BINS, ALPHA_PDF_HEADER, ALPHA_PDF_NAME, PHI_PROFILE_HEADER, PHI_PROFILE_NAME, Sections,
    WINDOW_PARTICLES_HEADER, WINDOW_PARTICLES_NAME, alpha_bin, alpha_degrees,
};
