//! The time loop: steps, samples, health checks, outputs.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use shearflow_protocol::ProgressSample;
use shearflow_solver::particles::ParticleSample;
use shearflow_solver::{Divergence, Model, Sample, SolverError};

use crate::checkpoint::{
    CHECKPOINT_DIR, CheckpointError, CheckpointInfo, CheckpointPolicy, RunOutputs, prune,
    restore_checkpoint, write_checkpoint,
};
use crate::output::{PARTICLES_NAME, PROFILES_HEADER, PROFILES_NAME, profile_rows, write_snapshot};
use crate::plan::RunPlan;
use crate::provenance::{BuildInfo, HostInfo, OutputFile, Provenance, ResumedFrom};
use crate::suspension::Windows;

/// Header of `series.csv` (the particle columns follow when the scene has particles).
pub const SERIES_HEADER: &str = "t,step,wall_shear_stress,n1,max_divergence,min_eig_b";
/// The particle columns of `series.csv`: means over the particles.
pub const PARTICLE_COLUMNS: &str = "mean_abs_yp,mean_abs_px,mean_abs_py,mean_abs_pz";
/// Header of `particles.csv`: one row per particle per sample.
pub const PARTICLES_HEADER: &str = "t,id,x,y,z,px,py,pz,ux,uy,uz,wx,wy,wz";

/// Steps between health checks when samples are further apart.
const HEALTH_EVERY: u64 = 100;

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "outcome", rename_all = "kebab-case")]
pub enum Outcome {
    /// Reached `t_end`.
    Completed,
    /// Stopped on request (Ctrl-C, cancel); the outputs hold every sample up to the stop.
    Interrupted,
    /// A field blew up; nothing after the last healthy sample was written.
    Diverged(Divergence),
}

impl Outcome {
    /// `completed`, `interrupted` or `diverged`.
    pub fn name(&self) -> &'static str {
        match self {
            Outcome::Completed => "completed",
            Outcome::Interrupted => "interrupted",
            Outcome::Diverged { .. } => "diverged",
        }
    }
}

/// Failure to run at all (as opposed to a run that ended badly, see [`Outcome`]).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The solver refused the configuration.
    #[error(transparent)]
    Config(#[from] shearflow_solver::ConfigError),
    /// A checkpoint could not be written, or the one to resume from cannot be used.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// An output could not be written.
    #[error("writing {path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
}

/// Callback of every written sample: the fluid sample and the particles' samples.
pub type SampleHook<'a> = Box<dyn FnMut(&Sample, &[ParticleSample]) + 'a>;

/// Callback of every checkpoint once it is durable.
pub type CheckpointHook<'a> = Box<dyn FnMut(&CheckpointInfo) + 'a>;
/// Called with the files of each field snapshot (see [`RunOptions::on_fields`]).
pub type FieldsHook<'a> = Box<dyn FnMut(&[PathBuf]) + 'a>;

/// Hooks of a run, its checkpoints and where it resumes from.
pub struct RunOptions<'a> {
    /// Set to stop at the next step boundary (with checkpoints on, a checkpoint of that step
    /// is written first).
    pub stop: Arc<AtomicBool>,
    /// Called after every sample is written, with the particles' samples (empty without).
    pub on_sample: SampleHook<'a>,
    /// Called after every step with the step count and the simulated time.
    pub on_step: Box<dyn FnMut(u64, f64) + 'a>,
    /// Checkpoints into `OUT/checkpoints/` (`None`: none).
    pub checkpoint: Option<CheckpointPolicy>,
    /// A checkpoint file to resume from: `series.csv` and `particles.csv` are rewritten from
    /// it and the run goes on from its step.
    pub resume_from: Option<PathBuf>,
    /// Called after each checkpoint is durable. The file stays until `keep` newer ones exist.
    pub on_checkpoint: CheckpointHook<'a>,
    /// Called after each field snapshot with the files written (in `OUT/fields/`, the `.pvd`
    /// last).
    pub on_fields: FieldsHook<'a>,
    /// This machine's calibration (`shearflow bench --calibrate`): the estimate recorded in
    /// `provenance.json` is for it (`None`: the estimate has no wall time).
    pub calibration: Option<shearflow_protocol::Calibration>,
}

impl std::fmt::Debug for RunOptions<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunOptions")
            .field("stop", &self.stop)
            .field("checkpoint", &self.checkpoint)
            .field("resume_from", &self.resume_from)
            .finish_non_exhaustive()
    }
}

impl Default for RunOptions<'_> {
    fn default() -> Self {
        Self {
            stop: Arc::new(AtomicBool::new(false)),
            on_sample: Box::new(|_, _| {}),
            on_step: Box::new(|_, _| {}),
            checkpoint: None,
            resume_from: None,
            on_checkpoint: Box::new(|_| {}),
            on_fields: Box::new(|_| {}),
            calibration: None,
        }
    }
}

/// What a run produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// How it ended.
    pub outcome: Outcome,
    /// Steps taken.
    pub steps: u64,
    /// Samples written.
    pub samples: u64,
    /// Last healthy sample.
    pub last: Option<Sample>,
    /// Wall-clock seconds.
    pub wall_seconds: f64,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RunError + '_ {
    move |source| RunError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A float in its shortest round-trip form, plain for moderate magnitudes and with an
/// exponent otherwise; equal numbers give equal bytes.
pub(crate) fn fmt_float(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || (1e-4..1e7).contains(&a) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// Simulated time `step · dt` printed to 12 significant digits (it is a product of two
/// exact numbers; the last bits of the product are noise to a reader).
pub(crate) fn fmt_time(t: f64) -> String {
    if t == 0.0 {
        return "0".into();
    }
    let digits = 11 - t.abs().log10().floor() as i32;
    let scale = 10f64.powi(digits.max(0));
    fmt_float((t * scale).round() / scale)
}

/// The numbers of one `series.csv` row as the service's progress record: the sample's, the
/// particle means when there are particles (each the plain sum in scene order over the
/// count), and the single particle's `p_z` when there is exactly one. The one place the
/// means are computed: `series.csv` is written from this record and the worker posts it.
pub fn progress_sample(s: &Sample, particles: &[ParticleSample]) -> ProgressSample {
    let mean = |f: &dyn Fn(&ParticleSample) -> f64| {
        (!particles.is_empty())
            .then(|| particles.iter().map(f).sum::<f64>() / particles.len() as f64)
    };
    ProgressSample {
        sample: *s,
        mean_abs_yp: mean(&|p| p.position[1].abs()),
        mean_abs_px: mean(&|p| p.axis[0].abs()),
        mean_abs_py: mean(&|p| p.axis[1].abs()),
        mean_abs_pz: mean(&|p| p.axis[2].abs()),
        pz: (particles.len() == 1).then(|| particles[0].axis[2]),
    }
}

/// One `series.csv` row (with the particle means when there are particles).
fn series_row(s: &Sample, particles: &[ParticleSample]) -> String {
    let p = progress_sample(s, particles);
    let mut row = format!(
        "{},{},{},{},{},{}",
        fmt_time(p.sample.t),
        p.sample.step,
        fmt_float(p.sample.wall_shear_stress),
        fmt_float(p.sample.n1),
        fmt_float(p.sample.max_divergence),
        fmt_float(p.sample.min_eig_b)
    );
    // All four or none (PARTICLE_COLUMNS).
    for c in [p.mean_abs_yp, p.mean_abs_px, p.mean_abs_py, p.mean_abs_pz]
        .into_iter()
        .flatten()
    {
        row.push(',');
        row.push_str(&fmt_float(c));
    }
    row.push('\n');
    row
}

/// Appends `,x` for each of a particle's position, axis, velocity and angular velocity, the
/// columns after `id` in `particles.csv` (and in the suspension snapshots).
pub(crate) fn push_particle_values(out: &mut String, p: &ParticleSample) {
    for x in p
        .position
        .iter()
        .chain(&p.axis)
        .chain(&p.velocity)
        .chain(&p.omega)
    {
        out.push(',');
        out.push_str(&fmt_float(*x));
    }
}

/// The `particles.csv` rows of one sample.
fn particle_rows(t: f64, particles: &[ParticleSample]) -> String {
    let mut out = String::new();
    for (id, p) in particles.iter().enumerate() {
        out.push_str(&fmt_time(t));
        out.push(',');
        out.push_str(&id.to_string());
        push_particle_values(&mut out, p);
        out.push('\n');
    }
    out
}

/// `series.csv` and `particles.csv` as they are written, with an in-memory copy of their
/// bytes for the checkpoints.
struct Outputs {
    series_path: PathBuf,
    series: BufWriter<File>,
    particles_path: PathBuf,
    particles: Option<BufWriter<File>>,
    profiles_path: PathBuf,
    profiles: Option<BufWriter<File>>,
    record: RunOutputs,
}

impl Outputs {
    /// Creates the files with their headers, or (resuming) with the bytes of a checkpoint.
    fn create(
        out: &Path,
        with_particles: bool,
        with_profiles: bool,
        from: Option<RunOutputs>,
    ) -> Result<Self, RunError> {
        let series_path = out.join(crate::SERIES_NAME);
        let particles_path = out.join(crate::PARTICLES_NAME);
        let profiles_path = out.join(crate::PROFILES_NAME);
        let record = from.unwrap_or_else(|| {
            let mut series = SERIES_HEADER.to_string();
            if with_particles {
                series.push(',');
                series.push_str(PARTICLE_COLUMNS);
            }
            series.push('\n');
            RunOutputs {
                samples: 0,
                series_csv: series.into_bytes(),
                particles_csv: with_particles.then(|| format!("{PARTICLES_HEADER}\n").into_bytes()),
                profiles_csv: with_profiles.then(|| format!("{PROFILES_HEADER}\n").into_bytes()),
            }
        });
        let open = |path: &Path, bytes: &[u8]| -> Result<BufWriter<File>, RunError> {
            let mut w = BufWriter::new(File::create(path).map_err(io_err(path))?);
            w.write_all(bytes)
                .and_then(|_| w.flush())
                .map_err(io_err(path))?;
            Ok(w)
        };
        let series = open(&series_path, &record.series_csv)?;
        let particles = match &record.particles_csv {
            Some(bytes) => Some(open(&particles_path, bytes)?),
            None => None,
        };
        let profiles = match &record.profiles_csv {
            Some(bytes) => Some(open(&profiles_path, bytes)?),
            None => None,
        };
        Ok(Self {
            series_path,
            series,
            particles_path,
            particles,
            profiles_path,
            profiles,
            record,
        })
    }

    /// Appends one profile block, flushed.
    fn append_profiles(&mut self, rows: &str) -> Result<(), RunError> {
        if let Some(w) = self.profiles.as_mut() {
            w.write_all(rows.as_bytes())
                .and_then(|_| w.flush())
                .map_err(io_err(&self.profiles_path))?;
            if let Some(r) = self.record.profiles_csv.as_mut() {
                r.extend_from_slice(rows.as_bytes());
            }
        }
        Ok(())
    }

    /// Appends one sample's rows, flushed.
    fn append(&mut self, s: &Sample, ps: &[ParticleSample]) -> Result<(), RunError> {
        if let Some(w) = self.particles.as_mut() {
            let rows = particle_rows(s.t, ps);
            w.write_all(rows.as_bytes())
                .and_then(|_| w.flush())
                .map_err(io_err(&self.particles_path))?;
            if let Some(r) = self.record.particles_csv.as_mut() {
                r.extend_from_slice(rows.as_bytes());
            }
        }
        let row = series_row(s, ps);
        self.series
            .write_all(row.as_bytes())
            .and_then(|_| self.series.flush())
            .map_err(io_err(&self.series_path))?;
        self.record.series_csv.extend_from_slice(row.as_bytes());
        self.record.samples += 1;
        Ok(())
    }
}

/// Runs the plan (or resumes it from `opts.resume_from`), writing `series.csv`,
/// `particles.csv` (with particles), the outputs `[output]` asks for (field snapshots,
/// `profiles.csv`, the suspension statistics of `particle_windows`), `provenance.json` and,
/// with `opts.checkpoint`, the checkpoints into `out`.
pub fn run(plan: &RunPlan, out: &Path, mut opts: RunOptions<'_>) -> Result<RunReport, RunError> {
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let started_at = chrono::Utc::now();
    let clock = Instant::now();
    let with_particles = !plan.scene.particles.is_empty();
    let fields = plan.fields_schedule();
    let profiles = plan.profiles_schedule();
    let (mut model, restored_outputs, resumed_from) = match &opts.resume_from {
        Some(path) => {
            let r = restore_checkpoint(path, plan)?;
            if r.outputs.particles_csv.is_some() != with_particles {
                return Err(CheckpointError::Malformed {
                    path: path.clone(),
                    reason: format!("{PARTICLES_NAME} embedded for a scene without particles, or missing for one with"),
                }
                .into());
            }
            if r.outputs.profiles_csv.is_some() != profiles.is_some() {
                return Err(CheckpointError::Malformed {
                    path: path.clone(),
                    reason: format!(
                        "{PROFILES_NAME} embedded for a case without profiles, or missing for one with"
                    ),
                }
                .into());
            }
            let from = ResumedFrom {
                file: path.file_name().map_or_else(
                    || path.display().to_string(),
                    |n| n.to_string_lossy().into_owned(),
                ),
                step: r.header.step,
                t: r.header.t,
                blake3: r.header.blake3.clone(),
            };
            (r.model, Some(r.outputs), Some(from))
        }
        None => (Model::with_scene(plan.model, &plan.scene)?, None, None),
    };
    let resuming = resumed_from.is_some();
    let mut outputs = Outputs::create(out, with_particles, profiles.is_some(), restored_outputs)?;
    // The suspension statistics: written afresh, from the samples of the checkpoint on resume.
    let mut windows = Windows::create(plan, out)?;
    if let (Some(w), Some(path), Some(from)) = (
        windows.as_mut(),
        opts.resume_from.as_ref(),
        resumed_from.as_ref(),
    ) {
        w.replay(&outputs.record, from.step, path)?;
    }
    // Field snapshots and profiles of the current step, when due (after its sample).
    let mut extras = |model: &Model, outputs: &mut Outputs| -> Result<(), RunError> {
        let step = model.state().step;
        if let Some(f) = fields.as_ref().filter(|f| f.is_due(step)) {
            let written = write_snapshot(out, f, model)?;
            (opts.on_fields)(&written);
        }
        if profiles.as_ref().is_some_and(|p| p.is_due(step)) {
            outputs.append_profiles(&profile_rows(model.time(), &model.profiles()))?;
        }
        Ok(())
    };
    let mut estimate = crate::estimate::estimate(plan, opts.checkpoint, opts.calibration.as_ref());
    if let (Some(b), Some(c)) = (estimate.basis.as_mut(), opts.calibration.as_ref()) {
        b.source = "local".into();
        b.stale = crate::estimate::stale_here(c);
    }
    let ckpt_dir = out.join(CHECKPOINT_DIR);
    let policy = opts.checkpoint.map(|p| CheckpointPolicy {
        every_steps: p.every_steps.max(1),
        keep: p.keep.max(1),
    });
    // The step whose checkpoint exists (the one resumed from counts).
    let mut checkpointed = resumed_from.as_ref().map(|r| r.step);
    let mut checkpoints = 0u64;
    let mut checkpoint = |model: &Model, outputs: &Outputs| -> Result<(), RunError> {
        let Some(p) = policy else { return Ok(()) };
        let info = write_checkpoint(&ckpt_dir, plan, model, &outputs.record)?;
        (opts.on_checkpoint)(&info);
        prune(&ckpt_dir, info.step, p.keep)?;
        checkpoints += 1;
        Ok(())
    };
    let mut last = None;
    let mut outcome = Outcome::Completed;
    if !resuming {
        let first = model.sample();
        match model.check_health(Some(&first)) {
            Ok(()) => {
                let ps = model.particle_samples();
                outputs.append(&first, &ps)?;
                if let Some(w) = windows.as_mut() {
                    w.observe(0, &ps);
                    w.finish_through(0)?;
                }
                (opts.on_sample)(&first, &ps);
                extras(&model, &mut outputs)?;
                last = Some(first);
            }
            Err(e) => outcome = diverged(e),
        }
    }
    while outcome == Outcome::Completed && model.state().step < plan.total_steps {
        if opts.stop.load(Ordering::Relaxed) {
            let step = model.state().step;
            if policy.is_some() && checkpointed != Some(step) {
                // checkpoint before the kill, of a healthy state only
                if let Err(e) = model.check_health(None) {
                    outcome = diverged(e);
                    break;
                }
                checkpoint(&model, &outputs)?;
            }
            outcome = Outcome::Interrupted;
            break;
        }
        model.step();
        let step = model.state().step;
        (opts.on_step)(step, model.time());
        let sampling = plan.is_sample_step(step);
        let due = policy.is_some_and(|p| step % p.every_steps == 0) && step < plan.total_steps;
        if sampling {
            let s = model.sample();
            if let Err(e) = model.check_health(Some(&s)) {
                outcome = diverged(e);
                break;
            }
            let ps = model.particle_samples();
            outputs.append(&s, &ps)?;
            if let Some(w) = windows.as_mut() {
                w.observe(step, &ps);
            }
            (opts.on_sample)(&s, &ps);
            last = Some(s);
        } else if (step % HEALTH_EVERY == 0 || due)
            && let Err(e) = model.check_health(None)
        {
            outcome = diverged(e);
            break;
        }
        // a snapshot or profile between samples is written only of a healthy state too
        let extra_due = fields.as_ref().is_some_and(|f| f.is_due(step))
            || profiles.as_ref().is_some_and(|p| p.is_due(step));
        if extra_due
            && !sampling
            && let Err(e) = model.check_health(None)
        {
            outcome = diverged(e);
            break;
        }
        extras(&model, &mut outputs)?;
        // a window ends at its last step, sampled or not (its samples are all healthy)
        if let Some(w) = windows.as_mut() {
            w.finish_through(step)?;
        }
        if due {
            checkpoint(&model, &outputs)?;
            checkpointed = Some(step);
        }
    }
    let samples = outputs.record.samples;
    let Outputs {
        series_path,
        series,
        particles_path,
        particles,
        profiles_path,
        profiles: profiles_file,
        ..
    } = outputs;
    drop(series);
    drop(particles);
    drop(profiles_file);
    let wall_seconds = clock.elapsed().as_secs_f64();
    let mut files = BTreeMap::new();
    files.insert(
        crate::SERIES_NAME.to_string(),
        OutputFile::of(&series_path).map_err(io_err(&series_path))?,
    );
    if with_particles {
        files.insert(
            crate::PARTICLES_NAME.to_string(),
            OutputFile::of(&particles_path).map_err(io_err(&particles_path))?,
        );
    }
    if profiles.is_some() {
        files.insert(
            crate::PROFILES_NAME.to_string(),
            OutputFile::of(&profiles_path).map_err(io_err(&profiles_path))?,
        );
    }
    if let Some(w) = &windows {
        for (name, path) in w.paths() {
            files.insert(
                name.to_string(),
                OutputFile::of(path).map_err(io_err(path))?,
            );
        }
    }
    drop(windows);
    // The snapshots in OUT/fields/ (those of earlier attempts too, where they are there).
    let fields_dir = out.join(crate::output::FIELDS_DIR);
    if fields.is_some()
        && let Ok(entries) = std::fs::read_dir(&fields_dir)
    {
        let mut names: Vec<String> = entries
            .flatten()
            .filter_map(|e| e.file_name().into_string().ok())
            .filter(|n| !n.ends_with(".tmp"))
            .collect();
        names.sort();
        for name in names {
            let path = fields_dir.join(&name);
            files.insert(
                format!("{}/{name}", crate::output::FIELDS_DIR),
                OutputFile::of(&path).map_err(io_err(&path))?,
            );
        }
    }
    let provenance = Provenance {
        format: Provenance::FORMAT.into(),
        case: serde_json::from_str(&plan.case.canonical_json()).expect("canonical JSON parses"),
        case_hash: plan.case_hash.clone(),
        plan: plan.clone(),
        build: BuildInfo::current(),
        host: HostInfo::current(),
        threads: rayon::current_num_threads(),
        started_at: started_at.to_rfc3339(),
        ended_at: chrono::Utc::now().to_rfc3339(),
        wall_seconds,
        steps: model.state().step,
        t: model.time(),
        outcome: outcome.clone(),
        outputs: files,
        resumed_from,
        checkpoints_written: checkpoints,
        estimate: Some(estimate),
    };
    let prov_path = out.join(crate::PROVENANCE_NAME);
    let tmp = out.join(format!("{}.tmp", crate::PROVENANCE_NAME));
    let text = serde_json::to_string_pretty(&provenance).expect("provenance serialises");
    std::fs::write(&tmp, text).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, &prov_path).map_err(io_err(&prov_path))?;
    Ok(RunReport {
        outcome,
        steps: model.state().step,
        samples,
        last,
        wall_seconds,
    })
}

fn diverged(e: SolverError) -> Outcome {
    match e {
        SolverError::Diverged(d) => Outcome::Diverged(d),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn particle(y: f64, axis: [f64; 3]) -> ParticleSample {
        ParticleSample {
            position: [0.5, y, 0.25],
            axis,
            velocity: [0.0; 3],
            omega: [0.0; 3],
        }
    }

    /// The progress record holds the particle means (exact here: dyadic values), the single
    /// particle's `p_z` only with one particle, and `series.csv`'s row is written from it.
    #[test]
    fn the_progress_record_and_the_series_row_share_the_particle_means() {
        let s = Sample {
            t: 0.5,
            step: 10,
            wall_shear_stress: 1.25,
            n1: -0.5,
            max_divergence: 1e-12,
            min_eig_b: 1.0,
        };
        let two = [
            particle(-0.25, [-0.5, 0.75, -0.125]),
            particle(0.125, [0.25, -0.25, 0.625]),
        ];
        let p = progress_sample(&s, &two);
        assert_eq!(p.sample, s, "the solver's sample as it is");
        assert_eq!(
            [p.mean_abs_yp, p.mean_abs_px, p.mean_abs_py, p.mean_abs_pz],
            [Some(0.1875), Some(0.375), Some(0.5), Some(0.375)]
        );
        assert_eq!(p.pz, None);
        let row = series_row(&s, &two);
        let cells: Vec<&str> = row.trim_end().split(',').collect();
        assert_eq!(cells.len(), 10, "{row}");
        assert_eq!(
            cells[6..]
                .iter()
                .map(|c| c.parse::<f64>().unwrap())
                .collect::<Vec<_>>(),
            [0.1875, 0.375, 0.5, 0.375]
        );

        let one = progress_sample(&s, &two[..1]);
        assert_eq!((one.pz, one.mean_abs_pz), (Some(-0.125), Some(0.125)));
        let none = progress_sample(&s, &[]);
        assert_eq!(
            [none.mean_abs_yp, none.mean_abs_px, none.pz],
            [None, None, None]
        );
        assert_eq!(series_row(&s, &[]).trim_end().split(',').count(), 6);
    }
}
